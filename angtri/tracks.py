"""Multi-view tracks from two-view hypotheses.

Every pair of a track's observations is a hypothesis, triangulated by
`angtri.triangulate` with the discard rules; survivors are scored against all
the track's observations and the best one wins (see `retriangulate`).
"""
import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from .cameras import Observations, angular_metric
from .twoview import Status, triangulate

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
def _best(X, status, offsets, ptr, dirs, centres, eps, norm, out_win, out_reason):
    """Winning hypothesis of each track (-1 if none survived): the most
    inliers (angular error <= eps) against all the track's observations,
    then the lowest cost over them (norm 0: sum, 1: sum of squares, 2: max),
    then the lowest index. Hypotheses of track k are offsets[k]:offsets[k+1].
    out_reason: OK for a kept track, else the failure that came closest to
    success (low parallax, large error, behind, degenerate), -1 if the
    track had no hypothesis."""
    rank = np.array([-1, 2, 1, 0, 3])     # Status -> closeness (0 closest)
    status_of = np.array([3, 2, 1, 4])
    for k in prange(len(ptr) - 1):
        win, best_n, best_cost, fail = -1, -1, np.inf, 4
        for h in range(offsets[k], offsets[k + 1]):
            if status[h] != 0:
                fail = min(fail, rank[status[h]])
                continue
            cost, n, lost = 0.0, 0, False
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
                # Stop once this hypothesis can no longer win (costs only grow).
                reach = n + ptr[k + 1] - 1 - o
                if reach < best_n or (reach == best_n and cost >= best_cost):
                    lost = True
                    break
            if not lost and (n > best_n or (n == best_n and cost < best_cost)):
                win, best_n, best_cost = h, n, cost
        out_win[k] = win
        out_reason[k] = 0 if win >= 0 else (-1 if fail == 4 else status_of[fail])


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
def _refine(X, ptr, inlier, dirs, centres, G, iters, eps, out, out_err, out_take):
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
            # Cramer's rule on the symmetric 3x3 system; stop if singular
            c00 = a11 * a22 - a12 * a12
            c01 = a12 * a02 - a01 * a22
            c02 = a01 * a12 - a11 * a02
            det = a00 * c00 + a01 * c01 + a02 * c02
            if not abs(det) > 1e-300:
                break
            y0 = (b0 * c00 + b1 * c01 + b2 * c02) / det
            y1 = (b0 * c01 + b1 * (a00 * a22 - a02 * a02) + b2 * (a02 * a01 - a00 * a12)) / det
            y2 = (b0 * c02 + b1 * (a01 * a02 - a00 * a12) + b2 * (a00 * a11 - a01 * a01)) / det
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
                if not _obs_error(x, dirs[o], centres[o]) <= eps:
                    take = False
        take = take and c1 <= c0
        out_take[k] = take
        if take:
            out[k] = x
            for o in range(ptr[k], ptr[k + 1]):
                out_err[o] = _obs_error(x, dirs[o], centres[o])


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


@njit(parallel=True, **_NJ)
def _pair_inputs(a, b, dirs, centres):
    n = len(a)
    f0, f1, t = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    usable = np.empty(n, np.bool_)
    for h in prange(n):
        tt = 0.0
        for i in range(3):
            f0[h, i] = dirs[a[h], i]
            f1[h, i] = dirs[b[h], i]
            t[h, i] = centres[a[h], i] - centres[b[h], i]
            tt += t[h, i] * t[h, i]
        usable[h] = tt > 0
    return f0, f1, t, usable


@njit(parallel=True, **_NJ)
def _add_rows(X, centres, b):
    for h in prange(len(X)):
        for i in range(3):
            X[h, i] += centres[b[h], i]


def _hypotheses(obs: Observations, max_pairs: int, k0=0, k1=None):
    """Pair hypotheses (rows a, b; track index from k0; CSR offsets) of
    tracks k0:k1."""
    ptr = obs.ptr[k0:(len(obs.ptr) - 1 if k1 is None else k1) + 1]
    L = np.diff(ptr)
    caps = np.minimum(L * (L - 1) // 2, max_pairs)
    offsets = np.concatenate([[0], np.cumsum(caps)]).astype(np.int64)
    h = int(offsets[-1])
    a, b, track = np.empty(h, np.int64), np.empty(h, np.int64), np.empty(h, np.int64)
    _select_pairs(ptr, obs.dirs, max_pairs, offsets, a, b, track)
    return a, b, track, offsets


def _triangulate_pairs(obs, a, b, method, max_error, min_parallax):
    """World points, status and parallax of the hypotheses (a, b).

    Each hypothesis in world-aligned frames at its two centres: x1 = x0 +
    (c_a - c_b), so no per-pair rotation (angles do not depend on the frame).
    Two observations from one centre (same image, or a rig's coincident
    cameras) cannot triangulate: such hypotheses are degenerate, not errors."""
    f0, f1, t, usable = _pair_inputs(a, b, obs.dirs, obs.centres)
    if usable.all():
        res = triangulate(f0, f1, np.eye(3), t, method,
                          max_error=max_error, min_parallax=min_parallax)
        X, status = res.points, res.status
    else:
        u = np.flatnonzero(usable)
        res = triangulate(f0[u], f1[u], np.eye(3), t[u], method,
                          max_error=max_error, min_parallax=min_parallax)
        status = np.full(len(a), Status.DEGENERATE, np.int8)
        X = np.full((len(a), 3), np.nan)
        X[u], status[u] = res.points, res.status
    _add_rows(X, obs.centres, b)   # camera b's world-aligned frame -> world
    return X, status


def _parallax(X, ca, cb):
    """Angle at points X between the rays from centres ca and cb: for a
    hypothesis that passed cheirality, the parallax of its corrected rays."""
    u, v = X - ca, X - cb
    return np.arctan2(np.linalg.norm(np.cross(u, v), axis=1), np.einsum("ij,ij->i", u, v))


HYPOTHESES_PER_CHUNK = 2_000_000   # bounds the memory of the pairwise stage


def retriangulate_tracks(obs: Observations, method="l1", max_error=math.radians(2.0),
                         min_parallax=math.radians(1.5), max_pairs=10,
                         refine=True, metric=None, progress=None) -> TrackResult:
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
      metric `metric` (M, 2, 3) per observation, |G v|^2 / (d.v)^2:
      `cameras.pixel_metric` makes that the first-order reprojection error in
      pixels of the observation's own camera model; None uses
      `cameras.angular_metric` (pure angular, tan^2 of the error). At most
      3 IRLS steps (it converges to ~1e-9 relative in 3 on our benchmarks).
      The refined point is kept only if that cost does not grow and no
      inlier leaves the error threshold.
    `progress(done, total)` is called after each chunk of tracks.
    """
    import time
    timing = {"pairs": 0.0, "triangulate": 0.0, "score": 0.0}
    T = len(obs.ptr) - 1
    eps = math.pi / 2 if max_error is None else float(max_error)
    kept, reasons = np.zeros(T, np.bool_), np.empty(T, np.int8)
    points, parallax = np.full((T, 3), np.nan), np.full(T, np.nan)
    # Tracks in chunks: the hypotheses of one chunk at a time in memory.
    step = max(1024, HYPOTHESES_PER_CHUNK // max(int(max_pairs), 1))
    for k0 in range(0, T, step):
        k1 = min(T, k0 + step)
        t0 = time.perf_counter()
        a, b, _, offsets = _hypotheses(obs, int(max_pairs), k0, k1)
        timing["pairs"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        X, status = _triangulate_pairs(obs, a, b, method, max_error, min_parallax)
        timing["triangulate"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        win = np.empty(k1 - k0, np.int64)
        _best(X, status, offsets, obs.ptr[k0:k1 + 1], obs.dirs, obs.centres, eps, _NORMS[method],
              win, reasons[k0:k1])
        ok = win >= 0
        kept[k0:k1] = ok
        h = win[ok]
        points[k0:k1][ok] = X[h]
        parallax[k0:k1][ok] = _parallax(X[h], obs.centres[a[h]], obs.centres[b[h]])
        timing["score"] += time.perf_counter() - t0
        if progress is not None:
            progress(k1, T)
    t0 = time.perf_counter()
    errors = track_errors(np.nan_to_num(points), obs)
    inlier = kept[obs.row_track] & (errors <= eps)
    timing["score"] += time.perf_counter() - t0

    pairwise = points.copy()
    if refine:
        t0 = time.perf_counter()
        if metric is None:
            metric = angular_metric(obs.dirs)
        take = np.empty(T, np.bool_)
        _refine(np.nan_to_num(pairwise), obs.ptr, inlier, obs.dirs, obs.centres,
                np.ascontiguousarray(metric), 3, eps, points, errors, take)
        timing["refine"] = time.perf_counter() - t0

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
                  observations=None, progress=None) -> Retriangulation:
    """Retriangulate every track of a `pycolmap.Reconstruction`.

    Angles in radians (defaults: COLMAP's 2 degree max error and 1.5 degree
    min triangulation angle). See `retriangulate_tracks` for the method; the
    refinement minimises first-order reprojection error (`pixel_metric`).
    """
    from .cameras import observations as _observations, pixel_metric
    obs = _observations(reconstruction) if observations is None else observations
    metric = pixel_metric(reconstruction, obs) if refine else None
    res = retriangulate_tracks(obs, method, max_error, min_parallax, max_pairs, refine, metric,
                               progress)
    k = np.flatnonzero(res.kept)
    row_track = obs.row_track
    n_in = np.bincount(row_track, res.inlier, minlength=len(res.kept))
    err_sum = np.bincount(row_track, np.where(res.inlier, res.errors, 0.0), minlength=len(res.kept))
    return Retriangulation(obs.point_ids[k], res.points[k], err_sum[k] / n_in[k],
                           res.parallax[k], n_in[k].astype(np.int64), res, obs)
