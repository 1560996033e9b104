"""Two-view triangulation on unit bearing rays (Lee & Civera, ICCV 2019).

Methods: "midpoint", "l1" (min θ0+θ1), "l2" (min sin²θ0+sin²θ1) and "linf"
(min max(θ0, θ1)), all in closed form and globally optimal in their own
criterion over the epipolar planes through the baseline, followed by the
paper's discard rules (cheirality, max angular error, min parallax).
"""
from enum import IntEnum

import numpy as np

from . import _kernels

METHODS = ("midpoint", "l1", "l2", "linf")
_CHUNK = 16384  # points per kernel call: keeps the angle scratch in cache


class Status(IntEnum):
    """Why a point was kept or discarded, in order of precedence (high last)."""
    OK = 0
    BEHIND = 1          # cheirality: a depth <= 0
    LARGE_ERROR = 2     # max(θ0, θ1) > max_error
    LOW_PARALLAX = 3    # angle between the corrected rays < min_parallax
    DEGENERATE = 4      # non-finite input, or (corrected) rays parallel


class Triangulation:
    """Per-point result of a triangulation.

    points   (N, 3) float64, in camera 1's frame (world frame from
             `triangulate_world`); NaN where status is DEGENERATE.
    status   (N,) int8 of `Status` values.
    errors   (N, 2) float64, radians: angle between each observed ray and the
             ray from its camera centre to the returned point.
    parallax (N,) float64, radians: angle at the point between the two rays.

    `errors` and `parallax` are computed when first read (then kept), so a
    caller that needs only points and status never pays for the angles; they
    are computed from the rays given and the points returned, so leave both
    unchanged until then.
    """
    __slots__ = ("points", "status", "_errors", "_parallax", "_lazy")

    def __init__(self, points, status, errors=None, parallax=None, lazy=None):
        self.points, self.status = points, status
        self._errors, self._parallax, self._lazy = errors, parallax, lazy

    def _angles(self):
        if self._errors is None:
            self._errors, self._parallax = self._lazy()
            self._lazy = None

    @property
    def errors(self) -> np.ndarray:
        self._angles()
        return self._errors

    @property
    def parallax(self) -> np.ndarray:
        self._angles()
        return self._parallax

    @property
    def valid(self) -> np.ndarray:
        return self.status == Status.OK

    def __len__(self):
        return len(self.status)


def _as_rays(a, name):
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    return a


def _as_pose(R, t, n):
    R = np.ascontiguousarray(R, dtype=np.float64)
    t = np.ascontiguousarray(t, dtype=np.float64)
    R = R.reshape(1, 3, 3) if R.shape == (3, 3) else R
    t = t.reshape(1, 3) if t.shape == (3,) else t
    if R.ndim != 3 or R.shape[1:] != (3, 3) or R.shape[0] not in (1, n):
        raise ValueError(f"R must have shape (3, 3) or ({n}, 3, 3), got {R.shape}")
    if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] not in (1, n):
        raise ValueError(f"t must have shape (3,) or ({n}, 3), got {t.shape}")
    if np.any(np.einsum("ij,ij->i", t, t) == 0.0):
        raise ValueError("|t| = 0: two views with the same centre cannot triangulate")
    ortho = np.abs(np.einsum("nki,nkj->nij", R, R) - np.eye(3)).max(axis=(1, 2))
    if not (np.all(ortho <= 1e-6) and np.all(np.linalg.det(R) > 0)):
        raise ValueError("R is not a rotation (orthonormal with det +1, within 1e-6)")
    return R, t


def _thresholds(max_error, min_parallax):
    """The kernels' (cos, sin) of max_error and of min_parallax, radians
    checked. Disabled rules: an error can never exceed pi, a parallax never
    be below 0."""
    for name, v in (("max_error", max_error), ("min_parallax", min_parallax)):
        if v is not None and not (0 <= v <= np.pi / 2):
            raise ValueError(f"{name} is in radians, between 0 and pi/2 (got {v!r}; "
                             "degrees passed by mistake?)")
    return _cos_sin(max_error, np.pi) + _cos_sin(min_parallax, 0.0)


def points_and_status(rays0, rays1, t, method, max_error=None, min_parallax=None, out=None):
    """`triangulate(rays0, rays1, I, t, ...)`'s points and status alone, for
    callers that need no angles (retriangulate's hypotheses: 10 per track),
    the inputs taken as they are: (N, 3) float64 C-contiguous rays,
    per-point t (N, 3) with |t| > 0, R the identity. out: (points (N, 3),
    status (N,) int8) to fill."""
    R = np.eye(3).reshape(1, 3, 3)
    points, status, _, _ = _per_point(rays0, rays1, R, t, method, _thresholds(max_error, min_parallax),
                                      angles=False, out=out)
    return points, status


def _per_point(f0, f1, R, t, method, th, angles=True, out=None):
    """(points, status, errors, parallax) from the per-point kernels, in
    chunks whose angle scratch stays in cache; one vectorised sqrt and
    arctan2 per chunk turns its angle pairs into radians (errors and
    parallax None without `angles`)."""
    n = len(f0)
    kernel = _kernels.KERNELS[method]
    points, status = (np.empty((n, 3)), np.empty(n, np.int8)) if out is None else out
    errors, parallax = (np.empty((n, 2)), np.empty(n)) if angles else (None, None)
    c = min(n, _CHUNK)
    e, x_e, p, x_p = np.empty((c, 2)), np.empty((c, 2)), np.empty(c), np.empty(c)
    for a in range(0, n, _CHUNK):
        b = min(n, a + _CHUNK)
        if angles:
            e, p = errors[a:b], parallax[a:b]
        kernel(f0[a:b], f1[a:b], R[a:b] if len(R) > 1 else R, t[a:b] if len(t) > 1 else t, th,
               points[a:b], status[a:b], e[:b - a], x_e[:b - a], p[:b - a], x_p[:b - a])
        if angles:
            np.arctan2(np.sqrt(e, out=e), x_e[:b - a], out=e)
            np.arctan2(np.sqrt(p, out=p), x_p[:b - a], out=p)
    return points, status, errors, parallax


def _cos_sin(angle, disabled):
    """(cos, sin) of a threshold clipped to [0, pi]; None gives `disabled`."""
    a = disabled if angle is None else min(max(float(angle), 0.0), np.pi)
    return np.cos(a), np.sin(a)


def triangulate(rays0, rays1, R, t, method="l1", *, max_error=None,
                min_parallax=None) -> Triangulation:
    """Triangulate N matches between camera 0 and camera 1.

    rays0, rays1  (N, 3) bearing rays in camera 0 / camera 1, any positive
                  length, any direction (back-facing rays included).
    R, t          (3, 3) and (3,), or per point (N, 3, 3) and (N, 3), with
                  x1 = R @ x0 + t; |t| need not be 1 but must not be 0.
    method        "midpoint", "l1", "l2" or "linf".
    max_error     radians; discard if max(θ0, θ1) exceeds it (None: off).
    min_parallax  radians; discard if the parallax is below it (None: off).
    Returns a `Triangulation` with points in camera 1's frame.
    """
    if method not in _kernels.KERNELS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    f0, f1 = _as_rays(rays0, "rays0"), _as_rays(rays1, "rays1")
    n = len(f0)
    if len(f1) != n:
        raise ValueError(f"rays0 and rays1 differ in length: {n} != {len(f1)}")
    R, t = _as_pose(R, t, n)
    th = _thresholds(max_error, min_parallax)
    if len(R) == 1 and len(t) == 1:
        return _single_pose(f0, f1, R[0], t[0], method, th)
    return Triangulation(*_per_point(f0, f1, R, t, method, th))


def _single_pose(f0, f1, R, t, method, th):
    """One pose for all points: the structure-of-arrays kernels (see
    _kernels), points and status now, the angles on first read."""
    n = len(f0)
    kernel = _kernels.SOA_KERNELS[method]
    th = np.array(th, dtype=np.float64)
    points, status = np.empty((n, 3)), np.empty(n, np.int8)
    none2, none1 = np.empty((0, 2)), np.empty(0)
    kernel(f0, f1, R, t, th, points, status, False, none2, none2, none1, none1)

    def angles():
        # In front of both cameras the angles follow from the point: one
        # vectorised pass (_kernels.soa_angles). Behind a camera the error
        # is the angle to the corrected ray, not to the point (which lies on
        # its back half), and a degenerate point is NaN: those rows take the
        # kernel again, keeping its angle pairs.
        errors, parallax = np.empty((n, 2)), np.empty(n)
        _kernels.soa_angles(f0, f1, R, t, points, errors, parallax)
        redo = np.flatnonzero((status == Status.BEHIND) | (status == Status.DEGENERATE))
        if len(redo):
            errors[redo], parallax[redo] = _pair_angles(kernel, f0[redo], f1[redo], R, t, th)
        return errors, parallax
    return Triangulation(points, status, lazy=angles)


def _pair_angles(kernel, f0, f1, R, t, th):
    """(errors, parallax) from a structure-of-arrays kernel's angle pairs, in
    chunks whose scratch stays in cache; one sqrt + arctan2 per chunk."""
    n = len(f0)
    errors, parallax = np.empty((n, 2)), np.empty(n)
    c = min(n, _CHUNK)
    xs, ss, x_e, x_p = np.empty((c, 3)), np.empty(c, np.int8), np.empty((c, 2)), np.empty(c)
    for a in range(0, n, _CHUNK):
        b = min(n, a + _CHUNK)
        e, p = errors[a:b], parallax[a:b]
        kernel(f0[a:b], f1[a:b], R, t, th, xs[:b - a], ss[:b - a], True, e, x_e[:b - a],
               p, x_p[:b - a])
        np.arctan2(np.sqrt(e, out=e), x_e[:b - a], out=e)
        np.arctan2(np.sqrt(p, out=p), x_p[:b - a], out=p)
    return errors, parallax


def relative_pose(R0, t0, R1, t1):
    """(R, t) with x1 = R x0 + t from two cam_from_world poses (x_cam = R x_w + t).

    Accepts single poses ((3, 3), (3,)) or stacks ((N, 3, 3), (N, 3)).
    """
    R0, t0, R1, t1 = (np.asarray(a, dtype=np.float64) for a in (R0, t0, R1, t1))
    R = R1 @ np.swapaxes(R0, -1, -2)
    t = t1 - np.einsum("...ij,...j->...i", R, t0)
    return R, t


def triangulate_world(rays0, rays1, cam0_from_world, cam1_from_world,
                      method="l1", **thresholds) -> Triangulation:
    """`triangulate` for two cam_from_world poses (R, t), returning world points.

    Each pose is a pair (R (3,3) or (N,3,3), t (3,) or (N,3)) with
    x_cam = R @ x_world + t, COLMAP's convention.
    """
    (R0, t0), (R1, t1) = cam0_from_world, cam1_from_world
    R, t = relative_pose(R0, t0, R1, t1)
    res = triangulate(rays0, rays1, R, t, method, **thresholds)
    R1, t1 = np.asarray(R1, dtype=np.float64), np.asarray(t1, dtype=np.float64)
    # x_world = R1^T (x1 - t1), row-wise for per-point poses.
    world = np.einsum("...ji,...j->...i", R1, res.points - t1)
    return Triangulation(np.ascontiguousarray(world), res.status,
                         lazy=lambda: (res.errors, res.parallax))
