"""--refine reprojection against the exact per-track least squares (scipy, through each camera model)."""
import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from angtri.cameras import pixel_metric, project, to_cam, track_rays
from angtri.io import colmap
from angtri.synthetic import synthetic_model
from angtri.tracks import retriangulate_tracks


def exact_rms(scene, X, inlier, kept, starts):
    """RMS pixel error of the exact per-track optimum (scipy's LM through
    `cameras.project`, pycolmap's formulas), and of the points X, over the inliers."""
    exact = ours = n = 0.0
    for k in kept:
        s, e = scene.track_ptr[k], scene.track_ptr[k + 1]
        rows = np.arange(s, e)[inlier[s:e]]

        def r(x):
            xc = to_cam(scene, np.repeat(x[None], len(rows), 0), scene.track_image[rows])
            out = np.empty((len(rows), 2))
            for i, o in enumerate(rows):
                out[i] = project(scene.camera(scene.track_image[o]), xc[i:i + 1], check_cheirality=False)[0] \
                    - scene.track_xy[o]
            return out.ravel()
        exact += min(2 * least_squares(r, x0[k], method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15).cost
                     for x0 in starts)
        ours += (r(X[k]) ** 2).sum()
        n += len(rows)
    return math.sqrt(exact / n), math.sqrt(ours / n)


def test_reprojection_refine_is_the_exact_least_squares_with_strong_distortion():
    """SIMPLE_RADIAL with k1 = -15: the first-order metric alone stops short
    of the exact optimum; the Gauss-Newton polish on the exact residuals
    reaches it."""
    scene, truth = synthetic_model("radial", n_points=300, n_images=6, seed=3)
    rays = track_rays(scene)
    full = retriangulate_tracks(scene, rays, refine="reprojection", max_reproj_error=None)
    kept = np.flatnonzero(full.kept)[:150]
    # the first-order fit alone, on the same inliers
    from angtri.tracks.reprojection import refine_metric
    first = full.pairwise_points.copy()
    err, take = full.errors.copy(), np.empty(scene.num_points, bool)
    refine_metric(np.nan_to_num(full.pairwise_points), scene.track_ptr, full.inlier, rays.dirs, rays.centres,
                  pixel_metric(scene, rays), 3, math.radians(2), first, err, take)
    gt = np.full_like(full.points, np.nan)
    gt[kept] = truth[kept]
    starts = (full.points, first, gt)
    exact, ours = exact_rms(scene, full.points, full.inlier, kept, starts)
    _, first_order = exact_rms(scene, first, full.inlier, kept, starts)
    assert ours <= exact * (1 + 1e-6), (ours, exact)
    assert first_order > exact * (1 + 1e-6), (first_order, exact)   # the polish matters here


@pytest.mark.realdata
def test_reprojection_refine_is_exact_on_lund_door(realdata):
    scene = colmap.read_model(realdata / "lund_door_colmap" / "colmap_ground_truth")
    res = retriangulate_tracks(scene, refine="reprojection", max_reproj_error=None)
    kept = np.flatnonzero(res.kept)[::200][:100]
    exact, ours = exact_rms(scene, res.points, res.inlier, kept, (res.points, res.pairwise_points))
    assert ours <= exact * (1 + 1e-4), (ours, exact)
