"""Kernel throughput on one thread, as ratios against baselines timed in the
same process: a plain vectorised numpy midpoint (structure of arrays) and
cv2.triangulatePoints. Run: make bench"""
import math
import time

import angtri  # noqa: F401  (system zlib before pycolmap)
import cv2
import numba
import numpy as np

from angtri import synthetic

PAPER = {"midpoint": 1.0, "l1": 0.71, "l2": 0.016, "linf": 0.33}  # Table 3, relative to midpoint
TARGET = {"midpoint": 6.0, "l1": 6.0, "l2": 4.0, "linf": 5.0}   # x numpy midpoint, issue 13
EARLIER = {"midpoint": 2.2, "l1": 2.1, "l2": 1.65, "linf": 1.75}  # angtri 0.1 (README)
TARGET_ANGLES = 3.5   # the same calls followed by reading .errors and .parallax


def best_of(f, n=5):
    best = math.inf
    for _ in range(n):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best


def numpy_midpoint(a, b, R, t):
    ax, ay, az = a
    bx, by, bz = b
    mx = R[0, 0] * ax + R[0, 1] * ay + R[0, 2] * az
    my = R[1, 0] * ax + R[1, 1] * ay + R[1, 2] * az
    mz = R[2, 0] * ax + R[2, 1] * ay + R[2, 2] * az
    zx, zy, zz = by * mz - bz * my, bz * mx - bx * mz, bx * my - by * mx
    n = zx * zx + zy * zy + zz * zz
    ux, uy, uz = t[1] * bz - t[2] * by, t[2] * bx - t[0] * bz, t[0] * by - t[1] * bx
    vx, vy, vz = t[1] * mz - t[2] * my, t[2] * mx - t[0] * mz, t[0] * my - t[1] * mx
    l0 = (zx * ux + zy * uy + zz * uz) / n
    l1 = (zx * vx + zy * vy + zz * vz) / n
    return (0.5 * (t[0] + l0 * mx + l1 * bx), 0.5 * (t[1] + l0 * my + l1 * by),
            0.5 * (t[2] + l0 * mz + l1 * bz))


def kernels(n=2_000_000):
    numba.set_num_threads(1)
    rng = np.random.default_rng(0)
    p = synthetic.paper_problem("orbital", n, 4.0, 1.0, rng)
    R, t = angtri.relative_pose(*p["poses"][0], *p["poses"][1])
    f0, f1 = p["f0"], p["f1"]
    soa0, soa1 = tuple(np.ascontiguousarray(f0.T)), tuple(np.ascontiguousarray(f1.T))
    P0 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P1 = np.hstack([R, t[:, None]])
    x0, x1 = np.ascontiguousarray(f0[:, :2].T), np.ascontiguousarray(f1[:, :2].T)
    th = dict(max_error=math.radians(2), min_parallax=math.radians(1))  # issue 13
    runs = {"numpy": lambda: numpy_midpoint(soa0, soa1, R, t)}
    for m in angtri.METHODS:
        angtri.triangulate(f0[:10], f1[:10], R, t, m).errors  # load the compiled kernel
        runs[m] = lambda m=m: angtri.triangulate(f0, f1, R, t, m, **th)
        runs[m + "+angles"] = lambda m=m: _read_angles(angtri.triangulate(f0, f1, R, t, m, **th))
    # Interleaved rounds, best of each: drift of this noisy machine hits
    # every contender alike.
    best = {k: math.inf for k in runs}
    for _ in range(7):
        for k, f in runs.items():
            tt = time.perf_counter()
            f()
            best[k] = min(best[k], time.perf_counter() - tt)
    base = n / best.pop("numpy")
    cv = n / best_of(lambda: cv2.triangulatePoints(P0, P1, x0, x1), 2)
    speeds = {m: n / v for m, v in best.items()}
    print(f"one thread, N = {n:,}, thresholds on (2 deg, 1 deg), best of 7 interleaved rounds")
    print(f"  numpy midpoint (SoA)     {base / 1e6:7.2f} M points/s")
    print(f"  cv2.triangulatePoints    {cv / 1e6:7.2f} M points/s")
    print(f"  {'method':<10}{'M pts/s':>9}{'x numpy mid':>13}{'target':>8}{'0.1 was':>9}"
          f"{'+angles x':>11}{'target':>8}{'x cv2':>8}{'rel. midpoint':>15}{'paper':>7}")
    for m in angtri.METHODS:
        s, sa = speeds[m], speeds[m + "+angles"]
        print(f"  {m:<10}{s / 1e6:9.2f}{s / base:13.2f}{TARGET[m]:8.1f}{EARLIER[m]:9.2f}"
              f"{sa / base:11.2f}{TARGET_ANGLES:8.1f}{s / cv:8.2f}"
              f"{s / speeds['midpoint']:15.3f}{PAPER[m]:7.3f}")
    # Threads: one and all threads alternate within each round, best of 9,
    # so that the machine's drift hits both alike; the one-thread time is
    # the best of these rounds and the rounds above (a thread pool still
    # spinning from the last parallel call can slow the one thread).
    threads = numba.config.NUMBA_NUM_THREADS
    one, many = {m: math.inf for m in angtri.METHODS}, {m: math.inf for m in angtri.METHODS}
    for _ in range(9):
        for m in angtri.METHODS:
            for nt, best_t in ((1, one), (threads, many)):
                numba.set_num_threads(nt)
                tt = time.perf_counter()
                angtri.triangulate(f0, f1, R, t, m, **th)
                best_t[m] = min(best_t[m], time.perf_counter() - tt)
    numba.set_num_threads(threads)
    for m in angtri.METHODS:
        single = min(one[m], n / speeds[m])
        print(f"  {m} on {threads} threads: {n / many[m] / 1e6:.2f} M/s ({single / many[m]:.2f}x one "
              f"thread; target 1.8x)")


def _read_angles(res):
    return res.errors, res.parallax


if __name__ == "__main__":
    kernels()
