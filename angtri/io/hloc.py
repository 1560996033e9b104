"""hloc's features.h5 and matches.h5, as hloc writes them, read for `triangulate`.

Learned features and matches (SuperPoint, DISK, ALIKED with LightGlue or
SuperGlue, ...) from hloc's `extract_features` and `match_features`:

features.h5: one group per image name (the name as in the model, "/"
kept as HDF5 sub-groups) holding `keypoints` (N, 2) in hloc's pixel
convention (the centre of the top-left pixel at (0, 0): COLMAP's minus
0.5, as hloc's own COLMAP import adds 0.5), and usually `descriptors`
(D, N), `scores` (N,) and `image_size` (2,) (width, height of the image
the keypoints are in: the original, hloc scales them back).
matches.h5: one group per pair, `name0/name1` with "/" inside a name as
"-" (hloc's names_to_pair), either order, or the older `name0_name1`;
`matches0` (N0,) int (-1: no match) indexing image 1's keypoints, and
`matching_scores0` (N0,) optional. A pair stored as (name1, name0) gives
its matches reversed, as hloc's own reader does.

`HlocFeatures` answers as `io.h5.FeatureStore` does (`get(name)` ->
`features.Features`), so that the track stages take hloc's keypoints as
they take angtri's own.
"""
from pathlib import Path

import numpy as np

from ..features import Features
from .colmap import ModelError
from .h5 import H5File, pair_key


def _open(path, what):
    import h5py
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such {what} file")
    try:
        return h5py.File(path, "r")
    except OSError:
        raise ModelError(f"{path}: not an HDF5 file (hloc's {what})") from None


def is_h5(value):
    """Whether a --features/--matches value names an HDF5 file (by its
    suffix): hloc's files, not a detector name."""
    return isinstance(value, (str, Path)) and Path(value).suffix.lower() in (".h5", ".hdf5")


class HlocFeatures(H5File):
    """hloc's features.h5 (read-only), as `io.h5.FeatureStore` answers."""

    def __init__(self, path):
        self.path = Path(path)
        self.file = _open(path, "features.h5")

    def __contains__(self, name):
        g = self.file.get(name)
        return g is not None and "keypoints" in g

    def _group(self, name):
        if name not in self:
            raise ModelError(f"{self.path}: no keypoints for image {name!r}")
        return self.file[name]

    def keypoints(self, name):
        """(N, 2) float64 keypoints of image `name` in COLMAP's pixels."""
        kp = np.asarray(self._group(name)["keypoints"][()], np.float64)
        if kp.ndim != 2 or kp.shape[1] != 2 or not np.isfinite(kp).all():
            raise ModelError(f"{self.path}: {name}/keypoints must be (N, 2) finite numbers, is {kp.shape}")
        return kp + 0.5

    def check_size(self, name, width, height):
        """A ModelError where the file's image_size for `name` is not the
        camera's (the keypoints would be in another image's pixels)."""
        g = self._group(name)
        if "image_size" in g:
            w, h = (int(v) for v in np.asarray(g["image_size"][()]).reshape(-1)[:2])
            if (w, h) != (width, height):
                raise ModelError(f"{self.path}: {name}/image_size is {w}x{h}, its camera is {width}x{height}")

    def get(self, name) -> Features:
        """The keypoints and descriptors (N, D) float32 ((N, 0) where the file
        has none: dense matchers); orientation and scale unknown (NaN)."""
        g = self._group(name)
        xy = self.keypoints(name)
        n = len(xy)
        if "descriptors" in g:
            d = np.asarray(g["descriptors"][()], np.float32)
            if d.ndim != 2 or d.shape[1] != n:
                raise ModelError(f"{self.path}: {name}/descriptors must be (D, {n}), is {d.shape}")
            desc = np.ascontiguousarray(d.T)
        else:
            desc = np.zeros((n, 0), np.float32)
        nan = np.full(n, np.nan)
        return Features(xy, desc, nan, nan, False, 1.0)

    def count(self, name):
        return len(self._group(name)["keypoints"])

    def has_descriptors(self, names):
        return all("descriptors" in self._group(n) for n in names)


def find_pair(file, name0, name1):
    """(group, reversed) of the pair in an open matches.h5, in hloc's order
    of lookup; None where it holds neither order."""
    for key, rev in ((pair_key(name0, name1), False), (pair_key(name1, name0), True)):
        if key in file and "matches0" in file[key]:
            return file[key], rev
    for key, rev in ((f"{name0.replace('/', '-')}_{name1.replace('/', '-')}", False),
                     (f"{name1.replace('/', '-')}_{name0.replace('/', '-')}", True)):
        if key in file and "matches0" in file[key]:
            return file[key], rev
    return None


def read_matches(file, path, name0, name1, n0, n1):
    """(i0, i1, scores or None) of the pair (name0, name1) in the open
    matches.h5 `file` (at `path`), i0 indexing name0's n0 keypoints and i1
    name1's n1. A ModelError where the file lacks the pair (as hloc's own
    reader), or for indices out of range."""
    found = find_pair(file, name0, name1)
    if found is None:
        raise ModelError(f"{path}: no matches for the pair {name0} {name1} (matched with another pairs list?)")
    g, rev = found
    m = np.asarray(g["matches0"][()]).astype(np.int64).reshape(-1)
    s = np.asarray(g["matching_scores0"][()], np.float32).reshape(-1) if "matching_scores0" in g else None
    na, nb = (n1, n0) if rev else (n0, n1)
    where = f"{path}: {g.name.lstrip('/')}"
    if len(m) != na or (s is not None and len(s) != na):
        raise ModelError(f"{where}: matches0 has {len(m)} entries, the image has {na} keypoints")
    idx = np.flatnonzero(m >= 0)
    if len(idx) and m[idx].max() >= nb:
        raise ModelError(f"{where}: matches0 names keypoint {m[idx].max()} of an image with {nb}")
    ia, ib = idx.astype(np.int32), m[idx].astype(np.int32)
    scores = None if s is None else s[idx]
    return (ib, ia, scores) if rev else (ia, ib, scores)


class HlocMatches(H5File):
    """hloc's matches.h5 (read-only)."""

    def __init__(self, path):
        self.path = Path(path)
        self.file = _open(path, "matches.h5")

    def get(self, name0, name1, n0, n1):
        return read_matches(self.file, self.path, name0, name1, n0, n1)
