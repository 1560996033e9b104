"""Observations of a COLMAP model as unit bearing rays, and the poses behind them.

`Observations` is the flat, array form of every track in a
`pycolmap.Reconstruction` (CSR: track k owns rows ptr[k]:ptr[k+1]); rays come
from `pycolmap.Camera.cam_ray_from_img` (and `cam_rays` below for the
fisheye case pycolmap folds), so every COLMAP camera model works,
back-facing rays of fisheye and 360-degree cameras included.
"""
from dataclasses import dataclass

import numpy as np
import pycolmap


# pycolmap 4.2 folds fisheye rays beyond 90 degrees off-axis: its unprojection
# of such pixels returns a ray within 60 degrees or so, and its projection of
# a back-facing point lands on the wrong side of the image. For the
# equidistant OPENCV_FISHEYE model (r = f theta (1 + k1 theta^2 + ...)) we
# evaluate the model both ways here, so 180+ degree lenses work; every other
# model goes through pycolmap.
_OPENCV_FISHEYE = "OPENCV_FISHEYE"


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


def cam_rays(cam, xy):
    """(N, 3) unit rays in the camera frame of pixels xy (N, 2)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if cam.model_name == _OPENCV_FISHEYE:
        return _fisheye_rays(np.asarray(cam.params), xy)
    return np.asarray(cam.cam_ray_from_img(xy)).reshape(-1, 3)


def project(cam, xc, check_cheirality=True):
    """(N, 2) pixels of camera-frame points xc (N, 3); NaN where they do not
    project (behind a perspective camera when check_cheirality)."""
    xc = np.asarray(xc, dtype=np.float64).reshape(-1, 3)
    if cam.model_name == _OPENCV_FISHEYE:
        return _fisheye_project(np.asarray(cam.params), xc)
    return np.asarray(cam.img_from_cam(xc, check_cheirality=check_cheirality)).reshape(-1, 2)


@dataclass
class Observations:
    point_ids: np.ndarray   # (T,) original point3D ids
    ptr: np.ndarray         # (T+1,) int64 CSR offsets into the rows below
    image_ids: np.ndarray   # (M,) image id of each observation
    point2D_idx: np.ndarray  # (M,)
    xy: np.ndarray          # (M, 2) pixels
    rays: np.ndarray        # (M, 3) unit rays in the camera frame
    R: np.ndarray           # (M, 3, 3) cam_from_world rotation of the image
    t: np.ndarray           # (M, 3) cam_from_world translation
    dirs: np.ndarray        # (M, 3) rays in the world frame
    centres: np.ndarray     # (M, 3) camera centres in the world frame

    @property
    def track_lengths(self):
        return np.diff(self.ptr)

    @property
    def row_track(self):
        """(M,) index of the track each observation row belongs to."""
        return np.repeat(np.arange(len(self.ptr) - 1), self.track_lengths)


def pose_arrays(rigid):
    """(R (3,3), t (3,)) of a pycolmap.Rigid3d."""
    return np.asarray(rigid.rotation.matrix()), np.asarray(rigid.translation)


def observations(rec: pycolmap.Reconstruction) -> Observations:
    """Every observation of every 3D point of `rec`, grouped by track."""
    point_ids = np.array(sorted(rec.points3D), dtype=np.int64)
    lengths = np.empty(len(point_ids), np.int64)
    image_ids, p2d = [], []
    for k, pid in enumerate(point_ids):
        els = rec.points3D[pid].track.elements
        lengths[k] = len(els)
        image_ids.extend(e.image_id for e in els)
        p2d.extend(e.point2D_idx for e in els)
    image_ids = np.array(image_ids, dtype=np.int64)
    p2d = np.array(p2d, dtype=np.int64)
    m = len(image_ids)
    xy, rays = np.empty((m, 2)), np.empty((m, 3))
    R, t = np.empty((m, 3, 3)), np.empty((m, 3))
    for iid in np.unique(image_ids):
        rows = np.flatnonzero(image_ids == iid)
        img = rec.images[int(iid)]
        pts = img.points2D
        xy[rows] = np.array([pts[int(j)].xy for j in p2d[rows]]).reshape(-1, 2)
        rays[rows] = cam_rays(rec.cameras[img.camera_id], xy[rows])
        R[rows], t[rows] = pose_arrays(img.cam_from_world())
    dirs = np.einsum("mji,mj->mi", R, rays)           # R^T ray
    centres = -np.einsum("mji,mj->mi", R, t)          # -R^T t
    ptr = np.concatenate([[0], np.cumsum(lengths)])
    return Observations(point_ids, ptr, image_ids, p2d, xy, rays, R, t, dirs, centres)


def reprojection_errors(rec, obs: Observations, points, track_of=None):
    """Pixel distance between each observation and its track's point projected
    by that image's camera model (NaN where the point does not project).

    points (T, 3) world; track_of (M,) maps rows to points (default: CSR).
    """
    if track_of is None:
        track_of = obs.row_track
    X = points[track_of]
    xc = np.einsum("mij,mj->mi", obs.R, X) + obs.t
    err = np.full(len(X), np.nan)
    for iid in np.unique(obs.image_ids):
        rows = np.flatnonzero(obs.image_ids == iid)
        cam = rec.cameras[rec.images[int(iid)].camera_id]
        ok = np.isfinite(xc[rows]).all(1)
        if ok.any():
            uv = project(cam, xc[rows[ok]])
            err[rows[ok]] = np.linalg.norm(uv - obs.xy[rows[ok]], axis=1)
    return err


def pixel_metric(rec, obs: Observations, step=1e-6):
    """(M, 3, 3) metric Q per observation: for a world point X seen from the
    observation's centre c along its world ray d, (X-c)^T Q (X-c) / (d.(X-c))^2
    is, to first order, its squared reprojection error in pixels.

    Q = G^T G with G = J E^T: E (3x2) an orthonormal basis normal to d, J the
    2x2 Jacobian of the camera model's projection with respect to the
    gnomonic coordinates of the ray in that basis (finite differences through
    `Camera.img_from_cam`, so any COLMAP model works). Where the projection
    has no finite Jacobian (e.g. an equirectangular pole), Q falls back to
    s^2 (I - d d^T) with s the image's median pixel scale.
    """
    r = obs.rays
    helper = np.where(np.abs(r[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    e1 = np.cross(r, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(r, e1)
    J = np.full((len(r), 2, 2), np.nan)
    for iid in np.unique(obs.image_ids):
        rows = np.flatnonzero(obs.image_ids == iid)
        cam = rec.cameras[rec.images[int(iid)].camera_id]
        u0 = project(cam, r[rows], check_cheirality=False)
        for a, e in enumerate((e1, e2)):
            u = project(cam, r[rows] + step * e[rows], check_cheirality=False)
            J[rows, :, a] = (u - u0) / step
    E = np.stack([np.einsum("mji,mj->mi", obs.R, e) for e in (e1, e2)], axis=2)  # world
    G = J @ np.swapaxes(E, 1, 2)
    Q = np.swapaxes(G, 1, 2) @ G
    bad = ~np.isfinite(Q).all(axis=(1, 2))
    if bad.any():
        scale2 = np.abs(np.linalg.det(np.where(np.isfinite(J), J, np.nan)))
        for iid in np.unique(obs.image_ids[bad]):
            rows = obs.image_ids == iid
            s2 = np.nanmedian(scale2[rows]) if np.isfinite(scale2[rows]).any() else 1.0
            sel = rows & bad
            d = obs.dirs[sel]
            Q[sel] = s2 * (np.eye(3) - d[:, :, None] * d[:, None, :])
    return Q
