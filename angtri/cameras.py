"""Pixels <-> unit bearing rays for every COLMAP camera model, and the rays of a scene's tracks.

angtri evaluates the perspective models with a closed form itself, in
parallel kernels (SIMPLE_PINHOLE and PINHOLE both ways; SIMPLE_RADIAL,
RADIAL and OPENCV projection), and OPENCV_FISHEYE both ways, since pycolmap
4.2 folds fisheye rays beyond 90 degrees off-axis (its unprojection of such
pixels returns a ray within 60 degrees or so). Every other model, and the
iterative unprojection of the distorted ones, goes through
`pycolmap.Camera` (`cam_ray_from_img`, `img_from_cam`); pycolmap is the
reference in the tests. A camera is a `scene.Camera` or a `pycolmap.Camera`.

Rays are unit vectors in the camera frame, any direction: fisheye and
EQUIRECTANGULAR cameras give back-facing rays. Pixels follow COLMAP (the
centre of the top-left pixel is (0.5, 0.5)).
"""
import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .scene import Scene

_OPENCV_FISHEYE = "OPENCV_FISHEYE"
OWN_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", _OPENCV_FISHEYE)   # both ways without pycolmap
_DBL_EPSILON = float(np.finfo(np.float64).eps)


def _pycolmap_camera(cam):
    return cam.pycolmap() if hasattr(cam, "pycolmap") else cam


# --- OPENCV_FISHEYE: r = f theta (1 + k1 theta^2 + ...), any theta up to pi ----------------

def _fisheye_rays(params, xy):
    fx, fy, cx, cy, k1, k2, k3, k4 = params
    a, b = (xy[:, 0] - cx) / fx, (xy[:, 1] - cy) / fy
    theta_d = np.hypot(a, b)
    th = theta_d.copy()
    for _ in range(20):  # Newton on theta (1 + k1 t^2 + ...) = theta_d
        t2 = th * th
        f = th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
        df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        th = th - f / df
    s = np.where(theta_d > 0, np.sin(th) / np.where(theta_d > 0, theta_d, 1), 1.0)
    return np.column_stack([a * s, b * s, np.cos(th)])


def _fisheye_project(params, xc):
    fx, fy, cx, cy, k1, k2, k3, k4 = params
    r = np.hypot(xc[:, 0], xc[:, 1])
    th = np.arctan2(r, xc[:, 2])
    t2 = th * th
    theta_d = th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    s = np.where(r > 0, theta_d / np.where(r > 0, r, 1), 0.0)
    uv = np.column_stack([fx * xc[:, 0] * s + cx, fy * xc[:, 1] * s + cy])
    uv[~np.isfinite(xc).all(1)] = np.nan
    return uv


# --- the perspective models in closed form (COLMAP's formulas) -------------------------------
# Parameters as (fx, fy, cx, cy, k1, k2, p1, p2).

def _closed_form(cam):
    """(distorted, the 8 parameters) of a closed-form model, else None."""
    name, p = cam.model_name, [float(v) for v in cam.params]
    if name == "SIMPLE_PINHOLE":
        return False, np.array([p[0], p[0], p[1], p[2], 0, 0, 0, 0], np.float64)
    if name == "PINHOLE":
        return False, np.array(p + [0, 0, 0, 0], np.float64)
    if name in ("SIMPLE_RADIAL", "RADIAL"):
        k = p[3:] + [0.0] * (5 - len(p))
        return True, np.array([p[0], p[0], p[1], p[2], k[0], k[1], 0, 0], np.float64)
    if name == "OPENCV":
        return True, np.array(p, np.float64)
    return None


@njit(inline="always", cache=True, error_model="numpy")
def _closed_pixel(distorted, p, x, y, z, check):
    """COLMAP's ImgFromCam of camera-frame (x, y, z): NaN where |z| is below
    machine epsilon and, with `check` (its cheirality test), where z is."""
    if abs(z) < _DBL_EPSILON or (check and z < _DBL_EPSILON):
        return np.nan, np.nan
    u, v = x / z, y / z
    if distorted:
        k1, k2, p1, p2 = p[4], p[5], p[6], p[7]
        u2, uv, v2 = u * u, u * v, v * v
        r2 = u2 + v2
        radial = k1 * r2 + k2 * r2 * r2
        u, v = (u + (u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u2)),
                v + (v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v2)))
    return p[0] * u + p[2], p[1] * v + p[3]


@njit(parallel=True, cache=True, error_model="numpy")
def _project_closed(distorted, p, xc, check, out):
    for m in prange(len(xc)):
        out[m, 0], out[m, 1] = _closed_pixel(distorted, p, xc[m, 0], xc[m, 1], xc[m, 2], check)


@njit(parallel=True, cache=True, error_model="numpy")
def _pinhole_rays(p, xy, out):
    """COLMAP's CamFromImg of a pinhole, normalised."""
    fx, fy, cx, cy = p[0], p[1], p[2], p[3]
    for m in prange(len(xy)):
        u, v = (xy[m, 0] - cx) / fx, (xy[m, 1] - cy) / fy
        n = math.sqrt(u * u + v * v + 1.0)
        out[m, 0], out[m, 1], out[m, 2] = u / n, v / n, 1.0 / n


def cam_rays(cam, xy):
    """(N, 3) unit rays in the camera frame of pixels xy (N, 2); NaN where
    the model has no ray for a pixel."""
    xy = np.ascontiguousarray(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
    if cam.model_name == _OPENCV_FISHEYE:
        return _fisheye_rays(np.asarray(cam.params, np.float64), xy)
    closed = _closed_form(cam)
    if closed is not None and not closed[0]:
        out = np.empty((len(xy), 3))
        _pinhole_rays(closed[1], xy, out)
        return out
    return np.asarray(_pycolmap_camera(cam).cam_ray_from_img(xy)).reshape(-1, 3)


def project(cam, xc, check_cheirality=True):
    """(N, 2) pixels of camera-frame points xc (N, 3); NaN where they do not
    project (behind a perspective camera when check_cheirality)."""
    xc = np.ascontiguousarray(np.asarray(xc, dtype=np.float64).reshape(-1, 3))
    if cam.model_name == _OPENCV_FISHEYE:
        return _fisheye_project(np.asarray(cam.params, np.float64), xc)
    closed = _closed_form(cam)
    if closed is not None:
        out = np.empty((len(xc), 2))
        _project_closed(closed[0], closed[1], xc, bool(check_cheirality), out)
        return out
    return np.asarray(_pycolmap_camera(cam).img_from_cam(xc, check_cheirality=check_cheirality)).reshape(-1, 2)


def pixel_angle(cam):
    """Angle (radians) one pixel spans at the image centre."""
    c = np.array([[cam.width / 2, cam.height / 2], [cam.width / 2 + 1, cam.height / 2]])
    r = cam_rays(cam, c)
    return float(np.arctan2(np.linalg.norm(np.cross(r[0], r[1])), r[0] @ r[1]))


# --- a scene's observations as world rays ---------------------------------------------------

def group(keys):
    """(key, rows) for each distinct key of an integer array, in key order."""
    if not len(keys):
        return []
    lo, hi = int(keys.min()), int(keys.max())
    if lo == hi:
        return [(lo, np.arange(len(keys)))]
    order = np.argsort(keys, kind="stable")
    uniq, start = np.unique(keys[order], return_index=True)
    bounds = np.append(start, len(keys))
    return [(int(k), order[bounds[i]:bounds[i + 1]]) for i, k in enumerate(uniq)]


def camera_groups(scene: Scene, image_rows):
    """(Camera, rows) for each camera among the images `image_rows` (M,);
    rows is slice(None) where one camera has them all (no gathers)."""
    cids = scene.camera_ids[image_rows]
    if len(scene.cameras) == 1 or (len(cids) and (cids == cids[0]).all()):
        return [(scene.cameras[int(cids[0])], slice(None))] if len(cids) else []
    return [(scene.cameras[c], rows) for c, rows in group(cids)]


@dataclass
class TrackRays:
    """Every observation of a scene's tracks as a ray (M of them, in track order).

    rays     (M, 3) unit rays in the camera frame (None once a caller drops them)
    dirs     (M, 3) the same rays in the world frame
    centres  (M, 3) the observing camera's centre, world frame
    """
    rays: np.ndarray
    dirs: np.ndarray
    centres: np.ndarray


def track_rays(scene: Scene) -> TrackRays:
    """The rays of every observation of `scene`'s tracks."""
    rows = scene.track_image
    xy = scene.track_xy
    groups = camera_groups(scene, rows)
    if len(groups) == 1:
        rays = np.ascontiguousarray(cam_rays(groups[0][0], xy))
    else:
        rays = np.empty((len(xy), 3))
        for cam, r in groups:
            rays[r] = cam_rays(cam, xy[r])
    dirs, centres = np.empty_like(rays), np.empty_like(rays)
    _to_world(np.ascontiguousarray(scene.rotations), np.ascontiguousarray(scene.centres), rows, rays,
              dirs, centres)
    return TrackRays(rays, dirs, centres)


@njit(parallel=True, cache=True)
def _to_world(R, C, idx, v, out, centres):
    """out = R[idx]^T v row-wise (camera-frame vectors in the world frame),
    centres = C[idx], in one pass."""
    for m in prange(len(idx)):
        k = idx[m]
        for i in range(3):
            out[m, i] = R[k, 0, i] * v[m, 0] + R[k, 1, i] * v[m, 1] + R[k, 2, i] * v[m, 2]
            centres[m, i] = C[k, i]


def to_cam(scene: Scene, X, image_rows):
    """World points X (n, 3) in the frames of the images `image_rows` (n,)."""
    out = np.empty((len(image_rows), 3))
    _to_cam(np.ascontiguousarray(scene.rotations), scene.trans, np.asarray(image_rows, np.int64),
            np.ascontiguousarray(X, dtype=np.float64), out)
    return out


@njit(parallel=True, cache=True)
def _to_cam(R, t, idx, X, out):
    for m in prange(len(idx)):
        k = idx[m]
        for i in range(3):
            out[m, i] = R[k, i, 0] * X[m, 0] + R[k, i, 1] * X[m, 1] + R[k, i, 2] * X[m, 2] + t[k, i]


# --- reprojection errors ----------------------------------------------------------------------

def reprojection_errors(scene: Scene, points=None, tracks=None, out=None):
    """(M,) pixel distance between each observation of `scene` and its
    track's point (points (T, 3), default scene.xyz) projected by that
    image's camera; NaN where it does not project (behind a perspective
    camera, or no point). tracks: a bool (T,) mask of the tracks to measure
    (the others' rows of `out`, or NaN, are left as they are)."""
    X = np.ascontiguousarray(scene.xyz if points is None else points, dtype=np.float64)
    rows, xy = scene.track_image, scene.track_xy
    err = np.full(len(rows), np.nan) if out is None else out
    mask = np.ones(scene.num_points, np.bool_) if tracks is None else np.asarray(tracks, np.bool_)
    seen = np.bincount(rows, minlength=scene.num_images) > 0
    cids = np.unique(scene.camera_ids[seen])
    closed = [_closed_form(scene.cameras[int(c)]) for c in cids]
    if len(cids) and None not in closed:   # pose, projection and distance in one pass
        _closed_errors(np.ascontiguousarray(scene.rotations), scene.trans, rows, scene.track_ptr, X, mask,
                       np.searchsorted(cids, scene.camera_ids), np.array([c[0] for c in closed], np.bool_),
                       np.array([c[1] for c in closed], np.float64).reshape(-1, 8), xy, err)
        return err
    sel = np.flatnonzero(mask[scene.track_of])
    xc = to_cam(scene, X[scene.track_of[sel]], rows[sel])
    for cam, r in camera_groups(scene, rows[sel]):
        err[sel[r]] = np.linalg.norm(project(cam, xc[r]) - xy[sel[r]], axis=1)   # NaN in, NaN out
    return err


@njit(parallel=True, cache=True, error_model="numpy")
def _closed_errors(R, t, idx, ptr, X, mask, image_camera, distorted, P, xy, out):
    for k in prange(len(ptr) - 1):
        if not mask[k]:
            continue
        for m in range(ptr[k], ptr[k + 1]):
            j = idx[m]
            x = R[j, 0, 0] * X[k, 0] + R[j, 0, 1] * X[k, 1] + R[j, 0, 2] * X[k, 2] + t[j, 0]
            y = R[j, 1, 0] * X[k, 0] + R[j, 1, 1] * X[k, 1] + R[j, 1, 2] * X[k, 2] + t[j, 1]
            z = R[j, 2, 0] * X[k, 0] + R[j, 2, 1] * X[k, 1] + R[j, 2, 2] * X[k, 2] + t[j, 2]
            c = image_camera[j]
            u, v = _closed_pixel(distorted[c], P[c], x, y, z, True)
            dx, dy = u - xy[m, 0], v - xy[m, 1]
            out[m] = math.sqrt(dx * dx + dy * dy)


# --- the first-order pixel metric of each observation ---------------------------------------

@njit(parallel=True, cache=True)
def _tangent_basis(r, e1, e2):
    """Orthonormal e1, e2 normal to each unit ray r."""
    for m in prange(len(r)):
        x, y, z = r[m, 0], r[m, 1], r[m, 2]
        if abs(x) < 0.9:   # e1 = r x (1, 0, 0)
            a, b, c = 0.0, z, -y
        else:              # e1 = r x (0, 1, 0)
            a, b, c = -z, 0.0, x
        n = np.sqrt(a * a + b * b + c * c)
        a, b, c = a / n, b / n, c / n
        e1[m, 0], e1[m, 1], e1[m, 2] = a, b, c
        e2[m, 0], e2[m, 1], e2[m, 2] = y * c - z * b, z * a - x * c, x * b - y * a


def tangent_basis(r):
    """(e1, e2): orthonormal bases (M, 3) of the planes normal to unit rays r."""
    r = np.ascontiguousarray(r, dtype=np.float64)
    e1, e2 = np.empty_like(r), np.empty_like(r)
    _tangent_basis(r, e1, e2)
    return e1, e2


@njit(parallel=True, cache=True)
def _metric(U, step, e1, e2, R, idx, G):
    """G = J [R^T e1, R^T e2]^T per observation, J the finite-difference
    Jacobian from the pixels U[0] of the ray and U[1], U[2] of the ray moved
    by step along e1, e2. Returns where J is not finite."""
    bad = np.zeros(len(idx), np.bool_)
    for m in prange(len(idx)):
        k = idx[m]
        j00 = (U[1, m, 0] - U[0, m, 0]) / step
        j10 = (U[1, m, 1] - U[0, m, 1]) / step
        j01 = (U[2, m, 0] - U[0, m, 0]) / step
        j11 = (U[2, m, 1] - U[0, m, 1]) / step
        for i in range(3):
            w1 = R[k, 0, i] * e1[m, 0] + R[k, 1, i] * e1[m, 1] + R[k, 2, i] * e1[m, 2]
            w2 = R[k, 0, i] * e2[m, 0] + R[k, 1, i] * e2[m, 1] + R[k, 2, i] * e2[m, 2]
            G[m, 0, i] = j00 * w1 + j01 * w2
            G[m, 1, i] = j10 * w1 + j11 * w2
        bad[m] = not np.isfinite(j00 * j11 - j01 * j10)
    return bad


def angular_metric(dirs):
    """(M, 2, 3) float32 G whose rows span the plane normal to each world ray:
    the pure angular metric (tan^2 of the error) for the refinement."""
    e1, e2 = tangent_basis(dirs)
    return np.stack([e1, e2], axis=1).astype(np.float32)


def pixel_metric(scene: Scene, rays: TrackRays, step=1e-6):
    """(M, 2, 3) float32 metric G per observation: for a world point X seen
    from the observation's centre c along its world ray d, |G (X-c)|^2 /
    (d.(X-c))^2 is, to first order, its squared reprojection error in
    pixels.

    G = J E^T: E (3x2) an orthonormal basis normal to d, J the 2x2 Jacobian
    of the camera model's projection with respect to the gnomonic coordinates
    of the ray in that basis (finite differences through the camera model, so
    any COLMAP model works). Where the projection has no finite Jacobian
    (an equirectangular pole), G falls back to s E^T with s^2 the median
    |det J| of up to 1000 of the camera's other observations. float32 is
    plenty for a weighting and halves the memory traffic.
    """
    r = np.ascontiguousarray(rays.rays)
    e1, e2 = tangent_basis(r)
    U = np.empty((3, len(r), 2))
    groups = camera_groups(scene, scene.track_image)
    for cam, rows in groups:
        rr = r[rows]
        U[0, rows] = project(cam, rr, check_cheirality=False)
        U[1, rows] = project(cam, rr + step * e1[rows], check_cheirality=False)
        U[2, rows] = project(cam, rr + step * e2[rows], check_cheirality=False)
    G = np.empty((len(r), 2, 3), np.float32)
    bad = _metric(U, step, e1, e2, np.ascontiguousarray(scene.rotations), scene.track_image, G)
    if bad.any():
        for _, rows in groups:
            rows = np.arange(len(r))[rows]
            good, sel = rows[~bad[rows]], rows[bad[rows]]
            if not len(sel):
                continue
            g = G[good[:1000]].astype(np.float64)
            s2 = float(np.median(np.abs(np.linalg.det(g @ np.swapaxes(g, 1, 2))) ** 0.5)) \
                if len(g) else 1.0
            G[sel] = np.sqrt(s2) * angular_metric(rays.dirs[sel])
    return G
