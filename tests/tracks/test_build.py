"""The track step (`angtri.tracks.build`): tracks from matches by union-find, the flat joins, and the
step over files (features.h5 + matches.h5 -> model) against the composed command."""
import numpy as np
import pytest

from angtri.tracks.build import build_tracks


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


def test_tracks_from_matches_sorted_once_are_the_same():
    # triangulate sorts the matches once for its rounds (`join_order`)
    from angtri.tracks.build import join_order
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


def test_flat_matches_are_global_int32_ids_and_float32_costs():
    # 13 bytes a match: a 300-frame 1080p video's tracks join 38 M of them
    from angtri.tracks.build import flat_matches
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


def test_the_steps_over_files_give_the_composed_commands_model(tmp_path, monkeypatch):
    """pairs.txt -> features.h5 -> matches.h5 -> model, each step's keyword
    main() over files (as one would run them one by one, or on other
    machines), against `triangulate.compute` in one go: the same points, and
    the written model is the one returned."""
    import pycolmap
    from angtri import features, matches
    from angtri.commands import pairs as pairs_command, triangulate
    from angtri.io import colmap
    from angtri.tracks import build
    from tests.helpers import FIXTURES
    fx = FIXTURES / "multiview_fisheye"
    files = dict(model=fx / "model", images=fx / "images")
    pairs_command.main(model=fx / "model", output=tmp_path / "pairs.txt")
    n_kp = features.main(**files, output=tmp_path / "features.h5")
    stages = matches.main(**files, pairs=tmp_path / "pairs.txt", features=tmp_path / "features.h5",
                          output=tmp_path / "matches.h5")
    got = build.main(**files, pairs=tmp_path / "pairs.txt", features=tmp_path / "features.h5",
                     matches=tmp_path / "matches.h5", output=tmp_path / "sparse")
    whole = triangulate.compute(colmap.read_model(fx / "model", points=False), fx / "images")
    want = whole.scene
    assert want.num_points >= 5000 and got.num_points == want.num_points
    np.testing.assert_allclose(got.xyz, want.xyz, rtol=1e-9, atol=0)
    np.testing.assert_array_equal(got.rgb, want.rgb)
    assert list(n_kp) == [len(want.kp_xy[want.kp_ptr[k]:want.kp_ptr[k + 1]]) for k in range(want.num_images)]
    assert stages == {k: v for k, v in whole.stages.items() if k != "third_view_confirmed"}
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    assert rec.num_points3D() == want.num_points
    # the feature step again on the same file: every image is there, nothing is detected again
    monkeypatch.setattr(features, "detect", lambda *a, **k: pytest.fail("detected again"))
    assert features.main(**files, output=tmp_path / "features.h5") == n_kp


def test_the_track_step_refuses_a_features_file_without_the_images(tmp_path):
    from angtri.io import colmap, h5
    from angtri.io.colmap import ModelError
    from angtri.tracks import build
    from tests.helpers import FIXTURES
    fx = FIXTURES / "multiview_fisheye"
    scene = colmap.read_model(fx / "model", points=False)
    with h5.FeatureStore(tmp_path / "features.h5", {"test": 1}):
        pass
    with h5.MatchStore(tmp_path / "matches.h5", {"test": 1}):
        pass
    with pytest.raises(ModelError, match=f"no keypoints of {scene.num_images} posed images"):
        build.main(model=fx / "model", features=tmp_path / "features.h5", matches=tmp_path / "matches.h5",
                   output=tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_view_the_noise_pruned_still_confirms_its_point():
    """A point left with two inliers by its images' noise (`noise_ratio`)
    was confirmed by more views, so it needs no verified match; one that
    only two views ever saw needs one (`_two_views_verified`)."""
    import dataclasses
    from angtri.tracks.build import _two_views_verified
    from angtri.tracks import retriangulate_tracks
    from tests.tracks.test_tracks import _weak_tail
    scene, _, k = _weak_tail(21)
    tr = retriangulate_tracks(scene, max_reproj_error=4.0, outlier_ratio=3.0, noise_ratio=3.0)
    assert tr.n_inliers[k] == 2 and tr.kept[k]
    two_only = tr.kept & (tr.n_confirmed == 2)
    two_only[np.flatnonzero(tr.kept & (np.arange(len(tr.kept)) != k))[:10]] = True   # and ten made so
    tr = dataclasses.replace(tr, n_confirmed=np.where(two_only, 2, tr.n_confirmed))
    for t in np.flatnonzero(two_only):   # two inliers each
        r = np.arange(scene.track_ptr[t], scene.track_ptr[t + 1])
        tr.inlier[r] = False
        tr.inlier[r[:2]] = True
        tr.n_inliers[t] = 2
    kept = tr.kept.copy()
    out, _ = _two_views_verified(scene, tr, np.empty((0, 2), np.int64))   # no verified match at all
    assert out.kept[k]
    assert not out.kept[two_only].any() and out.kept[~two_only].all()
    np.testing.assert_array_equal(tr.kept, kept)   # a new result: the one given is as it was


def test_tracks_are_a_brute_force_union_of_the_matches_in_order():
    """Against a plain union over every keypoint (a dict of sets), joined in
    `join_order`, a join refused where the two sets share an image: the same
    tracks and the same refusals, over random matches that leave most
    keypoints untouched (the union-find holds only the touched ones)."""
    from angtri.tracks.build import join_order
    rng = np.random.default_rng(11)
    n_kp = [400, 0, 350, 500, 300, 450]
    off = np.concatenate([[0], np.cumsum(n_kp)])
    image_of = np.repeat(np.arange(len(n_kp)), n_kp)
    a, b = [], []
    for i in range(len(n_kp)):
        for j in range(i + 1, len(n_kp)):
            if n_kp[i] and n_kp[j]:
                k = 40
                a += list(off[i] + rng.integers(0, n_kp[i] // 4, k))   # a quarter of the keypoints touched
                b += list(off[j] + rng.integers(0, n_kp[j] // 4, k))
    a, b = np.array(a, np.int32), np.array(b, np.int32)
    cost = rng.uniform(0, 1, len(a)).astype(np.float32)
    ver = rng.random(len(a)) < 0.4
    sets = {}   # root -> set of keypoints
    where = {}
    refused = 0
    for k in join_order(cost, ver):
        x, y = int(a[k]), int(b[k])
        sx, sy = where.get(x, frozenset([x])), where.get(y, frozenset([y]))
        if sx == sy:
            continue
        if {image_of[v] for v in sx} & {image_of[v] for v in sy}:
            refused += 1
            continue
        joined = sx | sy
        for v in joined:
            where[v] = joined
    want = {frozenset((int(image_of[v]), int(v - off[image_of[v]])) for v in s) for s in set(where.values())}
    ptr, img, kp, got_refused, _ = build_tracks(n_kp, (a, b, cost, ver))
    got = {frozenset(zip(img[ptr[t]:ptr[t + 1]].tolist(), kp[ptr[t]:ptr[t + 1]].tolist()))
           for t in range(len(ptr) - 1)}
    assert got_refused == refused > 0 and got == want and len(want) > 50
    for t in range(len(ptr) - 1):   # each track by image
        assert np.all(np.diff(img[ptr[t]:ptr[t + 1]]) > 0)
