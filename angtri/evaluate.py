"""`angtri evaluate`: the paper's evaluation (Sec. 9, Tables 2 and 3, Fig. 5)
with the baselines, on the synthetic protocol and on the real scenes.

Methods: ours ("l1", "l2", "linf") and the baselines "midpoint" (angtri),
"dlt" (cv2.triangulatePoints), "hs_l2" (Hartley-Sturm: cv2.correctMatches,
then the exact intersection of the corrected rays) and "lindstrom"
(Lindstrom's niter2, `niter2` below, then the same intersection).

Every criterion is evaluated on the 3D point a method returns, the same way
for all methods: angles between each observed ray and the line from its
centre to the point (a point behind a camera counts like its reflection
through the centre, as its pixel projection does), pixel distances between
each observation and the point's projection.
"""
import json
import math
import time
from pathlib import Path

import numpy as np

from . import synthetic
from .twoview import triangulate_world

METHODS = ("midpoint", "dlt", "hs_l2", "lindstrom", "l1", "l2", "linf")
OURS = ("l1", "l2", "linf")
CRITERIA = ("theta_l1", "theta_l2", "sin2_l2", "theta_linf", "pixel_l1", "pixel_l2", "pixel_linf")
OWN_CRITERION = {"l1": "theta_l1", "l2": "sin2_l2", "linf": "theta_linf"}
TIE = 1e-12
# Table 3 of the paper (C++, one core of an i7-4810MQ): points per second.
PAPER_SPEED = {"midpoint": 42e6, "hs_l2": 92e3, "lindstrom": 1.4e6, "l1": 29e6, "l2": 670e3, "linf": 14e6}
# Table 2 of the paper (all datasets): percent lowest per criterion.
PAPER_TABLE2 = {"theta_l1": {"l1": 100.0}, "theta_l2": {"l2": 99.9999, "hs_l2": 7e-5, "lindstrom": 5e-5},
                "sin2_l2": {"l2": 100.0}, "theta_linf": {"linf": 100.0},
                "pixel_l1": {"l1": 29.16, "hs_l2": 0.002, "lindstrom": 0.002},
                "pixel_l2": {"hs_l2": 23.14, "lindstrom": 76.86}}


# --- a problem set: two pinhole views with the same K -----------------------

class Problems:
    """N two-view problems: pixels u0, u1 (N, 2) of pinhole cameras with
    intrinsics K (shared, or a pair (K0, K1)), cam_from_world poses (R, t),
    the rays f0, f1 (N, 3) in the camera frames, and optionally the true
    world points X."""

    def __init__(self, u0, u1, K, pose0, pose1, X=None):
        self.u0, self.u1 = np.asarray(u0, float), np.asarray(u1, float)
        K = np.asarray(K, float)
        self.Ks = (K, K) if K.ndim == 2 else (K[0], K[1])
        self.poses = [tuple(np.asarray(a, float) for a in pose0), tuple(np.asarray(a, float) for a in pose1)]
        self.f0, self.f1 = (self.rays(k, u) for k, u in ((0, self.u0), (1, self.u1)))
        self.X = X

    def rays(self, k, u):
        return np.column_stack([u, np.ones(len(u))]) @ np.linalg.inv(self.Ks[k]).T

    def __len__(self):
        return len(self.u0)

    def fundamental(self):
        (R0, t0), (R1, t1) = self.poses
        R = R1 @ R0.T
        t = t1 - R @ t0
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        return np.linalg.inv(self.Ks[1]).T @ tx @ R @ np.linalg.inv(self.Ks[0])   # u1^T F u0 = 0


def niter2(u0, u1, F):
    """Lindstrom's niter2 ("Triangulation made easy", CVPR 2010): the
    pixel-L2 optimal correction (u0', u1') with u1'^T F u0' = 0, by two
    iterations, each one a closed-form step along the current gradient of the
    epipolar constraint. In Lindstrom's notation x = u1, x' = u0, E = F."""
    x = np.column_stack([u1, np.ones(len(u1))])
    xp = np.column_stack([u0, np.ones(len(u0))])
    E2 = F[:2, :2]                                     # S E S^T
    n = (xp @ F.T)[:, :2]                              # S E x'
    n_ = (x @ F)[:, :2]                                # S E^T x
    a = np.einsum("ni,ij,nj->n", n, E2, n_)
    b = 0.5 * ((n * n).sum(1) + (n_ * n_).sum(1))
    c = np.einsum("ni,ij,nj->n", x, F, xp)
    d = np.sqrt(b * b - a * c)
    lam = c / (b + d)
    dx, dx_ = lam[:, None] * n, lam[:, None] * n_
    n = n - dx_ @ E2.T
    n_ = n_ - dx @ E2
    lam = lam * 2 * d / ((n * n).sum(1) + (n_ * n_).sum(1))
    return u0 - lam[:, None] * n_, u1 - lam[:, None] * n


def hartley_sturm(u0, u1, F):
    """cv2.correctMatches, isolating the problems on which OpenCV's
    polynomial solver gives up (their corrections are NaN)."""
    import cv2
    out0, out1 = np.full_like(u0, np.nan), np.full_like(u1, np.nan)

    def solve(rows):
        try:
            a, b = cv2.correctMatches(F, u0[rows][None], u1[rows][None])
            out0[rows], out1[rows] = a[0], b[0]
        except cv2.error:
            if len(rows) > 1:
                solve(rows[:len(rows) // 2])
                solve(rows[len(rows) // 2:])
    solve(np.arange(len(u0)))
    return out0, out1


def points(P: Problems, method):
    """World points of `method` on the problems."""
    import cv2
    (R0, t0), (R1, t1) = P.poses
    if method in ("midpoint",) + OURS:
        return triangulate_world(P.f0, P.f1, P.poses[0], P.poses[1], method).points
    if method == "dlt":
        X = cv2.triangulatePoints(P.Ks[0] @ np.column_stack([R0, t0]), P.Ks[1] @ np.column_stack([R1, t1]),
                                  P.u0.T.copy(), P.u1.T.copy())
        with np.errstate(divide="ignore", invalid="ignore"):
            return (X[:3] / X[3]).T
    F = P.fundamental()
    a, b = hartley_sturm(P.u0, P.u1, F) if method == "hs_l2" else niter2(P.u0, P.u1, F)
    g0, g1 = P.rays(0, a), P.rays(1, b)
    # the corrected rays meet: their closest points coincide
    return triangulate_world(np.nan_to_num(g0), np.nan_to_num(g1), P.poses[0], P.poses[1],
                             "midpoint").points + np.where(np.isfinite(a[:, :1]), 0.0, np.nan)


def errors(P: Problems, X):
    """Angular (radians, to the line) and pixel errors (N, 2) of points X."""
    th, px = np.empty((len(X), 2)), np.empty((len(X), 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        for k, ((R, t), f, u, K) in enumerate(zip(P.poses, (P.f0, P.f1), (P.u0, P.u1), P.Ks)):
            xc = X @ R.T + t
            th[:, k] = np.arctan2(np.linalg.norm(np.cross(f, xc), axis=1), np.abs((f * xc).sum(1)))
            uv = xc[:, :2] / xc[:, 2:] @ K[:2, :2].T + K[:2, 2]
            px[:, k] = np.linalg.norm(uv - u, axis=1)
    return th, px


def criteria(th, px):
    s = np.sin(th)
    return {"theta_l1": th.sum(1), "theta_l2": (th * th).sum(1), "sin2_l2": (s * s).sum(1),
            "theta_linf": th.max(1), "pixel_l1": px.sum(1), "pixel_l2": (px * px).sum(1),
            "pixel_linf": px.max(1)}


def lowest(values):
    """{method: bool (N,)}: which methods are lowest (ties within TIE
    relative count for every tied method; NaN is never lowest)."""
    V = np.stack([values[m] for m in values])
    best = np.nanmin(np.where(np.isfinite(V), V, np.nan), axis=0)
    win = V <= best + TIE * np.abs(best)
    return {m: win[i] for i, m in enumerate(values)}


class Tally:
    """Accumulates, per criterion and method, on how many problems it is lowest."""

    def __init__(self):
        self.n = 0
        self.wins = {c: {m: 0 for m in METHODS} for c in CRITERIA}
        self.misses = {m: [] for m in OURS}   # problems where ours is not lowest in its own criterion

    def add(self, crit, tag=None):
        n = len(next(iter(next(iter(crit.values())).values())))
        self.n += n
        for c in CRITERIA:
            w = lowest({m: crit[m][c] for m in METHODS})
            for m in METHODS:
                self.wins[c][m] += int(w[m].sum())
        for m in OURS:
            c = OWN_CRITERION[m]
            w = lowest({k: crit[k][c] for k in METHODS})[m]
            for i in np.flatnonzero(~w)[:20]:
                others = {k: float(crit[k][c][i]) for k in METHODS}
                self.misses[m].append({"problem": tag, "index": int(i), "values": others})

    def percent(self):
        return {c: {m: 100.0 * v / max(self.n, 1) for m, v in w.items()} for c, w in self.wins.items()}


def evaluate_problems(P: Problems, tally: Tally, tag=None, parallax_out=None):
    """Run every method on P, add to the tally; returns per-method world points."""
    pts = {m: points(P, m) for m in METHODS}
    crit = {m: criteria(*errors(P, pts[m])) for m in METHODS}
    tally.add(crit, tag)
    return pts


# --- the synthetic protocol (Sec. 9) ---------------------------------------

DISTANCES = [2.0 ** n for n in range(-1, 7)]
SIGMAS = [0.5, 1.0, 2.0, 4.0, 8.0]


def synthetic_clouds(points_per_cloud, seed=0):
    """(config, d, sigma, Problems) for every cloud of the protocol."""
    rng = np.random.default_rng(seed)
    for config in synthetic.CONFIGS:
        for d in DISTANCES:
            for sigma in SIGMAS:
                p = synthetic.paper_problem(config, points_per_cloud, d, sigma, rng)
                yield config, d, sigma, Problems(p["u0"], p["u1"], synthetic.K, *p["poses"], X=p["X"])


def speed(P: Problems, repeats=3, cancelled=None):
    """Points per second of every method on the same problems, one thread,
    best of `repeats` interleaved rounds (drift hits every method alike)."""
    from .control import checkpoint
    import numba
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        best = {m: math.inf for m in METHODS}
        for m in OURS + ("midpoint",):
            points(Problems(P.u0[:8], P.u1[:8], np.stack(P.Ks), *P.poses), m)  # load the kernels
        for _ in range(repeats):
            for m in METHODS:
                checkpoint(cancelled)
                t = time.perf_counter()
                points(P, m)
                best[m] = min(best[m], time.perf_counter() - t)
        return {m: len(P) / v for m, v in best.items()}
    finally:
        numba.set_num_threads(threads)


# --- real data --------------------------------------------------------------

def merton_problems(root):
    """Oxford Merton College I: the three view pairs of its point tracks,
    cameras from the provided P matrices (K, R, C by RQ decomposition)."""
    import cv2
    root = Path(root)
    Ps = [np.loadtxt(root / "2D" / f"{i + 1:03d}.P") for i in range(3)]
    decomp = [cv2.decomposeProjectionMatrix(P)[:3] for P in Ps]
    Ks = [K / K[2, 2] for K, _, _ in decomp]
    poses = [(R, -R @ (C[:3, 0] / C[3, 0])) for (_, R, C) in decomp]
    corners = [np.loadtxt(root / "2D" / f"{i + 1:03d}.corners") for i in range(3)]
    tracks = np.genfromtxt(root / "2D" / "nview-corners", dtype=str)
    out = []
    for a, b in ((0, 1), (1, 2), (0, 2)):
        keep = (tracks[:, a] != "*") & (tracks[:, b] != "*")
        ia, ib = tracks[keep, a].astype(int), tracks[keep, b].astype(int)
        out.append((f"merton_{a + 1}{b + 1}", Problems(corners[a][ia], corners[b][ib],
                                                      np.stack([Ks[a], Ks[b]]), poses[a], poses[b])))
    return out


def fountain_problems(root, a=4, b=5, max_features=8192):
    """Fountain-P11: SIFT matches of two images along their ground-truth
    epipolar geometry (as `angtri pair` finds them)."""
    import cv2
    from .datasets import strecha_camera
    from .features import detect
    from .matching import epipolar_match
    root = Path(root)

    def camera(i):
        K, R, t = strecha_camera(root / "gt_dense_cameras" / f"{i:04d}.jpg.camera")
        return K, (R, t)
    (K, p0), (_, p1) = camera(a), camera(b)
    K = K.copy()
    K[:2, 2] += 0.5          # COLMAP pixel convention, as angtri reads keypoints
    xy = []
    for i in (a, b):
        img = cv2.imread(str(root / "images" / f"{i:04d}.jpg"), cv2.IMREAD_COLOR)
        ft = detect(img, "sift", max_features)
        xy.append((ft.xy, ft.desc))
    Ki = np.linalg.inv(K)
    f = [np.column_stack([k[0], np.ones(len(k[0]))]) @ Ki.T for k in xy]
    R, t = p1[0] @ p0[0].T, p1[1] - p1[0] @ p0[0].T @ p0[1]
    tol = 2.0 / K[0, 0]
    i0, i1, _ = epipolar_match(f[0], f[1], xy[0][1], xy[1][1], R, t, tol)
    return [(f"fountain_{a:02d}{b:02d}", Problems(xy[0][0][i0], xy[1][0][i1], K, p0, p1))]
