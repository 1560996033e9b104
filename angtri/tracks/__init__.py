"""Multi-view tracks from two-view hypotheses: `retriangulate_tracks`.

One module per job: `hypotheses` (pairs of a track, triangulated with the
discard rules, scored against the whole track), `angular` (refinement to the
method's own optimum), `reprojection` (refinement to least squares in
pixels). This module runs them in order, then applies the pixel bound.
"""
import math
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from .._geometry import ray_error
from ..cameras import TrackRays, pixel_metric, reprojection_errors, track_rays
from ..control import Stage, checkpoint
from ..scene import Scene
from . import hypotheses as _hyp
from .angular import refine_angular
from .reprojection import exact_reprojection, refine_metric

METHODS_NORM = {"l1": 0, "l2": 1, "midpoint": 1, "linf": 2}   # the scoring norm of each method
REFINE_MODES = ("angular", "reprojection", "none")
HYPOTHESES_PER_CHUNK = 2_000_000   # bounds the memory of the pairwise stage
PIXEL_ROUNDS = 3                   # refinements after observations over the pixel bound are dropped
OUTLIER_FLOOR_PX = 1.5             # `outlier_ratio` never drops an observation within this (pixels)
                                   # for its track's median (its image's median has no floor)
IMAGE_NOISE_MIN = 20               # inliers an image needs for its own median (else all images')

# Track-level discard reasons beyond the two-view `Status` codes, and their
# report.json names (`report.REASONS` adds the two-view ones): defined here only.
TOO_SHORT = -1        # fewer than two observations
FEW_INLIERS = -2      # fewer inliers than the minimum track length
REPROJECTION = -3     # fewer than that once observations over the pixel bound are dropped
UNVERIFIED = -4       # two views only, on a match that passed the matcher's geometry only (triangulate)
NEARER = -5           # much nearer a camera than its neighbours in that image (`depth_outliers`)
TRACK_REASONS = {TOO_SHORT: "too_short", FEW_INLIERS: "few_inliers", REPROJECTION: "large_reprojection_error",
                 UNVERIFIED: "two_views_unverified", NEARER: "nearer_than_neighbours"}
NEAR_RATIO = 0.2      # `depth_outliers`: nearer than this fraction of the neighbours' median distance
NEAR_NEIGHBOURS = 8   # the neighbours: the kept points nearest in the image, at least this many


def depth_outliers(scene: Scene, result, *, ratio=NEAR_RATIO, k=NEAR_NEIGHBOURS):
    """(T,) bool: the kept points that one of their views sees much nearer
    than the points around them: their distance from that camera is under
    `ratio` times the median distance of the `k` other kept points whose
    inlier keypoints lie nearest in that image (pixels). These are the
    floaters of a splatting initialisation: a wrong match (repeated
    texture, a point near the focus of expansion of a forward motion) that
    the views still agree on lands in front of the surface, where a point
    on a real surface has neighbours at its own depth. Mostly two-view
    points, but not only: on the 302-frame street stand-in 22 of the 326
    points within 0.5 m of a camera had three to five views. Distances, not
    depths along the optical axis, so that any camera model (fisheye, 360)
    is judged alike. An image with no more than k inlier points is not
    judged."""
    from scipy.spatial import cKDTree
    T = len(result.kept)
    out = np.zeros(T, bool)
    rows = np.flatnonzero(result.inlier)
    track, img = scene.track_of[rows], scene.track_image[rows]
    xy = scene.kp_xy[scene.kp_ptr[img] + scene.track_kp[rows]]
    dist = np.linalg.norm(result.points[track] - scene.centres[img], axis=1)
    order = np.argsort(img, kind="stable")
    bounds = np.searchsorted(img[order], np.arange(scene.num_images + 1))
    for i in range(scene.num_images):
        r = order[bounds[i]:bounds[i + 1]]
        if len(r) <= k:
            continue
        _, nb = cKDTree(xy[r]).query(xy[r], k + 1)
        near = dist[r] < ratio * np.median(dist[r][nb[:, 1:]], axis=1)   # nb[:, 0]: the point itself
        out[track[r[near]]] = True
    return out


def refine_mode(refine):
    """The refinement named by `refine`: one of REFINE_MODES; True means
    "angular" and False or None "none" (the boolean of angtri 0.2)."""
    if refine is True:
        return "angular"
    if refine is False or refine is None:
        return "none"
    if refine not in REFINE_MODES:
        raise ValueError(f"refine must be one of {', '.join(REFINE_MODES)}, not {refine!r}")
    return refine


@njit(parallel=True, cache=True)
def _track_errors(X, ptr, dirs, centres, out):
    for k in prange(len(ptr) - 1):
        for o in range(ptr[k], ptr[k + 1]):
            out[o] = ray_error(X[k], dirs[o], centres[o])


@njit(parallel=True, cache=True)
def _over_bound(reproj, ptr, inlier, image, max_px, ratio, floor, noise, need, bad):
    """bad[j]: inlier j's error (pixels) is over its bound, or not finite.
    The bound: max_px; with ratio > 0 also max(ratio x its track's median
    inlier error, floor); with noise (per image; empty: none) also its
    image's, but for the `need` best inliers of its track."""
    for k in prange(len(ptr) - 1):
        lo, hi = ptr[k], ptr[k + 1]
        v = np.sort(reproj[lo:hi][inlier[lo:hi]])
        b, nth = max_px, np.inf
        if len(v) and ratio > 0:
            b = min(max_px, max(ratio * np.median(v), floor))
        if len(v):
            nth = v[min(need, len(v)) - 1]
        for j in range(lo, hi):
            bj = b
            if len(noise) and not reproj[j] <= nth:
                bj = min(bj, noise[image[j]])
            bad[j] = inlier[j] and not reproj[j] <= bj


@njit(parallel=True, cache=True)
def _image_medians(values, image, rows, out, n):
    """out[i]: the median of values over image i's rows (NaN without); n[i]:
    how many. The rows gathered by image first (values' size in memory)."""
    n[:] = 0
    for j in range(len(values)):
        if rows[j]:
            n[image[j]] += 1
    lo = np.zeros(len(n) + 1, np.int64)
    lo[1:] = np.cumsum(n)
    buf, fill = np.empty(lo[-1]), lo[:-1].copy()
    for j in range(len(values)):
        if rows[j]:
            buf[fill[image[j]]] = values[j]
            fill[image[j]] += 1
    for i in prange(len(n)):
        out[i] = np.median(buf[lo[i]:lo[i + 1]]) if n[i] else np.nan


def image_medians(values, image, rows, n_images, at_least=IMAGE_NOISE_MIN):
    """(n_images,) the median of `values` (M,) over each image's `rows` (M,
    bool; `image` (M,) the image row of each); the median over all rows
    for an image with fewer than `at_least` of them (NaN without any)."""
    out, n = np.empty(n_images), np.empty(n_images, np.int64)
    _image_medians(np.ascontiguousarray(values, dtype=np.float64), np.ascontiguousarray(image, dtype=np.int64),
                   np.ascontiguousarray(rows, dtype=np.bool_), out, n)
    few = n < at_least
    if few.any():
        out[few] = np.median(values[rows]) if rows.any() else np.nan
    return out


def track_errors(X, ptr, rays: TrackRays):
    """(M,) angular error (radians) of every observation against its own
    track's point X (T, 3)."""
    out = np.empty(len(rays.dirs))
    _track_errors(np.ascontiguousarray(X, dtype=np.float64), ptr, rays.dirs, rays.centres, out)
    return out


def per_track_mean(track_of, values, rows, n_tracks):
    """(T,) mean of `values` (M,) over each track's rows where `rows` (M,
    bool) is set; 0 for a track without such rows."""
    n = np.bincount(track_of, rows, minlength=n_tracks)
    s = np.bincount(track_of, np.where(rows, values, 0.0), minlength=n_tracks)
    return s / np.maximum(n, 1)


@dataclass
class TrackResult:
    """`retriangulate_tracks` for the T tracks (M observations) of a scene.

    kept      (T,) bool: the track gave a point
    points    (T, 3) world (NaN where not kept)
    inlier    (M,) bool: the observation is in its kept track's point
    errors    (M,) radians, each observation against its track's point
    reproj    (M,) pixels, the same (NaN where it does not project); None
              when no pixel bound was asked for
    parallax  (T,) radians, of the winning pair
    reasons   (T,) int8: 0 for a kept track, else the two-view `Status` of
              the closest failure, or TOO_SHORT / FEW_INLIERS / REPROJECTION
    pairwise_points (T, 3) the winning pair's point before refinement
    n_inliers (T,) inliers per track
    n_confirmed (T,) inliers within the pixel bound before the image's noise
              pruned some (`noise_ratio`): the views that confirm the
              point (n_inliers where it pruned none; 0 where not kept)
    dropped_reproj  observations dropped by the pixel bound
    dropped_noise   and then by their images' noise (`noise_ratio`)
    timing_s  seconds per stage
    """
    kept: np.ndarray
    points: np.ndarray
    inlier: np.ndarray
    errors: np.ndarray
    reproj: np.ndarray
    parallax: np.ndarray
    reasons: np.ndarray
    pairwise_points: np.ndarray
    n_inliers: np.ndarray
    n_confirmed: np.ndarray
    dropped_reproj: int = 0
    dropped_noise: int = 0
    timing_s: dict = field(default_factory=dict)


def concat(results):
    """One TrackResult of the tracks of several, in their order."""
    first = results[0]
    cat = {f: np.concatenate([getattr(r, f) for r in results]) for f in
           ("kept", "points", "inlier", "errors", "parallax", "reasons", "pairwise_points", "n_inliers",
            "n_confirmed")}
    reproj = None if first.reproj is None else np.concatenate([r.reproj for r in results])
    timing = {}
    for r in results:
        for k, v in r.timing_s.items():
            timing[k] = timing.get(k, 0.0) + v
    return TrackResult(reproj=reproj, dropped_reproj=sum(r.dropped_reproj for r in results),
                       dropped_noise=sum(r.dropped_noise for r in results), timing_s=timing, **cat)


def subset(result, scene, keep):
    """The TrackResult of the tracks `keep` (bool (T,)) of `scene`'s."""
    rows = keep[scene.track_of]
    per_track = {f: getattr(result, f)[keep] for f in ("kept", "points", "parallax", "reasons", "pairwise_points",
                                                        "n_inliers", "n_confirmed")}
    per_obs = {f: getattr(result, f)[rows] for f in ("inlier", "errors")}
    return TrackResult(reproj=None if result.reproj is None else result.reproj[rows],
                       dropped_reproj=result.dropped_reproj, dropped_noise=result.dropped_noise,
                       timing_s=dict(result.timing_s), **per_track, **per_obs)


def _polish(scene, rays, X0, inlier, refine, norm, eps, metric, points, errors):
    """Refine, from X0, the tracks that have two or more of `inlier`, into
    points and errors (both in place); the others are left as they are."""
    ptr = scene.track_ptr
    take = np.empty(scene.num_points, np.bool_)
    start = np.nan_to_num(X0)
    if refine == "angular":
        refine_angular(start, ptr, inlier, rays.dirs, rays.centres, norm, eps, points, errors, take)
    elif refine == "reprojection":
        refine_metric(start, ptr, inlier, rays.dirs, rays.centres, metric, 3, eps, points, errors, take)
        has = np.bincount(scene.track_of, inlier, minlength=scene.num_points) >= 2
        Z = exact_reprojection(scene, np.nan_to_num(points), inlier)
        e = track_errors(Z, ptr, rays)
        ok = has & ~np.bincount(scene.track_of, inlier & ~(e <= eps), minlength=scene.num_points).astype(bool)
        points[ok] = Z[ok]
        rows = ok[scene.track_of]
        errors[rows] = e[rows]


def retriangulate_tracks(scene: Scene, rays: TrackRays = None, *, method="l1",
                         max_error=math.radians(2.0), min_parallax=math.radians(1.5), max_pairs=10,
                         refine="angular", max_reproj_error=None, outlier_ratio=None, noise_ratio=None,
                         min_track_length=2,
                         metric=None, progress=None, cancelled=None) -> TrackResult:
    """Retriangulate every track of `scene` from its best two-view hypothesis.

    - Hypotheses: up to `max_pairs` pairs per track, widest parallax first,
      each triangulated with `method` and the discard rules (max_error,
      min_parallax in radians; None disables a rule).
    - Score: each surviving hypothesis against all the track's observations;
      an observation is an inlier when its angular error is <= max_error
      (< 90 degrees without max_error). The winner has the most inliers, then
      the lowest cost over them in the method's norm (l1: sum, l2 and
      midpoint: sum of squares, linf: max).
    - Refine the winner over its inliers (`refine`, see `refine_mode`):
      "angular" (default) to the optimum of the method's own criterion (l1
      the sum of angular errors, l2 and midpoint the sum of their squared
      sines, linf the largest); "reprojection" to least squares in pixels
      through each camera model (first order on `metric`, default
      `cameras.pixel_metric`, then exact); "none": the winning pair's point.
      A track takes the refined point only if its criterion does not grow
      and no inlier leaves the error threshold.
    - Pixel bound (max_reproj_error, pixels; None: off): inliers whose
      reprojection error through their camera exceeds it are dropped and
      their tracks refined again (up to PIXEL_ROUNDS times); what still
      exceeds it then is dropped without moving the point, so no inlier
      is left above it. With `outlier_ratio` too an inlier is dropped where
      its error exceeds that many times its track's median inlier error
      (and OUTLIER_FLOOR_PX): 3 is a 0.2% tail of the Rayleigh distribution
      of 2D Gaussian pixel errors, so what it drops is another point's
      keypoint that a wrong match put into the track. Then, with
      `noise_ratio`, an inlier is dropped where its error exceeds that many
      times its image's median inlier error (`image_medians`, measured
      once, as the pixel bound left them), but for its track's max(2,
      min_track_length) best: the image's own noise, whose tail (a blurred
      or small frame's weakest keypoints) no fixed bound in pixels fits at
      every image size. A point whose best observations all exceed it is
      kept (a coarser keypoint, still within the pixel bound).
    - Tracks with fewer than max(2, min_track_length) inliers are dropped.
    rays: `cameras.track_rays(scene)` when the caller has them.
    progress(stage, done, total) and cancelled() as in `angtri.control`.
    """
    refine = refine_mode(refine)
    if method not in METHODS_NORM:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS_NORM)}")
    rays = track_rays(scene) if rays is None else rays
    timing = {"pairs": 0.0, "triangulate": 0.0, "score": 0.0}
    T, ptr, norm = scene.num_points, scene.track_ptr, METHODS_NORM[method]
    eps = math.pi / 2 if max_error is None else float(max_error)
    kept, reasons = np.zeros(T, np.bool_), np.empty(T, np.int8)
    points, parallax = np.full((T, 3), np.nan), np.full(T, np.nan)
    step = max(1024, HYPOTHESES_PER_CHUNK // max(int(max_pairs), 1))   # tracks per chunk
    work = _hyp.Workspace()
    stage = Stage(progress, cancelled, "triangulating", T)
    for k0 in range(0, T, step):
        k1 = min(T, k0 + step)
        t0 = time.perf_counter()
        a, b, _, offsets = _hyp.hypotheses(ptr[k0:k1 + 1], rays.dirs, int(max_pairs), work)
        timing["pairs"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        X, status = _hyp.triangulate_pairs(rays.dirs, rays.centres, a, b, method, max_error, min_parallax, work)
        timing["triangulate"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        win = np.empty(k1 - k0, np.int64)
        _hyp.best(X, status, offsets, ptr[k0:k1 + 1], rays.dirs, rays.centres, eps, norm, win,
                  reasons[k0:k1])
        ok = win >= 0
        kept[k0:k1] = ok
        h = win[ok]
        points[k0:k1][ok] = X[h]
        parallax[k0:k1][ok] = _hyp.parallax(X[h], rays.centres[a[h]], rays.centres[b[h]])
        timing["score"] += time.perf_counter() - t0
        stage.step(k1 - k0)
    t0 = time.perf_counter()
    track_of = scene.track_of
    errors = track_errors(np.nan_to_num(points), ptr, rays)
    inlier = kept[track_of] & (errors <= eps)
    timing["score"] += time.perf_counter() - t0

    pairwise = points.copy()
    if refine != "none":
        checkpoint(cancelled)
        t0 = time.perf_counter()
        if refine == "reprojection" and metric is None:
            metric = pixel_metric(scene, rays)
        _polish(scene, rays, pairwise, inlier, refine, norm, eps,
                None if metric is None else np.ascontiguousarray(metric), points, errors)
        timing["refine"] = time.perf_counter() - t0

    reproj, dropped = None, [0, 0]
    need = max(2, int(min_track_length))
    enough = kept & (np.bincount(track_of[inlier], minlength=T) >= need)   # before the pixel bound
    confirmed = None   # inliers within the pixel bound, before the image's noise prunes them
    if max_reproj_error is not None:
        checkpoint(cancelled)
        t0 = time.perf_counter()
        noise = None   # phase 1: the pixel bound and the track's median; 2: and the image's noise
        for phase in (1, 2) if noise_ratio is not None else (1,):
            if phase == 2:   # each image's, as phase 1 left its inliers
                confirmed = np.bincount(track_of[inlier], minlength=T)
                noise = noise_ratio * image_medians(reproj, scene.track_image, inlier, scene.num_images)
            again = None   # the tracks to measure: all, then those refined again
            for rnd in range(PIXEL_ROUNDS + 1):
                if rnd or phase == 1:
                    reproj = reprojection_errors(scene, np.nan_to_num(points), again, reproj)
                bad = np.empty(len(inlier), np.bool_)   # in one kernel: no bound held per observation
                _over_bound(reproj, ptr, inlier, scene.track_image, float(max_reproj_error),
                            -1.0 if outlier_ratio is None else float(outlier_ratio), OUTLIER_FLOOR_PX,
                            np.empty(0) if noise is None else noise, need, bad)
                if not bad.any():
                    break
                inlier &= ~bad
                dropped[phase - 1] += int(bad.sum())
                if rnd == PIXEL_ROUNDS or refine == "none":
                    break   # the rest dropped with the points where they are
                again = np.zeros(T, np.bool_)
                again[track_of[bad]] = True
                _polish(scene, rays, points.copy(), inlier & again[track_of], refine, norm, eps,
                        None if metric is None else np.ascontiguousarray(metric), points, errors)
        timing["pixel_bound"] = time.perf_counter() - t0

    n_in = np.bincount(track_of[inlier], minlength=T)
    short = kept & (n_in < need)
    reasons[short] = np.where(enough[short], REPROJECTION, FEW_INLIERS)
    kept &= ~short
    inlier &= kept[track_of]
    points[~kept] = np.nan
    n_in[~kept] = 0
    confirmed = n_in.copy() if confirmed is None else np.where(kept, confirmed, 0)   # phase 2 only drops
    return TrackResult(kept, points, inlier, errors, reproj, parallax, reasons, pairwise, n_in, confirmed,
                       dropped[0], dropped[1], timing)
