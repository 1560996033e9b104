"""Features and matches on disk in hloc's HDF5 layout, with what angtri adds.

features.h5: one group per image name holding `keypoints` (N, 2) float64
in hloc's pixel convention (the centre of the top-left pixel at (0, 0): a
COLMAP pixel minus 0.5), `descriptors` (D, N) uint8, `scores` (N,) float32,
`image_size` (2,) (width, height), and angtri's `angles` (N,) and `scales`
(N,) float64 and attributes `upsample` (the factor the image was
enlarged by for the detector), `binary`.
matches.h5: one group per pair `name0/name1` ("/" in a name as "-", as
hloc) holding `matches0` (N0,) int32 (-1: no match) and `matching_scores0`
(N0,) float32 with hloc's meaning (in [0, 1], higher is better, 0 where
there is no match: hloc's `min_match_score` keeps the matches scoring
above it): exp(-e / SCORE_SCALE) of the match's angular error e, and
angtri's `angular_error0` (N0,) float64 (radians, the error itself),
`verified0` (N0,) bool (the match passed every stage of the matcher, not
only its geometry), `pending0` (N0,) bool (its last stages are still to
run), and attribute `stages` (JSON: matches left after each stage of the
matcher).
Each file records the settings it was made with (`settings`, JSON); a file
made with other settings is not reused. `MatchMemory` answers as a
MatchStore, in memory, for a run that keeps no cache folder.
"""
import json
from pathlib import Path

import numpy as np

from ..features import Features


SCORE_SCALE = 1e-3   # radians: an angular error of 1 mrad (1 px at a focal length of 1000 px) scores 1/e


def match_score(error):
    """hloc's `matching_scores0` of matches with angular errors `error`
    (radians): in (0, 1], 1 at no error, lower as the error grows."""
    return np.exp(-np.asarray(error, np.float64) / SCORE_SCALE).astype(np.float32)


def pair_key(name0, name1):
    """hloc's group name of a pair."""
    return "/".join((name0.replace("/", "-"), name1.replace("/", "-")))


class H5File:
    """An open HDF5 `file`, closed by `close()` or on leaving a `with` block."""

    def close(self):
        self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _Store(H5File):
    def __init__(self, path, settings):
        import h5py
        from .. import __version__
        self.path = Path(path)
        self.settings = json.dumps(dict(settings, angtri=__version__), sort_keys=True)
        mode = "a"
        if self.path.is_file():
            try:
                with h5py.File(self.path, "r") as f:
                    if f.attrs.get("settings") != self.settings:
                        mode = "w"   # made with other settings: start again
            except OSError:
                mode = "w"           # not an HDF5 file we can read (a cut-off write)
        self.file = h5py.File(self.path, mode)
        self.file.attrs["settings"] = self.settings

    @classmethod
    def reader(cls, path):
        """The store at `path` opened read-only (by a worker process, while
        its writer holds it read-only too: `read_only`)."""
        import h5py
        self = cls.__new__(cls)
        self.path, self.file = Path(path), h5py.File(path, "r")
        self.settings = self.file.attrs.get("settings")
        return self

    def read_only(self):
        """Reopen read-only, so that other processes may read the file
        (HDF5 locks a file open for writing against them)."""
        import h5py
        self.file.close()
        self.file = h5py.File(self.path, "r")

    def flush(self):
        if self.file.mode != "r":
            self.file.flush()


class FeatureStore(_Store):
    """features.h5 (see the module docstring)."""

    def __contains__(self, name):
        g = self.file.get(name)
        return g is not None and "keypoints" in g and g.attrs.get("complete", False)

    def put(self, name, f: Features, size):
        if name in self.file:
            del self.file[name]
        g = self.file.create_group(name)
        g.create_dataset("keypoints", data=f.xy - 0.5)
        g.create_dataset("descriptors", data=np.ascontiguousarray(f.desc.T))
        g.create_dataset("scores", data=np.ones(len(f), np.float32))
        g.create_dataset("image_size", data=np.array(size, np.int64))
        g.create_dataset("angles", data=f.angle)
        g.create_dataset("scales", data=f.scale)
        g.attrs["upsample"], g.attrs["binary"] = float(f.upsample), bool(f.binary)
        g.attrs["complete"] = True   # last: a group cut off by a crash is redone

    def get(self, name) -> Features:
        g = self.file[name]
        return Features(g["keypoints"][()] + 0.5, np.ascontiguousarray(g["descriptors"][()].T),
                        g["angles"][()], g["scales"][()], bool(g.attrs["binary"]), float(g.attrs["upsample"]))

    def count(self, name):
        return len(self.file[name]["keypoints"])


class MatchStore(_Store):
    """matches.h5 (see the module docstring)."""

    def __contains__(self, pair):
        g = self.file.get(pair_key(*pair))
        return g is not None and "matches0" in g and g.attrs.get("complete", False)

    def put(self, pair, n0, i0, i1, error, verified=None, stages=None, pending=None):
        key = pair_key(*pair)
        if key in self.file:
            del self.file[key]
        m = np.full(n0, -1, np.int32)
        m[i0] = i1
        e = np.zeros(n0, np.float64)
        e[i0] = error
        s = np.zeros(n0, np.float32)
        s[i0] = match_score(error)
        g = self.file.create_group(key)
        g.create_dataset("matches0", data=m)
        g.create_dataset("matching_scores0", data=s)
        g.create_dataset("angular_error0", data=e)
        v = np.zeros(n0, bool)
        v[i0] = True if verified is None else verified
        g.create_dataset("verified0", data=v)
        p = np.zeros(n0, bool)
        if pending is not None:
            p[i0] = pending
        g.create_dataset("pending0", data=p)
        g.attrs["stages"] = json.dumps(stages or {})
        g.attrs["complete"] = True

    def get(self, pair):
        """(i0, i1, error, verified, stages) of a pair's matches: keypoint
        indices (int32), angular errors (float32, as `tracks.build.flat_matches`
        keeps them), whether each passed every stage of the
        matcher, the matches left after each stage."""
        g = self.file[pair_key(*pair)]
        m = g["matches0"][()]
        i0 = np.flatnonzero(m >= 0).astype(np.int32)
        return (i0, m[i0], g["angular_error0"][()][i0].astype(np.float32), g["verified0"][()][i0],
                json.loads(g.attrs["stages"]))

    def stages(self, pair):
        """{stage: matches left after it} of a pair."""
        return json.loads(self.file[pair_key(*pair)].attrs["stages"])

    def pending(self, pair):
        """(K,) bool per match of `get`: still to go through the matcher's
        deferred stages (`matching.verify_dense`)."""
        g = self.file[pair_key(*pair)]
        return g["pending0"][()][g["matches0"][()] >= 0]

    def set_verified(self, pair, verified, stages):
        """The deferred stages' outcome: verified (K,) per match of `get`,
        none pending any more; stages added to the pair's counts."""
        g = self.file[pair_key(*pair)]
        m = g["matches0"][()]
        v = np.zeros(len(m), bool)
        v[m >= 0] = verified
        g["verified0"][...] = v
        g["pending0"][...] = False
        g.attrs["stages"] = json.dumps({**json.loads(g.attrs["stages"]), **stages})


def _mapped(arrays):
    """The 1-D `arrays` (one dtype) end to end in one array over an
    anonymous memory map (Python's `mmap`): unmapped, its pages back to the
    system, once the last view of it goes."""
    import mmap
    dtype = np.dtype(arrays[0].dtype)
    n = sum(len(a) for a in arrays)
    out = np.frombuffer(mmap.mmap(-1, max(1, n * dtype.itemsize)), dtype, n)
    if n:
        np.concatenate(arrays, out=out)
    return out


class MatchMemory:
    """MatchStore's interface over a dict, for a run whose matches are not
    kept (no cache folder): the same answers without the file (writing
    one group of four datasets per pair took 3 ms a pair)."""

    BLOCK = 4 * 2**20   # matches gathered into one block of arrays (56 MB)

    def __init__(self):
        self.pairs = {}
        self._loose, self._loose_n = [], 0   # entries still in arrays of their own

    def _gather(self):
        """The loose entries' arrays as views into one block each, a block
        an anonymous memory map of its own (`_mapped`): its pages go back to
        the system when the matches are let go, whatever the allocator
        keeps (a pair's own small arrays left their memory in the heap,
        free but counted: 0.8 GB at 38 M matches)."""
        for f in (0, 1, 2, 3, 5):
            block = _mapped([e[f] for e in self._loose])
            k = 0
            for e in self._loose:
                n = len(e[0])
                e[f] = block[k:k + n]
                k += n
        self._loose, self._loose_n = [], 0

    def __contains__(self, pair):
        return tuple(pair) in self.pairs

    def put(self, pair, n0, i0, i1, error, verified=None, stages=None, pending=None):
        i0 = np.asarray(i0, np.int32)   # keypoint indices as matches0 holds them
        order = np.argsort(i0, kind="stable")   # and in its order: by keypoint of image 0
        k = len(i0)
        self.pairs[tuple(pair)] = [i0[order], np.asarray(i1, np.int32)[order],
                                   np.asarray(error, np.float32)[order],   # as `tracks.build.flat_matches` keeps it
                                   (np.ones(k, bool) if verified is None else np.asarray(verified, bool))[order],
                                   dict(stages or {}),
                                   (np.zeros(k, bool) if pending is None else np.asarray(pending, bool))[order]]
        self._loose.append(self.pairs[tuple(pair)])
        self._loose_n += k
        if self._loose_n >= self.BLOCK:
            self._gather()

    def get(self, pair):
        i0, i1, err, ver, st, _ = self.pairs[tuple(pair)]
        return i0, i1, err, ver, dict(st)

    def stages(self, pair):
        return dict(self.pairs[tuple(pair)][4])

    def pending(self, pair):
        return self.pairs[tuple(pair)][5]

    def set_verified(self, pair, verified, stages):
        entry = self.pairs[tuple(pair)]
        entry[3][:] = np.asarray(verified, bool)   # in place: no small arrays of its own again
        entry[5][:] = False
        entry[4] = {**entry[4], **stages}

    def flush(self):
        if self._loose:
            self._gather()

    def close(self):
        self.pairs.clear()   # as a closed file: the matches are gone
        self._loose, self._loose_n = [], 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
