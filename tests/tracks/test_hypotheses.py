"""Which pairs of a track are its hypotheses, and chunking that must not change results."""
import numpy as np

from angtri.cameras import track_rays
from angtri.io import colmap
from angtri.synthetic import synthetic_model, write_orbit_model, write_strip_model
from angtri import tracks
from angtri.tracks import hypotheses as hyp


def test_pair_ranking_order_is_numpys_stable_sort():
    """The pairs' ranking (an insertion sort for a short track) is exactly
    numpy's stable argsort, ties included."""
    rng = np.random.default_rng(3)
    for n in (1, 2, 10, 45, 64, 65, 276):
        v = np.round(rng.normal(size=n), 1)   # many ties
        np.testing.assert_array_equal(hyp._stable_order(v), np.argsort(v, kind="mergesort"))


def test_pair_cap_is_deterministic_and_spreads_observations():
    scene, _ = synthetic_model("pinhole", n_points=50, n_images=8, seed=6)
    dirs = track_rays(scene).dirs
    a1, b1, t1, _ = hyp.hypotheses(scene.track_ptr, dirs, 5)
    a2, b2, t2, _ = hyp.hypotheses(scene.track_ptr, dirs, 5)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(b1, b2)
    L = scene.track_lengths
    np.testing.assert_array_equal(np.bincount(t1, minlength=len(L)), np.minimum(L * (L - 1) // 2, 5))
    for k in np.flatnonzero(L == 8):  # 28 pairs -> 5; each observation in <= 2
        sel = t1 == k
        use = np.bincount(np.concatenate([a1[sel], b1[sel]]) - scene.track_ptr[k], minlength=8)
        assert use.max() <= 2
        assert (a1[sel] != b1[sel]).all()


def test_tracks_in_chunks_equal_one_pass(tmp_path, monkeypatch):
    """The pairwise stage runs over chunks of tracks to bound its memory;
    the chunk size must not change any result, and progress comes per chunk."""
    write_strip_model(tmp_path, 5000, 40, seed=3)
    scene = colmap.read_model(tmp_path)
    rays = track_rays(scene)
    whole = tracks.retriangulate_tracks(scene, rays)
    seen = []
    monkeypatch.setattr(tracks, "HYPOTHESES_PER_CHUNK", 10)   # chunks of 1024 tracks
    parts = tracks.retriangulate_tracks(scene, rays, progress=lambda stage, done, total: seen.append(done))
    assert seen == sorted(seen) and seen[-1] == scene.num_points and len(seen) >= 5
    for f in ("kept", "points", "inlier", "errors", "parallax", "reasons", "reproj"):
        np.testing.assert_array_equal(getattr(whole, f), getattr(parts, f))


def test_long_tracks_pick_pairs_among_spread_rays(tmp_path):
    """Tracks of 100-300 observations: pairs among SPREAD_RAYS rays chosen by
    farthest-point sampling, not all L(L-1)/2; the widest of them is nearly
    the widest pair of the whole track (brute force), and no observation
    fills more than its share of the slots."""
    write_orbit_model(tmp_path, 60, 300, seed=1)
    scene = colmap.read_model(tmp_path)
    rays = track_rays(scene)
    a, b, t, _ = hyp.hypotheses(scene.track_ptr, rays.dirs, 10)
    L = scene.track_lengths
    assert L.min() > hyp.SPREAD_RAYS
    np.testing.assert_array_equal(np.bincount(t, minlength=len(L)), 10)
    for k in range(len(L)):
        d = rays.dirs[scene.track_ptr[k]:scene.track_ptr[k + 1]]
        widest = np.arccos(np.clip(d @ d.T, -1, 1)).max()
        sel = t == k
        chosen = np.arccos(np.clip((rays.dirs[a[sel]] * rays.dirs[b[sel]]).sum(1), -1, 1))
        assert chosen.max() >= 0.97 * widest, (k, chosen.max(), widest)
        use = np.bincount(np.concatenate([a[sel], b[sel]]) - scene.track_ptr[k])
        assert use.max() <= 2
    assert tracks.retriangulate_tracks(scene, rays).kept.all()
