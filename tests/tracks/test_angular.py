"""--refine angular against an independent optimum of each method's own criterion
(scipy's Nelder-Mead in 3D, and for l1 a bounded 1D search along each ray),
at residual scales from 1e-6 to 1e-2 rad."""
import math

import numpy as np
import pytest
from scipy.optimize import minimize, minimize_scalar

from angtri.cameras import track_rays
from angtri.synthetic import synthetic_model
from angtri.tracks import retriangulate_tracks


def angle_list(dirs, centres):
    """X (3,) -> the angular errors of the rays (d, c), in plain Python
    floats: for Nelder-Mead's 10^3-10^4 calls per track on a few rays."""
    data = [tuple(d.tolist()) + tuple(c.tolist()) for d, c in zip(dirs, centres)]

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


def best_value(dirs, centres, X, crit, starts):
    """The lowest criterion found: Nelder-Mead from each start, in steps
    scaled to the track's own error (so it sees the criterion's scale, not
    the scene's), and for a sum of angles the 1D minimum along each ray."""
    angles = angle_list(dirs, centres)
    f = lambda x: crit(angles(x))  # noqa: E731
    depth = float(np.mean(np.linalg.norm(X - centres, axis=1)))
    scale = depth * max(float(np.mean(angles(X))), 1e-15)
    best = f(X)
    for x0 in starts:
        for s in (1.0, 1e-2):
            g = lambda u: f(x0 + scale * s * u)  # noqa: E731
            r = minimize(g, np.zeros(3), method="Nelder-Mead",
                         options=dict(xatol=1e-9, fatol=best * 1e-15, maxfev=3000))
            best = min(best, r.fun)
    if crit is sum:
        for d, c in zip(dirs, centres):
            lam = float(d @ (X - c))
            r = minimize_scalar(lambda l: f(c + l * d), bounds=(lam * (1 - 1e-3), lam * (1 + 1e-3)),
                                method="bounded", options=dict(xatol=lam * 1e-14))
            best = min(best, r.fun)
    return best, f


# The method's criterion may not be lowered by more than 1e-6 relative (the
# acceptance bound); observed gaps are at rounding level for l1 and l2 and
# within linf's p-norm limit (ln n / 2^22).
GAP = 1e-6


@pytest.mark.parametrize("noise_px", [5e-4, 5e-3, 5e-2, 0.5, 5.0])   # f = 500 px: 1e-6 ... 1e-2 rad
@pytest.mark.parametrize("method", ["l1", "l2", "linf"])
def test_angular_refine_reaches_the_methods_own_optimum_at_every_noise_scale(method, noise_px):
    scene, _ = synthetic_model("pinhole", n_points=60, n_images=7, seed=11, pixel_noise=noise_px)
    rays = track_rays(scene)
    ours = retriangulate_tracks(scene, rays, method=method, max_reproj_error=None, max_error=math.radians(10))
    pairwise = retriangulate_tracks(scene, rays, method=method, refine="none", max_error=math.radians(10))
    crit = CRITERIA[method]
    gaps, gains = [], []
    for k in np.flatnonzero(ours.kept)[:12]:
        s, e = scene.track_ptr[k], scene.track_ptr[k + 1]
        rows = np.arange(s, e)[ours.inlier[s:e]]
        best, f = best_value(rays.dirs[rows], rays.centres[rows], ours.points[k], crit,
                             (ours.points[k], pairwise.points[k]))
        gaps.append(1 - best / f(ours.points[k]))
        gains.append(f(pairwise.points[k]) / f(ours.points[k]) - 1)
    assert len(gaps) == 12
    assert max(gaps) <= GAP, (method, noise_px, max(gaps))
    assert np.median(gains) > 1e-3   # the pairwise point is not already the optimum


@pytest.mark.parametrize("kind", ["pinhole", "fisheye"])
@pytest.mark.parametrize("method", ["l1", "l2", "linf", "midpoint"])
def test_angular_refine_reaches_the_optimum_on_wide_angle_tracks(kind, method):
    scene, _ = synthetic_model(kind, n_points=120, n_images=7, seed=11)
    rays = track_rays(scene)
    ours = retriangulate_tracks(scene, rays, method=method, max_reproj_error=None)
    pairwise = retriangulate_tracks(scene, rays, method=method, refine="none")
    gaps, on_ray = [], 0
    for k in np.flatnonzero(ours.kept)[:15]:
        s, e = scene.track_ptr[k], scene.track_ptr[k + 1]
        rows = np.arange(s, e)[ours.inlier[s:e]]
        best, f = best_value(rays.dirs[rows], rays.centres[rows], ours.points[k], CRITERIA[method],
                             (ours.points[k], pairwise.points[k]))
        gaps.append(1 - best / f(ours.points[k]))
        on_ray += min(angle_list(rays.dirs[rows], rays.centres[rows])(ours.points[k])) < 1e-10
    assert max(gaps) <= GAP, max(gaps)
    if method == "l1":   # l1's optimum often lies on one ray (a kink): covered here
        assert on_ray >= 3


def test_methods_give_different_points():
    """--method changes the result (midpoint refines as l2: its criterion,
    the sum of squared sines)."""
    scene, _ = synthetic_model("pinhole", n_points=200, seed=4)
    rays = track_rays(scene)
    pts = {m: retriangulate_tracks(scene, rays, method=m) for m in ("l1", "l2", "linf", "midpoint")}
    for a in pts:
        for b in pts:
            if a < b and {a, b} != {"l2", "midpoint"}:
                both = pts[a].kept & pts[b].kept
                d = np.linalg.norm(pts[a].points[both] - pts[b].points[both], axis=1)
                assert np.median(d) > 1e-4, (a, b)
    both = pts["l2"].kept & pts["midpoint"].kept
    np.testing.assert_allclose(pts["midpoint"].points[both], pts["l2"].points[both], atol=1e-9)


def test_refine_none_is_the_winning_pairs_two_view_point():
    scene, _ = synthetic_model("fisheye", n_points=80, n_images=5, seed=12)
    rays = track_rays(scene)
    res = retriangulate_tracks(scene, rays, method="l1", refine="none", max_reproj_error=None)
    np.testing.assert_array_equal(res.points[res.kept], res.pairwise_points[res.kept])
    # each kept point is the l1 two-view solution of some pair of its track:
    # it lies exactly on one of its rays (l1 corrects only the other)
    for k in np.flatnonzero(res.kept)[:30]:
        rows = np.arange(scene.track_ptr[k], scene.track_ptr[k + 1])
        assert min(angle_list(rays.dirs[rows], rays.centres[rows])(res.points[k])) < 1e-9


def test_a_point_is_not_polished_onto_a_camera_centre():
    """Camera b, 2 m behind a, sees the point at a's centre but for 0.03
    degrees, on the side away from a's ray: l1's sum falls all the way to
    a's centre along a's ray (the rays meet behind b), where a's angle is
    undefined. The polish is refused there; the point stays where it was,
    in front of both, within the error bound."""
    from angtri.tracks.angular import refine_angular
    da = np.array([0.3, 0.0, 1.0]) / math.hypot(0.3, 1.0)
    db = np.array([-0.001, 0.0, 2.0]) / math.hypot(0.001, 2.0)
    dirs, centres = np.array([da, db]), np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -2.0]])
    X0 = np.array([[0.03, 0.0, 0.1]])   # on a's ray, 0.1 m out; 0.85 degrees off b's
    f = angle_list(dirs, centres)
    assert max(f(X0[0])) < math.radians(2.0)
    along = [sum(f(s * da)) for s in (0.1, 0.01, 1e-4, 1e-8)]
    assert along == sorted(along, reverse=True)   # the criterion's infimum is at a's centre
    out, err, take = X0.copy(), np.empty(2), np.empty(1, np.bool_)
    refine_angular(X0, np.array([0, 2]), np.ones(2, np.bool_), dirs, centres, 0, math.radians(2.0),
                   out, err, take)
    assert np.linalg.norm(out[0]) > 1e-3 and np.all(np.isfinite(out[0]))
