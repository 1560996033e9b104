"""Multi-view tracks from two-view hypotheses.

Every pair of a track's observations is a hypothesis, triangulated by
`angtri.triangulate` with the discard rules; survivors are scored against all
the track's observations and the best one wins (see `retriangulate`).
"""
import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from .cameras import Observations
from .triangulate import Status, relative_pose, triangulate

_NJ = dict(cache=True, error_model="numpy")


@njit(**_NJ)
def _pair_cap(L, max_pairs):
    return min(L * (L - 1) // 2, max_pairs)


@njit(parallel=True, **_NJ)
def _select_pairs(ptr, dirs, max_pairs, offsets, out_a, out_b, out_track):
    """Widest-parallax pairs of each track, deterministic.

    Pairs are ranked by the angle between their world rays (widest first,
    ties by index). When a track has more pairs than `max_pairs`, a first
    pass lets each observation take part in at most max(2, ceil(2K/L)) pairs,
    so that one outlying ray cannot fill every slot; a second pass fills any
    remaining slots from the same ranking.
    """
    for k in prange(len(ptr) - 1):
        s, L = ptr[k], ptr[k + 1] - ptr[k]
        K = _pair_cap(L, max_pairs)
        if K == 0:
            continue
        P = L * (L - 1) // 2
        cosines = np.empty(P)
        ia = np.empty(P, np.int64)
        ib = np.empty(P, np.int64)
        q = 0
        for i in range(L):
            for j in range(i + 1, L):
                d0, d1 = dirs[s + i], dirs[s + j]
                cosines[q] = d0[0] * d1[0] + d0[1] * d1[1] + d0[2] * d1[2]
                ia[q], ib[q] = i, j
                q += 1
        order = np.argsort(cosines, kind="mergesort")  # widest angle first
        o = offsets[k]
        if K == P:
            for q in range(P):
                out_a[o + q], out_b[o + q] = s + ia[order[q]], s + ib[order[q]]
                out_track[o + q] = k
            continue
        cap = max(2, (2 * K + L - 1) // L)
        used = np.zeros(L, np.int64)
        taken = np.zeros(P, np.bool_)
        n = 0
        for rnd in range(2):
            for q in range(P):
                if n == K:
                    break
                p = order[q]
                if taken[p] or (rnd == 0 and (used[ia[p]] >= cap or used[ib[p]] >= cap)):
                    continue
                taken[p] = True
                used[ia[p]] += 1
                used[ib[p]] += 1
                out_a[o + n], out_b[o + n] = s + ia[p], s + ib[p]
                out_track[o + n] = k
                n += 1


@njit(**_NJ)
def _obs_error(X, d, c):
    """Angle between world ray d and the direction from centre c to X."""
    v0, v1, v2 = X[0] - c[0], X[1] - c[1], X[2] - c[2]
    x0 = d[1] * v2 - d[2] * v1
    x1 = d[2] * v0 - d[0] * v2
    x2 = d[0] * v1 - d[1] * v0
    return math.atan2(math.sqrt(x0 * x0 + x1 * x1 + x2 * x2),
                      d[0] * v0 + d[1] * v1 + d[2] * v2)


@njit(parallel=True, **_NJ)
def _score(X, track_of, ptr, dirs, centres, eps, norm, out_cost, out_inliers):
    """Inlier count and cost (over inliers: 0 sum, 1 sum of squares, 2 max) of
    each hypothesis X[h] against every observation of its track."""
    for h in prange(len(X)):
        k = track_of[h]
        cost, n = 0.0, 0
        for o in range(ptr[k], ptr[k + 1]):
            e = _obs_error(X[h], dirs[o], centres[o])
            if e <= eps:
                n += 1
                if norm == 0:
                    cost += e
                elif norm == 1:
                    cost += e * e
                else:
                    cost = max(cost, e)
        out_cost[h], out_inliers[h] = cost, n


@njit(**_NJ)
def _sq_residual(x, d, c, Q):
    """(X - c)^T Q (X - c) / (d . (X - c))^2: the squared tangent-plane error
    of X seen along ray d from c, in the metric Q (see `retriangulate_tracks`)."""
    v = x - c
    dv = d[0] * v[0] + d[1] * v[1] + d[2] * v[2]
    q = 0.0
    for i in range(3):
        for j in range(3):
            q += v[i] * Q[i, j] * v[j]
    return q / (dv * dv)


@njit(parallel=True, **_NJ)
def _refine(X, ptr, inlier, dirs, centres, Q, iters, out, out_cost0, out_cost1):
    """Multi-view refinement over each track's inliers: iteratively reweighted
    least squares on sum_k (X - c_k)^T Q_k (X - c_k) / (d_k . (X - c_k))^2.
    Also returns that cost before and after."""
    for k in prange(len(ptr) - 1):
        x = X[k].copy()
        c0 = 0.0
        for o in range(ptr[k], ptr[k + 1]):
            if inlier[o]:
                c0 += _sq_residual(x, dirs[o], centres[o], Q[o])
        for _ in range(iters):
            A = np.zeros((3, 3))
            b = np.zeros(3)
            for o in range(ptr[k], ptr[k + 1]):
                if not inlier[o]:
                    continue
                d, c = dirs[o], centres[o]
                v = x - c
                dv = d[0] * v[0] + d[1] * v[1] + d[2] * v[2]
                w = 1.0 / (dv * dv)
                for i in range(3):
                    for j in range(3):
                        A[i, j] += w * Q[o, i, j]
                        b[i] += w * Q[o, i, j] * c[j]
            x = _solve3(A, b, x)
        c1 = 0.0
        for o in range(ptr[k], ptr[k + 1]):
            if inlier[o]:
                c1 += _sq_residual(x, dirs[o], centres[o], Q[o])
        out[k] = x
        out_cost0[k], out_cost1[k] = c0, c1


@njit(**_NJ)
def _solve3(A, b, fallback):
    """Cramer's rule for a 3x3 system; `fallback` if it is singular."""
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    if not abs(det) > 1e-300:
        return fallback
    x = np.empty(3)
    x[0] = (b[0] * c00 + b[1] * (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2])
            + b[2] * (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1])) / det
    x[1] = (b[0] * c01 + b[1] * (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0])
            + b[2] * (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2])) / det
    x[2] = (b[0] * c02 + b[1] * (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1])
            + b[2] * (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0])) / det
    return x


@njit(parallel=True, **_NJ)
def _track_errors(X, ptr, dirs, centres, out):
    """Angular error of every observation against its own track's point."""
    for k in prange(len(ptr) - 1):
        for o in range(ptr[k], ptr[k + 1]):
            out[o] = _obs_error(X[k], dirs[o], centres[o])


def track_errors(X, obs: Observations):
    out = np.empty(len(obs.dirs))
    _track_errors(np.ascontiguousarray(X, dtype=np.float64), obs.ptr, obs.dirs,
                  obs.centres, out)
    return out


_NORMS = {"l1": 0, "l2": 1, "midpoint": 1, "linf": 2}
# Track-level reasons: the failure that came closest to success wins.
_REASON_ORDER = (Status.LOW_PARALLAX, Status.LARGE_ERROR, Status.BEHIND, Status.DEGENERATE)


@dataclass
class TrackResult:
    """Result of `retriangulate_tracks` for the tracks of an `Observations`.

    kept (T,) bool; points (T, 3) world (NaN where not kept); inlier (M,)
    bool per observation; errors (M,) radians of each observation against
    its track's point; parallax (T,) radians of the winning pair; reasons
    (T,) Status of the closest failure for dropped tracks (OK where kept,
    and -1 for tracks with fewer than two observations); timing_s per stage.
    """
    kept: np.ndarray
    points: np.ndarray
    inlier: np.ndarray
    errors: np.ndarray
    parallax: np.ndarray
    reasons: np.ndarray
    pairwise_points: np.ndarray
    timing_s: dict = field(default_factory=dict)


def _hypotheses(obs: Observations, max_pairs: int):
    L = obs.track_lengths
    caps = np.minimum(L * (L - 1) // 2, max_pairs)
    offsets = np.concatenate([[0], np.cumsum(caps)]).astype(np.int64)
    h = int(offsets[-1])
    a, b, track = np.empty(h, np.int64), np.empty(h, np.int64), np.empty(h, np.int64)
    _select_pairs(obs.ptr, obs.dirs, max_pairs, offsets, a, b, track)
    return a, b, track


def retriangulate_tracks(obs: Observations, method="l1", max_error=math.radians(2.0),
                         min_parallax=math.radians(1.5), max_pairs=10,
                         refine=True, metric=None) -> TrackResult:
    """Retriangulate every track of `obs` from its best two-view hypothesis.

    - Hypotheses: up to `max_pairs` pairs per track, widest parallax first
      (`_select_pairs`), each triangulated with `method` and the discard rules
      (max_error, min_parallax in radians; None disables a rule).
    - Score: each surviving hypothesis against all the track's observations;
      an observation is an inlier when its angular error is <= max_error
      (< 90 degrees without max_error). The winner has the most inliers, then
      the lowest cost over them in the method's norm (l1: sum, l2 and
      midpoint: sum of squares, linf: max).
    - Refine (default): the winner is polished over its inliers by least
      squares on each ray's tangent-plane (gnomonic) angular error, in the
      metric `metric` (M, 3, 3) per observation: `cameras.pixel_metric` makes
      that the first-order reprojection error in pixels of the observation's
      own camera model; None uses I - d d^T (pure angular, tan^2 of the
      error). The refined point is kept only if that cost does not grow and
      no inlier leaves the error threshold.
    """
    import time
    timing = {}
    t0 = time.perf_counter()
    T, M = len(obs.ptr) - 1, len(obs.dirs)
    a, b, track = _hypotheses(obs, int(max_pairs))
    R, t = relative_pose(obs.R[a], obs.t[a], obs.R[b], obs.t[b])
    # Two observations from one centre (same image, or a rig's coincident
    # cameras) cannot triangulate: such hypotheses are degenerate, not errors.
    usable = np.einsum("ij,ij->i", t, t) > 0
    status = np.full(len(a), Status.DEGENERATE, np.int8)
    X = np.full((len(a), 3), np.nan)
    par = np.full(len(a), np.nan)
    timing["pairs"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    u = np.flatnonzero(usable)
    res = triangulate(obs.rays[a[u]], obs.rays[b[u]], R[u], t[u], method,
                      max_error=max_error, min_parallax=min_parallax)
    # camera b frame -> world: x_w = R_b^T (x_b - t_b)
    X[u] = np.einsum("nji,nj->ni", obs.R[b[u]], res.points - obs.t[b[u]])
    status[u], par[u] = res.status, res.parallax
    timing["triangulate"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    eps = math.pi / 2 if max_error is None else float(max_error)
    ok = np.flatnonzero(status == Status.OK)
    cost, n_in = np.empty(len(ok)), np.empty(len(ok), np.int64)
    _score(np.ascontiguousarray(X[ok]), track[ok], obs.ptr, obs.dirs, obs.centres,
           eps, _NORMS[method], cost, n_in)
    order = np.lexsort((cost, -n_in, track[ok]))
    tr, first = np.unique(track[ok][order], return_index=True)
    win = ok[order[first]]                     # best hypothesis of each kept track
    kept = np.zeros(T, bool)
    kept[tr] = True
    points = np.full((T, 3), np.nan)
    points[tr] = X[win]
    parallax = np.full(T, np.nan)
    parallax[tr] = par[win]
    errors = track_errors(np.nan_to_num(points), obs)
    row_track = obs.row_track
    inlier = kept[row_track] & (errors <= eps)
    timing["score"] = time.perf_counter() - t0

    pairwise = points.copy()
    if refine:
        t0 = time.perf_counter()
        if metric is None:
            metric = np.eye(3) - obs.dirs[:, :, None] * obs.dirs[:, None, :]
        refined, cost0, cost1 = np.empty_like(points), np.empty(T), np.empty(T)
        _refine(np.nan_to_num(points), obs.ptr, inlier, obs.dirs, obs.centres,
                np.ascontiguousarray(metric), 5, refined, cost0, cost1)
        e_ref = track_errors(refined, obs)
        worse = np.bincount(row_track, inlier & ~(e_ref <= eps), minlength=T) > 0
        take = kept & ~worse & (cost1 <= cost0) & np.isfinite(refined).all(1)
        points[take] = refined[take]
        errors = np.where(take[row_track], e_ref, errors)
        timing["refine"] = time.perf_counter() - t0

    reasons = np.full(T, -1, np.int8)
    reasons[kept] = Status.OK
    for reason in _REASON_ORDER:
        has = np.bincount(track, status == reason, minlength=T) > 0
        reasons[(reasons == -1) & has & (obs.track_lengths >= 2)] = reason
    return TrackResult(kept, points, inlier, errors, parallax, reasons, pairwise, timing)


@dataclass
class Retriangulation:
    """`retriangulate` result for the kept tracks (K of them), world frame.

    point_ids (K,) original point3D ids; points (K, 3); mean_error (K,)
    radians over inliers; parallax (K,) radians of the winning pair;
    n_inliers (K,); tracks: the full `TrackResult` over all tracks, with
    `observations` (`cameras.Observations`) for per-observation detail.
    """
    point_ids: np.ndarray
    points: np.ndarray
    mean_error: np.ndarray
    parallax: np.ndarray
    n_inliers: np.ndarray
    tracks: TrackResult
    observations: Observations


def retriangulate(reconstruction, method="l1", max_error=math.radians(2.0),
                  min_parallax=math.radians(1.5), refine=True, max_pairs=10,
                  observations=None) -> Retriangulation:
    """Retriangulate every track of a `pycolmap.Reconstruction`.

    Angles in radians (defaults: COLMAP's 2 degree max error and 1.5 degree
    min triangulation angle). See `retriangulate_tracks` for the method; the
    refinement minimises first-order reprojection error (`pixel_metric`).
    """
    from .cameras import observations as _observations, pixel_metric
    obs = _observations(reconstruction) if observations is None else observations
    metric = pixel_metric(reconstruction, obs) if refine else None
    res = retriangulate_tracks(obs, method, max_error, min_parallax, max_pairs, refine, metric)
    k = np.flatnonzero(res.kept)
    row_track = obs.row_track
    n_in = np.bincount(row_track, res.inlier, minlength=len(res.kept))
    err_sum = np.bincount(row_track, np.where(res.inlier, res.errors, 0.0), minlength=len(res.kept))
    return Retriangulation(obs.point_ids[k], res.points[k], err_sum[k] / n_in[k],
                           res.parallax[k], n_in[k].astype(np.int64), res, obs)
