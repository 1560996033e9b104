"""Two-view hypotheses of each track, and the winner of each by its score.

Every pair of a track's observations (up to `max_pairs`, widest parallax
first) is a hypothesis, triangulated by the two-view kernels with the
discard rules; a hypothesis that survives is scored against all the
track's observations and the best one wins (`best`).
"""
import math

import numpy as np
from numba import njit, prange

from .._geometry import angle_between, ray_error
from ..twoview import Status, points_and_status

_NJ = dict(cache=True, error_model="numpy", fastmath={"contract"})

@njit(**_NJ)
def _pair_cap(L, max_pairs):
    return min(L * (L - 1) // 2, max_pairs)


SPREAD_RAYS = 24   # tracks longer than this pick their pairs among this many spread rays


@njit(**_NJ)
def _spread(dirs, s, L, m):
    """Local indices of m of the L rays dirs[s:s+L], well spread: the ray
    farthest from their mean direction first, then each time the ray whose
    smallest angle to those chosen is largest (farthest-point sampling,
    O(L m)). The widest pairs of a track are among its extreme rays."""
    c0 = c1 = c2 = 0.0
    for i in range(L):
        c0 += dirs[s + i, 0]
        c1 += dirs[s + i, 1]
        c2 += dirs[s + i, 2]
    nearest = np.empty(L)   # largest cosine to a chosen ray
    first, low = 0, np.inf
    for i in range(L):
        cm = dirs[s + i, 0] * c0 + dirs[s + i, 1] * c1 + dirs[s + i, 2] * c2
        if cm < low:
            first, low = i, cm
    out = np.empty(m, np.int64)
    out[0] = first
    for i in range(L):
        nearest[i] = dirs[s + i, 0] * dirs[s + first, 0] + dirs[s + i, 1] * dirs[s + first, 1] \
            + dirs[s + i, 2] * dirs[s + first, 2]
    nearest[first] = np.inf
    for q in range(1, m):
        nxt = np.argmin(nearest)
        out[q] = nxt
        nearest[nxt] = np.inf
        for i in range(L):
            if nearest[i] < np.inf:
                cs = dirs[s + i, 0] * dirs[s + nxt, 0] + dirs[s + i, 1] * dirs[s + nxt, 1] \
                    + dirs[s + i, 2] * dirs[s + nxt, 2]
                nearest[i] = max(nearest[i], cs)
    return np.sort(out)


@njit(**_NJ)
def _stable_order(v, order=None):
    """np.argsort(v, kind="mergesort"): insertion sort where short (a
    track's 45 pairs: no scratch, a third of the time), merge sort beyond;
    into `order` (len(v),) where given."""
    if len(v) > 64:
        return np.argsort(v, kind="mergesort")
    order = np.empty(len(v), np.int64) if order is None else order
    for i in range(len(v)):
        order[i] = i
    for i in range(1, len(v)):
        j, o = i, order[i]
        while j > 0 and v[order[j - 1]] > v[o]:
            order[j] = order[j - 1]
            j -= 1
        order[j] = o
    return order


_CHUNK = 256   # tracks per task of `_select_pairs`: its scratch arrays are made once per task


@njit(parallel=True, **_NJ)
def _select_pairs(ptr, dirs, max_pairs, offsets, out_a, out_b, out_track):
    """Widest-parallax pairs of each track, deterministic.

    Pairs are ranked by the angle between their world rays (widest first,
    ties by index). When a track has more pairs than `max_pairs`, a first
    pass lets each observation take part in at most max(2, ceil(2K/L)) pairs,
    so that one outlying ray cannot fill every slot; a second pass fills any
    remaining slots from the same ranking. A track longer than SPREAD_RAYS
    ranks only the pairs among `_spread` rays (at least SPREAD_RAYS, more
    if max_pairs needs them), not all L(L-1)/2.
    """
    T = len(ptr) - 1
    for c in prange((T + _CHUNK - 1) // _CHUNK):
        k0, k1 = c * _CHUNK, min(T, (c + 1) * _CHUNK)
        n_max = 2
        for k in range(k0, k1):
            L = ptr[k + 1] - ptr[k]
            m = L
            if L > SPREAD_RAYS:
                m = SPREAD_RAYS
                while m * (m - 1) // 2 < 2 * _pair_cap(L, max_pairs) and m < L:
                    m += 1
            n_max = max(n_max, m)
        p_max = n_max * (n_max - 1) // 2
        cosines, order = np.empty(p_max), np.empty(p_max, np.int64)
        ia, ib = np.empty(p_max, np.int64), np.empty(p_max, np.int64)
        taken, used, span = np.empty(p_max, np.bool_), np.empty(n_max, np.int64), np.empty(n_max, np.int64)
        for k in range(k0, k1):
            _select_track(k, ptr, dirs, max_pairs, offsets, out_a, out_b, out_track, cosines, order, ia, ib,
                          taken, used, span)


@njit(**_NJ)
def _select_track(k, ptr, dirs, max_pairs, offsets, out_a, out_b, out_track, cosines, order, ia, ib, taken,
                  used, span):
    """`_select_pairs` for track k, in the given scratch arrays."""
    s, L = ptr[k], ptr[k + 1] - ptr[k]
    K = _pair_cap(L, max_pairs)
    if K == 0:
        return
    if L > SPREAD_RAYS:
        m = SPREAD_RAYS
        while m * (m - 1) // 2 < 2 * K and m < L:
            m += 1
        rays = _spread(dirs, s, L, m)
    else:
        rays = span[:L]
        for i in range(L):
            rays[i] = i
    n = len(rays)
    P = n * (n - 1) // 2
    q = 0
    for i in range(n):
        for j in range(i + 1, n):
            d0, d1 = dirs[s + rays[i]], dirs[s + rays[j]]
            cosines[q] = d0[0] * d1[0] + d0[1] * d1[1] + d0[2] * d1[2]
            ia[q], ib[q] = i, j
            q += 1
    rank = _stable_order(cosines[:P], order[:P])  # widest angle first
    o = offsets[k]
    if K == P:
        for q in range(P):
            out_a[o + q], out_b[o + q] = s + rays[ia[rank[q]]], s + rays[ib[rank[q]]]
            out_track[o + q] = k
        return
    cap = max(2, (2 * K + n - 1) // n)
    used[:n] = 0
    taken[:P] = False
    c = 0
    for rnd in range(2):
        for q in range(P):
            if c == K:
                break
            p = rank[q]
            if taken[p] or (rnd == 0 and (used[ia[p]] >= cap or used[ib[p]] >= cap)):
                continue
            taken[p] = True
            used[ia[p]] += 1
            used[ib[p]] += 1
            out_a[o + c], out_b[o + c] = s + rays[ia[p]], s + rays[ib[p]]
            out_track[o + c] = k
            c += 1


@njit(parallel=True, **_NJ)
def best(X, status, offsets, ptr, dirs, centres, eps, norm, out_win, out_reason):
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
                e = ray_error(X[h], dirs[o], centres[o])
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


@njit(parallel=True, **_NJ)
def _pair_inputs(a, b, dirs, centres, f0, f1, t):
    """The rays of hypotheses (a, b) and their baselines; whether each is
    usable (two distinct centres)."""
    usable = np.empty(len(a), np.bool_)
    for h in prange(len(a)):
        tt = 0.0
        for i in range(3):
            f0[h, i] = dirs[a[h], i]
            f1[h, i] = dirs[b[h], i]
            t[h, i] = centres[a[h], i] - centres[b[h], i]
            tt += t[h, i] * t[h, i]
        usable[h] = tt > 0
    return usable


@njit(parallel=True, **_NJ)
def _add_rows(X, centres, b):
    for h in prange(len(X)):
        for i in range(3):
            X[h, i] += centres[b[h], i]


class Workspace:
    """Arrays reused from one chunk of tracks to the next: a fresh array of
    a few hundred MB costs the kernel's page faults on first touch (about 1
    ms per MB here), every chunk again."""

    def __init__(self):
        self.arrays = {}

    def get(self, name, shape, dtype=np.float64):
        n = int(np.prod(shape))
        a = self.arrays.get(name)
        if a is None or a.size < n or a.dtype != dtype:
            a = self.arrays[name] = np.empty(n, dtype)
        return a[:n].reshape(shape)


def hypotheses(ptr, dirs, max_pairs, work=None):
    """Pair hypotheses of the tracks ptr (T+1,) (CSR into dirs): rows a, b
    (H,), each hypothesis' track (H,), and CSR offsets (T+1,) of each
    track's hypotheses. work: a Workspace for the outputs."""
    work = Workspace() if work is None else work
    L = np.diff(ptr)
    caps = np.minimum(L * (L - 1) // 2, max_pairs)
    offsets = np.concatenate([[0], np.cumsum(caps)]).astype(np.int64)
    h = int(offsets[-1])
    a, b, track = (work.get(n, h, np.int64) for n in ("a", "b", "track"))
    _select_pairs(np.ascontiguousarray(ptr, np.int64), dirs, max_pairs, offsets, a, b, track)
    return a, b, track, offsets


def triangulate_pairs(dirs, centres, a, b, method, max_error, min_parallax, work=None):
    """World points (H, 3) and status (H,) of the hypotheses (a, b).

    Each hypothesis in world-aligned frames at its two centres: x1 = x0 +
    (c_a - c_b), so no per-pair rotation (angles do not depend on the frame).
    Two observations from one centre (same image, or a rig's coincident
    cameras) cannot triangulate: such hypotheses are degenerate, not errors."""
    work = Workspace() if work is None else work
    n = len(a)
    f0, f1, t = (work.get(k, (n, 3)) for k in ("f0", "f1", "t"))
    usable = _pair_inputs(a, b, dirs, centres, f0, f1, t)
    if usable.all():
        X, status = work.get("X", (n, 3)), work.get("status", n, np.int8)
        points_and_status(f0, f1, t, method, max_error, min_parallax, out=(X, status))
    else:
        u = np.flatnonzero(usable)
        status = np.full(n, Status.DEGENERATE, np.int8)
        X = np.full((n, 3), np.nan)
        X[u], status[u] = points_and_status(f0[u], f1[u], t[u], method, max_error, min_parallax)
    _add_rows(X, centres, b)   # camera b's world-aligned frame -> world
    return X, status


@njit(parallel=True, **_NJ)
def _parallax_kernel(X, ca, cb, out):
    for h in prange(len(X)):
        out[h] = angle_between(X[h, 0] - ca[h, 0], X[h, 1] - ca[h, 1], X[h, 2] - ca[h, 2],
                               X[h, 0] - cb[h, 0], X[h, 1] - cb[h, 1], X[h, 2] - cb[h, 2])


def parallax(X, ca, cb):
    """Angle at points X (H, 3) between the rays from centres ca and cb: for a
    hypothesis that passed cheirality, the parallax of its corrected rays."""
    out = np.empty(len(X))
    _parallax_kernel(np.ascontiguousarray(X, np.float64), np.ascontiguousarray(ca, np.float64),
                     np.ascontiguousarray(cb, np.float64), out)
    return out
