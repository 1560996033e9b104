"""Each track's point polished to least squares in pixels, through each observation's camera model.

First on a first-order metric (`cameras.pixel_metric`: each camera model
linearised once, at the observed ray; `refine_metric`), then Gauss-Newton
on the exact pixel residuals (`exact_reprojection`), since where a model
bends fast (strong radial distortion) the first-order optimum stops short
of the exact one.
"""
import numpy as np
from numba import njit, prange

from .._geometry import ray_error, solve3
from ..cameras import camera_groups, project, to_cam

_NJ = dict(cache=True, error_model="numpy", fastmath={"contract"})

@njit(**_NJ)
def _sq_residual(x, d, c, G):
    """|G (X - c)|^2 / (d . (X - c))^2: the squared tangent-plane error of X
    seen along ray d from c, in the metric G (see `retriangulate_tracks`)."""
    v0, v1, v2 = x[0] - c[0], x[1] - c[1], x[2] - c[2]
    dv = d[0] * v0 + d[1] * v1 + d[2] * v2
    g0 = G[0, 0] * v0 + G[0, 1] * v1 + G[0, 2] * v2
    g1 = G[1, 0] * v0 + G[1, 1] * v1 + G[1, 2] * v2
    return (g0 * g0 + g1 * g1) / (dv * dv)


@njit(parallel=True, **_NJ)
def refine_metric(X, ptr, inlier, dirs, centres, G, iters, eps, out, out_err, out_take):
    """Multi-view refinement over each track's inliers: iteratively reweighted
    least squares on sum_k |G_k (X - c_k)|^2 / (d_k . (X - c_k))^2.
    A track takes the refined point (out_take) only if that cost did not grow
    and no inlier's angular error left eps; out_err holds every observation's
    angular error against the point the track ends with."""
    for k in prange(len(ptr) - 1):
        x0, x1, x2 = X[k, 0], X[k, 1], X[k, 2]
        c0 = 0.0
        n_in = 0
        for o in range(ptr[k], ptr[k + 1]):
            if inlier[o]:
                c0 += _sq_residual(X[k], dirs[o], centres[o], G[o])
                n_in += 1
        if n_in < 2:
            out_take[k] = False
            continue
        for _ in range(iters):
            # normal equations A x = b of the weighted quadratic at fixed weights
            a00 = a01 = a02 = a11 = a12 = a22 = b0 = b1 = b2 = 0.0
            for o in range(ptr[k], ptr[k + 1]):
                if not inlier[o]:
                    continue
                d, c = dirs[o], centres[o]
                dv = d[0] * (x0 - c[0]) + d[1] * (x1 - c[1]) + d[2] * (x2 - c[2])
                w = 1.0 / (dv * dv)
                for r in range(2):
                    g0, g1, g2 = G[o, r, 0], G[o, r, 1], G[o, r, 2]
                    gc = w * (g0 * c[0] + g1 * c[1] + g2 * c[2])
                    a00 += w * g0 * g0
                    a01 += w * g0 * g1
                    a02 += w * g0 * g2
                    a11 += w * g1 * g1
                    a12 += w * g1 * g2
                    a22 += w * g2 * g2
                    b0 += gc * g0
                    b1 += gc * g1
                    b2 += gc * g2
            # the symmetric 3x3 system A y = b; stop if singular
            y0, y1, y2, ok = solve3(a00, a01, a02, a11, a12, a22, -b0, -b1, -b2)
            if not ok:
                break
            step = abs(y0 - x0) + abs(y1 - x1) + abs(y2 - x2)
            x0, x1, x2 = y0, y1, y2
            if step <= 1e-10 * (abs(x0) + abs(x1) + abs(x2)):
                break
        x = np.array([x0, x1, x2])
        c1 = 0.0
        take = np.isfinite(x0) and np.isfinite(x1) and np.isfinite(x2)
        for o in range(ptr[k], ptr[k + 1]):
            if inlier[o]:
                c1 += _sq_residual(x, dirs[o], centres[o], G[o])
                if not ray_error(x, dirs[o], centres[o]) <= eps:
                    take = False
        take = take and c1 <= c0
        out_take[k] = take
        if take:
            out[k] = x
            for o in range(ptr[k], ptr[k + 1]):
                out_err[o] = ray_error(x, dirs[o], centres[o])


# --- exact reprojection least squares ------------------------------------------
#
# The first-order metric (`cameras.pixel_metric`) linearises each camera
# model once, at the observed ray. Where the model bends fast (strong radial
# distortion) its optimum stops short of the exact one, so `refine=
# "reprojection"` follows it with Gauss-Newton steps on the exact pixel
# residuals, re-linearised at the current point through the camera model
# itself (forward differences in the camera frame). A step is kept per track
# only where it lowers the exact sum of squares.

@njit(parallel=True, **_NJ)
def _gauss_newton(X, tptr, tracks, r, J, out):
    """out[k] = X[k] + the Gauss-Newton step of track tracks[i] from its
    residuals r (n, 2) and world Jacobians J (n, 2, 3), rows tptr[i]:tptr[i+1]."""
    for i in prange(len(tracks)):
        k = tracks[i]
        a = np.zeros((3, 3))
        g = np.zeros(3)   # J^T r, the gradient of half the sum of squares
        for o in range(tptr[i], tptr[i + 1]):
            for m in range(2):
                for u in range(3):
                    g[u] += J[o, m, u] * r[o, m]
                    for w in range(3):
                        a[u, w] += J[o, m, u] * J[o, m, w]
        y0, y1, y2, ok = solve3(a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2], g[0], g[1], g[2])
        out[k, 0], out[k, 1], out[k, 2] = X[k, 0] + y0, X[k, 1] + y1, X[k, 2] + y2   # y = 0 if singular


def _pixels(scene, X, rows, jacobian=False):
    """Residuals (n, 2) in pixels of the observations `rows` against their
    track's point X[track_of[rows]]; with `jacobian` also d pixels / d X
    (n, 2, 3), world frame."""
    images = scene.track_image[rows]
    xc = to_cam(scene, X[scene.track_of[rows]], images)
    xy = scene.track_xy[rows]
    r = np.empty((len(rows), 2))
    J = np.empty((len(rows), 2, 3)) if jacobian else None
    for cam, sel in camera_groups(scene, images):
        p = xc[sel]
        uv = project(cam, p, check_cheirality=False)
        r[sel] = uv - xy[sel]
        if jacobian:
            h = 1e-7 * np.linalg.norm(p, axis=1)
            Jc = np.empty((len(p), 2, 3))
            for i in range(3):
                q = p.copy()
                q[:, i] += h
                Jc[:, :, i] = (project(cam, q, check_cheirality=False) - uv) / h[:, None]
            J[sel] = Jc @ scene.rotations[images[sel]]   # d xc / d X = R
    r[~np.isfinite(r).all(1)] = np.inf
    return r, J


def exact_reprojection(scene, X, inlier, iters=4):
    """Gauss-Newton on the exact reprojection errors of each track's inliers
    (inlier (M,) bool) from X (T, 3), in place; returns X."""
    rows = np.flatnonzero(inlier)
    if not len(rows):
        return X
    track = scene.track_of[rows]
    tracks, first = np.unique(track, return_index=True)
    tptr = np.append(first, len(rows)).astype(np.int64)
    T = len(X)

    def cost(r):
        return np.bincount(track, (r ** 2).sum(1), minlength=T)

    r, J = _pixels(scene, X, rows, jacobian=True)
    c0 = cost(r)
    for it in range(iters):
        Y = X.copy()
        _gauss_newton(X, tptr, tracks, np.nan_to_num(r), np.nan_to_num(J), Y)
        r1, J1 = _pixels(scene, Y, rows, jacobian=it + 1 < iters)
        c1 = cost(r1)
        better = c1 < c0
        if not better.any():
            break
        X[better] = Y[better]
        c0 = np.where(better, c1, c0)
        keep = better[track]
        r[keep] = r1[keep]
        if J1 is not None:
            J[keep] = J1[keep]
    return X
