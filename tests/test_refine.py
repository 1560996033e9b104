"""--refine angular | reprojection | none, each against an independent
optimum of its own criterion: scipy's Nelder-Mead (angular criteria) and
least_squares with pycolmap's projection (pixels)."""
import math

import numpy as np
import pycolmap
import pytest
from scipy.optimize import least_squares, minimize

import angtri
from angtri import tracks
from angtri.cameras import observations, pixel_metric, project
from angtri.synthetic import synthetic_model


def _angles(obs, k, rows, X):
    d, c = obs.dirs[rows], obs.centres[rows]
    v = X - c
    return np.arctan2(np.linalg.norm(np.cross(d, v), axis=1), (d * v).sum(1))


def _angle_list(obs, rows):
    """X (3,) -> the same angles as `_angles`, in plain Python floats: for
    Nelder-Mead's 10^4-10^5 calls per track on 3-7 rays (7x faster than
    numpy on arrays this short)."""
    data = [tuple(obs.dirs[o].tolist()) + tuple(obs.centres[o].tolist()) for o in rows]

    def angles(X):
        x0, x1, x2 = X.tolist()
        out = []
        for d0, d1, d2, c0, c1, c2 in data:
            v0, v1, v2 = x0 - c0, x1 - c1, x2 - c2
            a, b, c = d1 * v2 - d2 * v1, d2 * v0 - d0 * v2, d0 * v1 - d1 * v0
            out.append(math.atan2(math.sqrt(a * a + b * b + c * c), d0 * v0 + d1 * v1 + d2 * v2))
        return out
    return angles


CRITERIA = {"l1": sum, "l2": lambda th: sum(math.sin(a) ** 2 for a in th),
            "midpoint": lambda th: sum(math.sin(a) ** 2 for a in th), "linf": max}
# Relative gaps allowed: Nelder-Mead's own precision here is ~1e-14; l1 is
# minimised with each term smoothed as sqrt(theta^2 + 1e-24), so within
# n 1e-12 rad of the sum (~1e-10 of it), and where its optimum lies a few
# 1e-10 rad off a ray the iterations may stop ~1e-9 short; linf is the limit
# of p-norms up to p = 2^22, within ln(n) / 2^22 at worst.
TOLERANCE = {"l1": 1e-8, "l2": 1e-12, "midpoint": 1e-12, "linf": 1e-6}


@pytest.mark.parametrize("kind", ["pinhole", "fisheye"])
@pytest.mark.parametrize("method", ["l1", "l2", "linf", "midpoint"])
def test_angular_refine_reaches_the_methods_own_optimum(kind, method):
    rec, gt = synthetic_model(kind, n_points=120, n_images=7, seed=11)
    obs = observations(rec)
    ours = tracks.retriangulate_tracks(obs, method, refine="angular")
    pairwise = tracks.retriangulate_tracks(obs, method, refine="none")
    crit = CRITERIA[method]
    gaps, gains, on_ray = [], [], 0
    for k in np.flatnonzero(ours.kept)[:20]:
        rows = np.arange(obs.ptr[k], obs.ptr[k + 1])[ours.inlier[obs.ptr[k]:obs.ptr[k + 1]]]
        angles = _angle_list(obs, rows)
        np.testing.assert_allclose(angles(ours.points[k]), _angles(obs, k, rows, ours.points[k]),
                                   rtol=1e-12, atol=1e-15)
        f = lambda X: crit(angles(X))  # noqa: E731
        best = min(minimize(f, x0, method="Nelder-Mead",
                            options=dict(xatol=1e-11, fatol=1e-17, maxfev=20000)).fun
                   for x0 in (pairwise.points[k], ours.points[k]))
        gaps.append(f(ours.points[k]) / best - 1)
        gains.append(f(pairwise.points[k]) / best - 1)
        on_ray += _angles(obs, k, rows, ours.points[k]).min() < 1e-10
    assert max(gaps) <= TOLERANCE[method], max(gaps)
    assert np.median(gains) > 1e-3   # the pairwise point is not already the optimum
    if method == "l1":   # l1's optimum often lies on one ray (a kink): covered here
        assert on_ray >= 3


def test_methods_give_different_clouds():
    """A new user's check: --method changes the result (with the old pixel
    refinement the four methods agreed to 1e-11)."""
    rec, _ = synthetic_model("pinhole", n_points=200, seed=4)
    obs = observations(rec)
    pts = {m: angtri.retriangulate(rec, m, observations=obs) for m in angtri.METHODS}
    for a in pts:
        for b in pts:
            if a < b and {a, b} != {"l2", "midpoint"}:
                common = min(len(pts[a].points), len(pts[b].points))
                d = np.linalg.norm(pts[a].points[:common] - pts[b].points[:common], axis=1)
                assert np.median(d) > 1e-4, (a, b)
    # midpoint refines as l2 (its criterion, the sum of squared sines)
    np.testing.assert_allclose(pts["midpoint"].points, pts["l2"].points, atol=1e-9)


def test_refine_none_is_the_winning_pairs_two_view_point():
    rec, _ = synthetic_model("fisheye", n_points=80, n_images=5, seed=12)
    obs = observations(rec)
    res = tracks.retriangulate_tracks(obs, "l1", refine="none")
    np.testing.assert_array_equal(res.points, res.pairwise_points)
    # each kept point is the l1 two-view solution of some pair of its track:
    # it lies exactly on one of its rays (l1 corrects only the other)
    for k in np.flatnonzero(res.kept)[:30]:
        rows = np.arange(obs.ptr[k], obs.ptr[k + 1])
        assert _angles(obs, k, rows, res.points[k]).min() < 1e-9


def _exact_rms(rec, obs, X, inlier, kept, starts):
    """RMS pixel error of the exact per-track least-squares optimum (scipy,
    pycolmap's projection), and of the points X, over the inliers."""
    exact = ours = n = 0.0
    for k in kept:
        rows = np.arange(obs.ptr[k], obs.ptr[k + 1])[inlier[obs.ptr[k]:obs.ptr[k + 1]]]

        def r(x):
            xc = obs.cam_points(np.repeat(x[None], len(rows), 0), rows)
            out = np.empty((len(rows), 2))
            for i, o in enumerate(rows):
                out[i] = project(rec.cameras[int(obs.camera_ids[o])], xc[i:i + 1],
                                 check_cheirality=False)[0] - obs.xy[o]
            return out.ravel()
        exact += min(2 * least_squares(r, x0[k], method="lm", xtol=1e-15, ftol=1e-15,
                                       gtol=1e-15).cost for x0 in starts)
        ours += (r(X[k]) ** 2).sum()
        n += len(rows)
    return math.sqrt(exact / n), math.sqrt(ours / n)


def test_reprojection_refine_is_the_exact_least_squares_with_strong_distortion():
    """SIMPLE_RADIAL with k1 = -15: the first-order metric alone stops short
    of the exact optimum; the Gauss-Newton polish on the exact residuals
    reaches it."""
    rec, gt = synthetic_model("radial", n_points=300, n_images=6, seed=3)
    obs = observations(rec)
    full = tracks.retriangulate_tracks(obs, "l1", refine="reprojection", cameras=rec.cameras)
    first = tracks.retriangulate_tracks(obs, "l1", refine="reprojection",
                                        metric=pixel_metric(rec.cameras, obs))
    kept = np.flatnonzero(full.kept & first.kept)[:150]
    truth = np.full_like(full.points, np.nan)
    truth[kept] = [gt[int(obs.point_ids[k])] for k in kept]
    starts = (full.points, first.points, truth)
    exact, ours = _exact_rms(rec, obs, full.points, full.inlier, kept, starts)
    _, first_order = _exact_rms(rec, obs, first.points, full.inlier, kept, starts)
    assert ours <= exact * (1 + 1e-6), (ours, exact)
    assert first_order > exact * (1 + 1e-6), (first_order, exact)   # the polish matters here


@pytest.mark.realdata
def test_reprojection_refine_is_exact_on_lund_door(realdata):
    rec = pycolmap.Reconstruction()
    rec.read_text(str(realdata / "lund_door_colmap" / "colmap_ground_truth"))
    obs = observations(rec)
    res = angtri.retriangulate(rec, refine="reprojection", observations=obs).tracks
    kept = np.flatnonzero(res.kept)[::200][:100]
    exact, ours = _exact_rms(rec, obs, res.points, res.inlier, kept, (res.points, res.pairwise_points))
    assert ours <= exact * (1 + 1e-4), (ours, exact)


def test_refine_mode_names():
    assert tracks.refine_mode(True) == "angular" and tracks.refine_mode(False) == "none"
    with pytest.raises(ValueError):
        tracks.refine_mode("pixels")
    rec, _ = synthetic_model("pinhole", n_points=30, seed=1)
    with pytest.raises(ValueError):
        tracks.retriangulate_tracks(observations(rec), refine="reprojection")   # no cameras
