"""Many posed images: pairs from poses, tracks from matches, features and matches on disk."""
import numpy as np
import pytest

from angtri import synthetic
from angtri.io.colmap import ModelError
from angtri.multiview import build_tracks, read_pairs, view_overlap
from angtri.scene import Scene, quaternion_from_rotation


def posed_scene(poses, cam=None):
    cam = cam or synthetic.camera("PINHOLE", 640, 480, [500.0, 500.0, 320.0, 240.0])
    n = len(poses)
    return Scene.from_poses({1: cam}, np.arange(1, n + 1), [f"{k}.png" for k in range(n)], np.ones(n),
                            quaternion_from_rotation(np.array([R for R, _ in poses])), [t for _, t in poses])


def test_tracks_never_hold_two_keypoints_of_one_image():
    # images 0, 1, 2; a0-b0 and b0-c0 are good, a1-c0 (worse) would put a0
    # and a1 into one track: refused, the track splits there.
    matches = [(0, [0], 1, [0], [0.1]), (1, [0], 2, [0], [0.2]), (0, [1], 2, [0], [0.9])]
    ptr, img, kp, refused, _ = build_tracks([2, 1, 1], matches)
    assert refused == 1
    tracks = {tuple(zip(img[ptr[k]:ptr[k + 1]], kp[ptr[k]:ptr[k + 1]])) for k in range(len(ptr) - 1)}
    assert tracks == {((0, 0), (1, 0), (2, 0))}
    # the same matches, the bad one first: it wins, the later clash is refused
    matches[2] = (0, [1], 2, [0], [0.0])
    ptr, img, kp, refused, _ = build_tracks([2, 1, 1], matches)
    tracks = {tuple(zip(img[ptr[k]:ptr[k + 1]], kp[ptr[k]:ptr[k + 1]])) for k in range(len(ptr) - 1)}
    assert refused == 1 and tracks == {((0, 1), (2, 0)), ((0, 0), (1, 0))}


def test_view_overlap_any_camera_model():
    cam = synthetic.camera("PINHOLE", 640, 480, [500.0, 500.0, 320.0, 240.0])
    ahead = synthetic.look_at(np.array([0.0, 0, 0]), (0, 0, 5))
    beside = synthetic.look_at(np.array([1.0, 0, 0]), (1, 0, 5))
    behind = synthetic.look_at(np.array([0.5, 0, 0]), (0.5, 0, -5))
    ov = view_overlap([cam, cam, cam], [ahead, beside, behind])
    assert ov[0, 1] > 0.3 and ov[0, 2] == 0 and ov[1, 2] == 0
    sphere = synthetic.camera("EQUIRECTANGULAR", 1024, 512, [1024.0, 512.0])
    ov = view_overlap([cam, sphere], [ahead, behind])  # a 360 camera sees everything
    assert ov[0, 1] > 0.4


def test_pairs_file_names_are_checked(tmp_path):
    f = tmp_path / "pairs.txt"
    f.write_text("view0.jpg view1.jpg\n# comment\nview1.jpg view3.jpg\n")
    assert read_pairs(f, ["view0.jpg", "view1.jpg", "view2.jpg", "view3.jpg"]) == \
        [("view0.jpg", "view1.jpg"), ("view1.jpg", "view3.jpg")]
    f.write_text("view0.jpg nosuch.jpg\n")
    with pytest.raises(ModelError, match="nosuch.jpg"):
        read_pairs(f, ["view0.jpg"])


def test_pairs_from_poses_beyond_twenty_images():
    """30 cameras along a line, all looking ahead: every image gets partners
    (at most PAIRS_PER_IMAGE of its own choosing), its neighbours among them,
    and cameras looking away from each other are never paired."""
    from angtri.multiview import PAIRS_PER_IMAGE, select_pairs
    poses = [synthetic.look_at(np.array([0.3 * k, 0, 0]), (0.3 * k, 0, 10)) for k in range(30)]
    poses.append(synthetic.look_at(np.array([4.5, 0, 0]), (4.5, 0, -10)))   # faces the other way
    pairs, how = select_pairs(posed_scene(poses))
    assert "view overlap" in how
    partners = {i: set() for i in range(len(poses))}
    for a, b in pairs:
        partners[a].add(b)
        partners[b].add(a)
    for k in range(30):
        assert {k - 1, k + 1} & set(range(30)) <= partners[k]
    assert not partners[30]
    assert len(pairs) <= 30 * PAIRS_PER_IMAGE


def test_third_view_confirmation_is_a_triangle_of_matches():
    """Against brute force over random match graphs: a match is confirmed
    exactly when some keypoint of a third image is matched to both ends."""
    from angtri.multiview import third_view_confirmed
    rng = np.random.default_rng(3)
    n_kp = [30, 25, 40, 20]
    off = np.concatenate([[0], np.cumsum(n_kp)])
    image_of = np.repeat(np.arange(4), n_kp)
    matches = []
    for i in range(4):
        for j in range(i + 1, 4):
            k = rng.integers(10, 30)
            matches.append((i, rng.integers(0, n_kp[i], k).astype(np.int32), j,
                            rng.integers(0, n_kp[j], k).astype(np.int32)))
    a = np.concatenate([off[m[0]] + m[1] for m in matches])
    b = np.concatenate([off[m[2]] + m[3] for m in matches])
    got = third_view_confirmed(n_kp, matches)
    nbr = {}
    for u, v in zip(a, b):
        nbr.setdefault(u, set()).add(v)
        nbr.setdefault(v, set()).add(u)
    want = np.array([any(image_of[w] not in (image_of[u], image_of[v]) for w in nbr[u] & nbr[v])
                     for u, v in zip(a, b)])
    np.testing.assert_array_equal(got, want)
    assert 0 < want.sum() < len(want)


def test_image_cache_keeps_the_most_recent_rows(tmp_path):
    # a worker's cache holds the images of the pairs in flight: rows, not
    # only bytes, bound it where the images are small
    from angtri import multiview
    from angtri.io import colmap, h5
    from tests.helpers import FIXTURES
    fx = FIXTURES / "multiview_fisheye"
    scene = colmap.read_model(fx / "model", points=False)
    paths = {k: fx / "images" / n for k, n in enumerate(scene.names)}
    with h5.FeatureStore(tmp_path / "features.h5", {"test": 1}) as store:
        multiview.extract(scene, multiview.ImageCache(scene, paths, store), store)
        cache = multiview.ImageCache(scene, paths, store, rows=2)
        for row in (0, 1, 0, 2, 3, 2):
            np.testing.assert_array_equal(cache.rays(row), cam_rays_of(scene, store, row))
            assert len(cache.rows) <= 2
        assert set(cache.rows) == {3, 2} and {k[1] for k in cache.items} == {3, 2}
        assert cache.bytes == sum(size for _, size in cache.items.values())
        unbounded = multiview.ImageCache(scene, paths, store)
        for row in range(scene.num_images):
            unbounded.features(row)
        assert len(unbounded.rows) == scene.num_images


def cam_rays_of(scene, store, row):
    from angtri.cameras import cam_rays
    return cam_rays(scene.camera(row), store.get(scene.names[row]).xy)


def test_tracks_from_matches_sorted_once_are_the_same():
    # triangulate sorts the matches once for its rounds (`join_order`)
    from angtri.multiview import join_order
    rng = np.random.default_rng(5)
    n_kp = [40, 35, 50, 30, 45]
    off = np.concatenate([[0], np.cumsum(n_kp)])
    a, b = [], []
    for i in range(5):
        for j in range(i + 1, 5):
            k = 60
            a += list(off[i] + rng.integers(0, n_kp[i], k))
            b += list(off[j] + rng.integers(0, n_kp[j], k))
    a, b = np.array(a), np.array(b)
    cost = rng.integers(0, 20, len(a)).astype(float)       # ties: the stable order decides
    ver = rng.random(len(a)) < 0.3
    want = build_tracks(n_kp, (a, b, cost, ver))
    o = join_order(cost, ver)
    got = build_tracks(n_kp, (a[o], b[o], cost[o], ver[o]), ordered=True)
    for w, g in zip(want[:4], got[:4]):
        np.testing.assert_array_equal(w, g)
    assert want[3] > 0 and len(want[0]) > 20
    assert {tuple(p) for p in want[4]} == {tuple(p) for p in got[4]}
    shuffled = rng.permutation(len(a))   # not in order: other tracks (the check can fail)
    bad = build_tracks(n_kp, (a[shuffled], b[shuffled], cost[shuffled], ver[shuffled]), ordered=True)
    assert bad[3] != want[3] or not np.array_equal(bad[2], want[2])


@pytest.mark.parametrize("model, params", [("PINHOLE", [500.0, 480.0, 320.0, 240.0]),
                                           ("OPENCV", [500.0, 480.0, 320.0, 240.0, -0.2, 0.05, 0.001, -0.002])])
def test_view_overlap_fused_projection_is_numpy_s(model, params):
    # closed-form models count their samples in one fused kernel
    from angtri.cameras import project
    from angtri.multiview import _seen_by
    rng = np.random.default_rng(6)
    cam = synthetic.camera(model, 640, 480, params)
    R, t = synthetic.rotation([0.1, -0.2, 0.05]), np.array([0.3, -0.1, 0.5])
    samples = rng.normal(0, 1, (7 * 500, 3)) + [0.0, 0.0, 3.0]
    u, v = project(cam, samples @ R.T + t).T
    want = ((u >= 0) & (u <= 640) & (v >= 0) & (v <= 480)).reshape(7, -1).mean(1)
    got = _seen_by(cam, R, t, samples, 7)
    assert 0.1 < want.mean() < 0.9
    np.testing.assert_allclose(got, want, atol=1.5 / 500)   # a sample on the border may fall either way


def test_flat_matches_are_global_int32_ids_and_float32_costs():
    # 13 bytes a match: a 300-frame 1080p video's tracks join 38 M of them
    from angtri.multiview import flat_matches
    rng = np.random.default_rng(8)
    n_kp = [30, 0, 25, 40]
    matches = [(0, rng.integers(0, 30, 12), 2, rng.integers(0, 25, 12), rng.uniform(0, 0.01, 12)),
               (2, rng.integers(0, 25, 7), 3, rng.integers(0, 40, 7), rng.uniform(0, 0.01, 7), rng.random(7) < 0.5)]
    a, b, cost, ver = flat_matches(n_kp, matches)
    assert a.dtype == b.dtype == np.int32 and cost.dtype == np.float32 and ver.dtype == bool
    want_a = np.concatenate([matches[0][1], 30 + matches[1][1]])     # offsets 0, 30, 30, 55
    want_b = np.concatenate([30 + matches[0][3], 55 + matches[1][3]])
    np.testing.assert_array_equal(a, want_a)
    np.testing.assert_array_equal(b, want_b)
    np.testing.assert_array_equal(cost, np.concatenate([matches[0][4], matches[1][4]]).astype(np.float32))
    np.testing.assert_array_equal(ver, np.r_[np.ones(12, bool), matches[1][5]])
    with pytest.raises(ValueError, match="int32"):
        flat_matches([2**30, 2**30], matches[:1])
