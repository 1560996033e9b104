"""features.h5 and matches.h5 in hloc's layout, and MatchMemory, the
in-memory store of a run without a cache folder: the same answers."""
import mmap

import h5py
import numpy as np

from angtri.io import h5


def _matches(rng, n0=50, k=20):
    i0 = rng.choice(n0, k, replace=False)        # not sorted: the matcher may give any order
    return n0, i0, rng.integers(0, 40, k), rng.uniform(0, 0.01, k), rng.random(k) < 0.5, rng.random(k) < 0.3


def _owner(a):
    """What holds an array's memory: the last base, or the object a memoryview is of."""
    while isinstance(a, np.ndarray) and a.base is not None:
        a = a.base
    return a.obj if isinstance(a, memoryview) else a


def test_match_memory_answers_as_the_file(tmp_path):
    rng = np.random.default_rng(3)
    file, memory = h5.MatchStore(tmp_path / "matches.h5", {"x": 1}), h5.MatchMemory()
    memory.BLOCK = 15   # gathered into blocks after the first pair (4 M matches a block in a run)
    pairs = {("a/x.jpg", "b.jpg"): _matches(rng), ("b.jpg", "c.jpg"): _matches(rng, 30, 0)}
    for store in (file, memory):
        for pair, (n0, i0, i1, err, ver, pend) in pairs.items():
            store.put(pair, n0, i0, i1, err, ver, {"mutual": len(i0)}, pend)
    for pair in pairs:
        assert pair in file and pair in memory
        got_f, got_m = file.get(pair), memory.get(pair)
        for a, b in zip(got_f[:4], got_m[:4]):
            np.testing.assert_array_equal(a, b)
            assert a.dtype == b.dtype
        assert got_m[0].dtype == np.int32 and got_m[2].dtype == np.float32   # 13 bytes a match
        if len(got_m[0]):   # a view into its block, an anonymous memory map (not the heap)
            assert isinstance(_owner(got_m[0]), mmap.mmap)
        assert got_f[4] == got_m[4] and file.stages(pair) == memory.stages(pair)
        np.testing.assert_array_equal(file.pending(pair), memory.pending(pair))
    pair = ("a/x.jpg", "b.jpg")
    ver = np.asarray(file.get(pair)[3]).copy()
    ver[::2] = True
    for store in (file, memory):
        store.set_verified(pair, ver, {"dense": 3})
        assert not store.pending(pair).any() and store.stages(pair) == {"mutual": 20, "dense": 3}
        np.testing.assert_array_equal(store.get(pair)[3], ver)
    assert ("c.jpg", "b.jpg") not in memory
    file.close()
    with h5py.File(tmp_path / "matches.h5", "r") as f:   # hloc's layout, "/" in a name as "-"
        m = f["a-x.jpg"]["b.jpg"]["matches0"][()]
        assert m.dtype == np.int32 and (m >= 0).sum() == 20


def test_feature_store_reader_sees_what_the_writer_wrote(tmp_path):
    from angtri.features import Features
    rng = np.random.default_rng(4)
    f = Features(rng.uniform(0, 100, (30, 2)), rng.integers(0, 256, (30, 128)).astype(np.uint8),
                 rng.uniform(-3, 3, 30), rng.uniform(1, 5, 30), False, 2.0)
    w = h5.FeatureStore(tmp_path / "features.h5", {"x": 1})
    w.put("im.jpg", f, (640, 480))
    w.read_only()                       # another process may open it now
    r = h5.FeatureStore.reader(tmp_path / "features.h5")
    for store in (w, r):
        g = store.get("im.jpg")
        np.testing.assert_array_equal(g.xy, f.xy)
        np.testing.assert_array_equal(g.desc, f.desc)
        assert g.upsample == 2.0 and "im.jpg" in store
    r.close()
    w.close()


def test_scores_have_hlocs_meaning(tmp_path):
    """matching_scores0 as hloc reads it (its get_matches, then
    `scores > min_match_score`): in [0, 1], higher for the smaller angular
    error, so hloc's filter keeps the best matches, never drops them all;
    the error itself is in angular_error0."""
    rng = np.random.default_rng(5)
    n0, i0, i1, err, ver, pend = _matches(rng, 60, 40)
    with h5.MatchStore(tmp_path / "matches.h5", {}) as store:
        store.put(("a.jpg", "b.jpg"), n0, i0, i1, err, ver, {}, pend)
    with h5py.File(tmp_path / "matches.h5", "r") as f:
        g = f["a.jpg/b.jpg"]
        m, scores, e = g["matches0"][()], g["matching_scores0"][()], g["angular_error0"][()]
    idx = np.flatnonzero(m != -1)             # hloc's get_matches
    assert set(idx) == set(i0) and ((scores[idx] > 0) & (scores[idx] <= 1)).all() and (scores[m == -1] == 0).all()
    by_kp = dict(zip(i0, err))
    np.testing.assert_array_equal(e[idx], [by_kp[i] for i in idx])
    order = np.argsort(e[idx])
    assert (np.diff(scores[idx][order]) <= 0).all()   # a larger error never scores higher
    for min_match_score in (0.05, 0.2, 0.5):
        kept = idx[scores[idx] > min_match_score]
        assert 0 < len(kept) < len(idx) and e[kept].max() < e[np.setdiff1d(idx, kept)].min()
