"""retriangulate_tracks end to end: against COLMAP's estimator and ground truth, outliers, the pixel bound."""
import dataclasses
import math

import numpy as np
import pycolmap
import pytest

from angtri.cameras import reprojection_errors, track_rays
from angtri.synthetic import rotation, synthetic_model
from angtri.tracks import FEW_INLIERS, REPROJECTION, retriangulate_tracks


def colmap_estimator(scene):
    """pycolmap.estimate_triangulation track by track, COLMAP's defaults."""
    opts = pycolmap.EstimateTriangulationOptions()
    opts.min_tri_angle = math.radians(1.5)
    opts.ransac.max_error = math.radians(2.0)
    opts.ransac.random_seed = 0
    cams = [scene.camera(k).pycolmap() for k in range(scene.num_images)]
    poses = [pycolmap.Rigid3d(pycolmap.Rotation3d(scene.rotations[k]), scene.trans[k]) for k in range(scene.num_images)]
    X = np.full((scene.num_points, 3), np.nan)
    for k in range(scene.num_points):
        rows = scene.track_image[scene.track_ptr[k]:scene.track_ptr[k + 1]]
        out = pycolmap.estimate_triangulation(scene.track_xy[scene.track_ptr[k]:scene.track_ptr[k + 1]],
                                              [poses[i] for i in rows], [cams[i] for i in rows], opts)
        if out is not None:
            X[k] = out["xyz"]
    return X


# Pinhole with isotropic pixel noise: both are near maximum likelihood and
# tie (each wins about half the points), so the bound there allows 6%.
# Wide-angle cameras are where angular errors pay: there ours must be no
# worse. Under Gaussian pixel noise the maximum-likelihood refinements are
# reprojection (COLMAP's own criterion) and, nearly, l2's sum of squared
# sines; l1's optimum (the default) is the robust one.
@pytest.mark.parametrize("method,refine", [("l1", "reprojection"), ("l2", "angular")])
@pytest.mark.parametrize("kind,slack", [("pinhole", 1.06), ("fisheye", 1.0), ("equirect", 1.0)])
def test_synthetic_3d_error_no_worse_than_colmap(kind, slack, method, refine):
    scene, truth = synthetic_model(kind, n_points=800, n_images=6, seed=3)
    rays = track_rays(scene)
    ours = retriangulate_tracks(scene, rays, method=method, refine=refine)
    theirs = colmap_estimator(scene)
    kept_theirs = np.isfinite(theirs).all(1)
    assert ours.kept.mean() >= kept_theirs.mean() > 0.85
    both = ours.kept & kept_theirs
    err_ours = np.linalg.norm(ours.points - truth, axis=1)[both]
    err_theirs = np.linalg.norm(theirs - truth, axis=1)[both]
    assert np.median(err_ours) <= slack * np.median(err_theirs)
    assert np.mean(err_ours < err_theirs) >= 0.5
    assert np.median(err_ours) < 0.1  # the scene spans several units
    if kind != "pinhole":  # wide-angle cameras: inliers far off the optical axis
        off_axis = np.degrees(np.arctan2(np.linalg.norm(rays.rays[:, :2], axis=1), rays.rays[:, 2]))
        assert (off_axis[ours.inlier] > 90).sum() > 50


def test_every_method_and_refinement_agree_roughly_with_the_truth():
    scene, truth = synthetic_model("pinhole", n_points=200, seed=4)
    rays = track_rays(scene)
    for method in ("l1", "l2", "linf", "midpoint"):
        for refine in ("angular", "reprojection", "none"):
            r = retriangulate_tracks(scene, rays, method=method, refine=refine)
            assert np.median(np.linalg.norm(r.points[r.kept] - truth[r.kept], axis=1)) < 0.1, (method, refine)
            assert (r.n_inliers[r.kept] >= 2).all() and (r.n_inliers[~r.kept] == 0).all()
            assert (r.errors[r.inlier] <= math.radians(2)).all()


def test_an_outlier_observation_is_rejected():
    scene, truth = synthetic_model("pinhole", n_points=60, n_images=6, seed=7)
    rays = track_rays(scene)
    k = int(np.argmax(scene.track_lengths))
    o = scene.track_ptr[k]
    axis = np.cross(rays.dirs[o], [0.0, 1.0, 0.0])
    rays.dirs[o] = rotation(0.1 * axis / np.linalg.norm(axis)) @ rays.dirs[o]   # 5.7 degrees off
    r = retriangulate_tracks(scene, rays)
    assert r.kept[k] and not r.inlier[o]
    assert np.linalg.norm(r.points[k] - truth[k]) < 0.1


def test_no_inlier_is_left_above_the_pixel_bound():
    """With the bound (COLMAP's 4 px filter, here 1 px on 1-px noise)
    every inlier reprojects within it, measured independently by the
    camera model; the observations it drops are counted, tracks left with
    too few inliers are dropped for that reason, and the rest of each
    track is refined again."""
    scene, truth = synthetic_model("pinhole", n_points=300, n_images=6, seed=8)
    rays = track_rays(scene)
    free = retriangulate_tracks(scene, rays, max_reproj_error=None)
    bound = retriangulate_tracks(scene, rays, max_reproj_error=1.0)
    e_free = reprojection_errors(scene, np.nan_to_num(free.points))
    assert (e_free[free.inlier] > 1.0).sum() > 50   # the bound has work to do
    e = reprojection_errors(scene, np.nan_to_num(bound.points))
    assert (e[bound.inlier] <= 1.0).all()
    np.testing.assert_array_equal(e[bound.inlier], bound.reproj[bound.inlier])
    assert bound.dropped_reproj >= (free.inlier & ~bound.inlier & free.kept[scene.track_of]).sum() - \
        (free.inlier & ~bound.kept[scene.track_of]).sum()
    assert (bound.reasons[free.kept & ~bound.kept] == REPROJECTION).all() and (free.kept & ~bound.kept).any()
    assert (bound.n_inliers[bound.kept] >= 2).all()
    # a track that lost an observation was refined again: it moved from where it was
    lost = np.flatnonzero(bound.kept & (bound.n_inliers < free.n_inliers))
    assert np.median(np.linalg.norm(bound.points[lost] - free.points[lost], axis=1)) > 1e-6


def test_min_track_length_drops_shorter_tracks():
    scene, _ = synthetic_model("pinhole", n_points=200, n_images=6, seed=9)
    r = retriangulate_tracks(scene, min_track_length=6)
    assert (r.n_inliers[r.kept] >= 6).all() and (r.reasons == FEW_INLIERS).any()


def test_outlier_ratio_drops_what_its_tracks_median_disowns():
    """An observation 3 px off in a track whose others reproject within
    0.1 px is dropped with outlier_ratio 3 (a wrong keypoint of another
    point), kept without it (under the 4 px bound); clean tracks keep
    every observation; nothing within the 1.5 px floor is dropped."""
    from angtri.tracks import OUTLIER_FLOOR_PX
    scene, truth = synthetic_model("pinhole", n_points=100, n_images=6, seed=11, point_noise=0.0,
                                   pixel_noise=0.05)
    k = int(np.argmax(scene.track_lengths))
    o = scene.track_ptr[k]
    kp = scene.kp_xy.copy()
    kp[scene.kp_ptr[scene.track_image[o]] + scene.track_kp[o]] += [3.0, 0.0]
    moved = dataclasses.replace(scene, kp_xy=kp)
    loose = retriangulate_tracks(moved, max_reproj_error=4.0)
    strict = retriangulate_tracks(moved, max_reproj_error=4.0, outlier_ratio=3.0)
    assert loose.inlier[o] and not strict.inlier[o] and strict.kept[k]
    others = np.ones(moved.num_observations, bool)
    others[o] = False
    np.testing.assert_array_equal(strict.inlier[others], loose.inlier[others])
    e = reprojection_errors(moved, np.nan_to_num(strict.points))
    assert (e[strict.inlier] <= OUTLIER_FLOOR_PX).all()


def test_image_medians_are_numpys_per_image():
    from angtri.tracks import image_medians
    rng = np.random.default_rng(3)
    for _ in range(100):
        M, n_images = int(rng.integers(0, 300)), int(rng.integers(1, 12))
        v, image, rows = rng.random(M), rng.integers(0, n_images, M), rng.random(M) < 0.7
        got = image_medians(v, image, rows, n_images, at_least=5)
        for i in range(n_images):
            mine = rows & (image == i)
            want = np.median(v[mine]) if mine.sum() >= 5 else (np.median(v[rows]) if rows.any() else np.nan)
            assert got[i] == pytest.approx(want, nan_ok=True)


def _weak_tail(seed):
    """A pinhole scene with 0.2 px keypoint noise, a fifth of its
    observations 1.3 px further off (an image's weakest keypoints, within
    the track median's 1.5 px floor), and
    one track with four of its six observations 2 px off; (scene, the
    offset rows, that track)."""
    scene, _ = synthetic_model("pinhole", n_points=300, n_images=6, seed=seed, point_noise=0.0, pixel_noise=0.2)
    rng = np.random.default_rng(seed)
    weak = rng.random(scene.num_observations) < 0.2
    k = int(np.flatnonzero(scene.track_lengths == 6)[0])
    rows = np.arange(scene.track_ptr[k], scene.track_ptr[k + 1])
    weak[rows] = False
    angle = rng.uniform(0, 2 * np.pi, scene.num_observations)
    shift = np.where(weak, 1.3, 0.0)
    shift[rows[:4]] = 2.0
    kp = scene.kp_xy.copy()
    g = scene.kp_ptr[scene.track_image] + scene.track_kp
    kp[g] += shift[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    return dataclasses.replace(scene, kp_xy=kp), weak, k


def test_noise_ratio_prunes_each_images_tail_but_keeps_its_points():
    """noise_ratio 3: after the pixel bound, an inlier over 3x its image's
    median error (measured on what the bound left, here by numpy) leaves
    its track unless it is one of the track's two best; every point stays,
    refined again where it lost some, the mean error falls, and
    n_confirmed keeps the views the bound had confirmed."""
    scene, weak, k = _weak_tail(21)
    base = retriangulate_tracks(scene, max_reproj_error=4.0, outlier_ratio=3.0)
    pruned = retriangulate_tracks(scene, max_reproj_error=4.0, outlier_ratio=3.0, noise_ratio=3.0)
    np.testing.assert_array_equal(pruned.kept, base.kept)
    assert not (pruned.inlier & ~base.inlier).any()
    lost = base.inlier & ~pruned.inlier
    assert pruned.dropped_noise == lost.sum() and lost[weak].mean() > 0.6 and lost[~weak].mean() < 0.1
    np.testing.assert_array_equal(pruned.n_confirmed, base.n_inliers)
    assert pruned.n_inliers[k] == 2 and pruned.n_confirmed[k] == 6
    # each image's bound, from the base model's errors (the pixel bound's result)
    e0 = reprojection_errors(scene, np.nan_to_num(base.points))
    noise = np.array([3 * np.median(e0[base.inlier & (scene.track_image == i)]) for i in range(scene.num_images)])
    e = reprojection_errors(scene, np.nan_to_num(pruned.points))
    for t in np.flatnonzero(pruned.kept):
        r = np.arange(scene.track_ptr[t], scene.track_ptr[t + 1])
        r = r[pruned.inlier[r]]
        two_best = r[np.argsort(e[r])[:2]]
        over = r[e[r] > noise[scene.track_image[r]] + 1e-9]
        assert np.isin(over, two_best).all()
    assert e[pruned.inlier].mean() < 0.85 * e0[base.inlier].mean()
    moved = pruned.kept & (pruned.n_inliers < base.n_inliers)
    assert np.median(np.linalg.norm(pruned.points[moved] - base.points[moved], axis=1)) > 1e-6


def test_depth_outliers_are_the_two_view_floaters():
    """Three cameras before a wall 10 m off, its points seen by all three or
    by two; points placed along the rays of wall points at 1 m (floaters,
    seen by two views or three) and at 0.8 or 0.3 of the wall's distance
    (relief, nearer objects): only the floaters are flagged."""
    from types import SimpleNamespace

    from angtri.cameras import project
    from angtri.scene import Scene, quaternion_from_rotation
    from angtri.synthetic import camera, look_at
    from angtri.tracks import depth_outliers
    rng = np.random.default_rng(7)
    cam = camera("SIMPLE_PINHOLE", 640, 480, [500.0, 320.0, 240.0])
    poses = [look_at(np.array([x, 0.0, 0.0]), np.array([x, 0.0, 10.0])) for x in (-0.5, 0.0, 0.5)]
    wall = np.column_stack([rng.uniform(-4, 4, 600), rng.uniform(-3, 3, 600), np.full(600, 10.0)])
    C1 = -poses[1][0].T @ poses[1][1]
    kind = rng.choice(["three", "two", "floater", "floater3", "relief", "object"], len(wall),
                      p=[0.5, 0.25, 0.06, 0.04, 0.1, 0.05])
    X = wall.copy()
    floater = np.isin(kind, ["floater", "floater3"])
    X[floater] = C1 + (wall[floater] - C1) / 10.0        # 1 m from camera 1
    X[kind == "relief"] = C1 + 0.8 * (wall[kind == "relief"] - C1)
    obj = (kind == "object") | ((np.abs(wall[:, 0] - 2) < 0.8) & (np.abs(wall[:, 1]) < 0.8) & (kind != "floater"))
    X[obj] = C1 + 0.3 * (wall[obj] - C1)                # a box 3 m off, seen over the wall
    views = [(0, 1, 2) if k in ("three", "floater3") else (1, 2) for k in kind]
    kps, seen = [[], [], []], [[] for _ in X]   # keypoints per image; (image, keypoint) per point
    for c, (R, t) in enumerate(poses):
        xy = project(cam, X @ R.T + t)
        for j, v in enumerate(views):
            if c in v:
                seen[j].append((c, len(kps[c])))
                kps[c].append(xy[j])
    qs = quaternion_from_rotation(np.array([p[0] for p in poses]))
    scene = Scene.from_poses({1: cam}, [1, 2, 3], ["a", "b", "c"], [1, 1, 1], qs, np.array([p[1] for p in poses]),
                             keypoints=[np.array(k) for k in kps])
    n = np.array([len(v) for v in views])
    obs_img = np.array([c for s in seen for c, _ in s])
    obs_kp = np.array([i for s in seen for _, i in s])
    scene = scene.with_points(np.arange(1, len(X) + 1), X, np.zeros((len(X), 3)), np.zeros(len(X)),
                              np.r_[0, np.cumsum(n)], obs_img, obs_kp)
    result = SimpleNamespace(kept=np.ones(len(X), bool), n_confirmed=n, inlier=np.ones(len(obs_img), bool),
                             points=X)
    flagged = depth_outliers(scene, result)
    truth = floater & ~obj
    assert flagged[truth].all() and truth.sum() >= 40
    assert not flagged[~truth].any() and obj.sum() >= 40
    # a dropped track is no neighbour and is not judged
    result.kept[truth] = False
    result.inlier &= result.kept[scene.track_of]
    assert not depth_outliers(scene, result).any()
