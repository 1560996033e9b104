"""`angtri triangulate`: a sparse model from posed images, any camera model.

Features once per image (`matching.features`), pose-guided matching per pair
(`matching.match`), tracks by union of the matches (never two keypoints of one
image in a track), then the track machinery of `retriangulate` (pairwise
hypotheses, discard rules, scoring, refinement).
"""
import itertools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from . import colmap, export, report
from .colmap import ModelError

ALL_PAIRS_UP_TO = 20      # images: every pair is matched up to this many
PAIRS_PER_IMAGE = 20      # beyond it, each image's best-overlapping partners


# --- which pairs to match ------------------------------------------------------------

def view_overlap(cams, poses, grid=(16, 12), depths=(1, 2, 4, 8, 16, 32, 64)):
    """(n, n) share of each camera's sample points that the other sees, made
    symmetric: the sample points lie along a grid of pixel rays (any camera
    model) at depths of multiples of the median distance between a camera
    and its nearest neighbour."""
    from .cameras import cam_rays, project
    n = len(cams)
    C = np.array([-R.T @ t for R, t in poses])
    dist = np.linalg.norm(C[:, None] - C[None], axis=2) + np.diag(np.full(n, np.inf))
    scale = float(np.median(dist.min(1))) if n > 1 else 1.0
    scale = scale if scale > 0 and np.isfinite(scale) else 1.0
    samples = []
    for cam, (R, t), c in zip(cams, poses, C):
        u, v = np.meshgrid((np.arange(grid[0]) + 0.5) / grid[0] * cam.width,
                           (np.arange(grid[1]) + 0.5) / grid[1] * cam.height)
        d = cam_rays(cam, np.column_stack([u.ravel(), v.ravel()])) @ R   # world directions
        samples.append((c + scale * np.asarray(depths, float)[:, None, None] * d).reshape(-1, 3))
    seen = np.zeros((n, n))
    for j, (cam, (R, t)) in enumerate(zip(cams, poses)):
        for i in range(n):
            if i != j:
                uv = project(cam, samples[i] @ R.T + t)
                ok = np.isfinite(uv).all(1)
                ok[ok] &= (uv[ok, 0] >= 0) & (uv[ok, 0] <= cam.width) & (uv[ok, 1] >= 0) & \
                    (uv[ok, 1] <= cam.height)
                seen[i, j] = ok.mean()
    return (seen + seen.T) / 2


def select_pairs(cams, poses):
    """Index pairs (a < b) to match, and how they were chosen."""
    n = len(cams)
    if n <= ALL_PAIRS_UP_TO:
        return list(itertools.combinations(range(n), 2)), f"all {n * (n - 1) // 2} pairs"
    ov = view_overlap(cams, poses)
    keep = set()
    for i in range(n):
        for j in np.argsort(-ov[i])[:PAIRS_PER_IMAGE]:
            if ov[i, j] > 0 and i != j:
                keep.add((min(i, j), int(max(i, j))))
    return sorted(keep), f"{len(keep)} pairs by view overlap (up to {PAIRS_PER_IMAGE} per image)"


def read_pairs(path, names):
    """Index pairs from an hloc-style file (`name0 name1` per line)."""
    index = {nm: i for i, nm in enumerate(names)}
    out = set()
    try:
        lines = Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ModelError(f"{path}: cannot read the pairs file ({e.__class__.__name__})") from None
    for ln, line in enumerate(lines, 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        if len(tok) < 2:
            raise ModelError(f"{path}: line {ln}: a pair needs two image names")
        for name in tok[:2]:
            if name not in index:
                raise ModelError(f"{path}: line {ln}: {name!r} is not a posed image of the model")
        a, b = index[tok[0]], index[tok[1]]
        if a != b:
            out.add((min(a, b), max(a, b)))
    if not out:
        raise ModelError(f"{path}: no pairs")
    return sorted(out)


# --- tracks from pairwise matches -----------------------------------------------------

@njit(cache=True)
def _find(parent, x):
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@njit(cache=True)
def _union_consistent(parent, image_of, first, nxt, a, b):
    """Union of the matches (a[k], b[k]) in order, refused where the two
    sets would hold two keypoints of one image. Each set keeps the list of
    its nodes (first / nxt) to test that. Returns how many were refused."""
    refused = 0
    for k in range(len(a)):
        ra, rb = _find(parent, a[k]), _find(parent, b[k])
        if ra == rb:
            continue
        clash = False
        x = first[ra]
        while x >= 0 and not clash:
            y = first[rb]
            while y >= 0:
                if image_of[x] == image_of[y]:
                    clash = True
                    break
                y = nxt[y]
            x = nxt[x]
        if clash:
            refused += 1
            continue
        parent[rb] = ra
        # splice rb's node list after ra's head
        y = first[rb]
        while nxt[y] >= 0:
            y = nxt[y]
        nxt[y] = nxt[first[ra]]
        nxt[first[ra]] = first[rb]
    return refused


def build_tracks(n_keypoints, matches):
    """Tracks from pairwise matches.

    n_keypoints: keypoints per image; matches: list of (image a, keypoints
    (K,), image b, keypoints (K,), cost (K,)) with images as indices.
    Matches are joined best (lowest cost) first; a join that would put two
    keypoints of one image into a track is refused, so tracks split there.
    Returns (ptr (T+1,), image (M,), keypoint (M,), refused): CSR tracks of
    two or more observations, each sorted by image."""
    off = np.concatenate([[0], np.cumsum(n_keypoints)]).astype(np.int64)
    N = int(off[-1])
    if matches:
        a = np.concatenate([off[i] + np.asarray(k0, np.int64) for i, k0, _, _, _ in matches])
        b = np.concatenate([off[j] + np.asarray(k1, np.int64) for _, _, j, k1, _ in matches])
        cost = np.concatenate([np.asarray(c, float) for *_, c in matches])
    else:
        a = b = np.empty(0, np.int64)
        cost = np.empty(0)
    order = np.argsort(cost, kind="stable")
    image_of = np.repeat(np.arange(len(n_keypoints)), n_keypoints).astype(np.int64)
    parent = np.arange(N, dtype=np.int64)
    first = np.arange(N, dtype=np.int64)
    nxt = np.full(N, -1, np.int64)
    refused = _union_consistent(parent, image_of, first, nxt, a[order], b[order])
    roots = _roots(parent)
    size = np.bincount(roots, minlength=N)
    nodes = np.flatnonzero(size[roots] >= 2)
    nodes = nodes[np.lexsort((image_of[nodes], roots[nodes]))]
    r = roots[nodes]
    starts = np.flatnonzero(np.r_[True, r[1:] != r[:-1]]) if len(r) else np.empty(0, np.int64)
    ptr = np.append(starts, len(nodes)).astype(np.int64)
    img = image_of[nodes]
    return ptr, img, nodes - off[img], int(refused)


@njit(cache=True)
def _roots(parent):
    out = np.empty(len(parent), np.int64)
    for x in range(len(parent)):
        out[x] = _find(parent, x)
    return out


# --- the command ---------------------------------------------------------------------

@dataclass
class Triangulated:
    """`triangulate_images` result: kept tracks (K), world frame.

    points (K, 3); tracks: ptr (K+1,), image_ids (M,), keypoints (M,) of
    each kept track's inlier observations; mean_error (K,) radians;
    parallax (K,); n_inliers (K,); features {image_id: matching.Features};
    stages: matches per stage summed over the pairs; the full
    `tracks.TrackResult` and `cameras.Observations` for detail."""
    points: np.ndarray
    ptr: np.ndarray
    image_ids: np.ndarray
    keypoints: np.ndarray
    mean_error: np.ndarray
    parallax: np.ndarray
    n_inliers: np.ndarray
    features: dict
    stages: dict
    result: object
    observations: object
    kept: np.ndarray
    pairs: list = field(default_factory=list)
    refused: int = 0
    timing_s: dict = field(default_factory=dict)


def _items(progress, desc, seq):
    return progress(desc, seq) if progress else seq


def triangulate_images(rec, images, pairs=None, method="l1", max_error=math.radians(2.0),
                       min_parallax=math.radians(1.5), min_track_length=2, **options) -> Triangulated:
    """Match and triangulate the posed images of a `pycolmap.Reconstruction`
    (its points3D are ignored): the Python form of `angtri triangulate`.

    images: the image folder (COLMAP names under it) or a callable
    image_id -> BGR uint8 image; pairs: None (chosen as the command does) or
    (name0, name1) pairs; angles in radians. options: features,
    max_features, epipolar_px, ratio, matcher, max_pairs, refine, progress.
    """
    ids = _posed_images(rec, "the reconstruction")
    if not callable(images):
        paths = _check_images(rec, ids, images)
        cams = {i: rec.cameras[rec.images[i].camera_id] for i in ids}
        images = lambda i: _load(paths[i], cams[i])  # noqa: E731
    names = [rec.images[i].name for i in ids]
    if pairs is None:
        from .cameras import pose_arrays
        idx, _ = select_pairs([rec.cameras[rec.images[i].camera_id] for i in ids],
                              [pose_arrays(rec.images[i].cam_from_world()) for i in ids])
    else:
        pos = {n: k for k, n in enumerate(names)}
        unknown = [n for pr in pairs for n in pr if n not in pos]
        if unknown:
            raise ModelError(f"{unknown[0]!r} is not a posed image of the reconstruction")
        idx = sorted({(min(pos[a], pos[b]), max(pos[a], pos[b])) for a, b in pairs if a != b})
    return _triangulate(rec, images, ids, idx, method, max_error, min_parallax, min_track_length, **options)


def _triangulate(rec, images, image_ids, pairs, method="l1", max_error=math.radians(2.0),
                 min_parallax=math.radians(1.5), min_track_length=2, features="sift",
                 max_features=None, epipolar_px=2.0, ratio=None, matcher="verified",
                 max_pairs=10, refine="angular", progress=None) -> Triangulated:
    """Features, matches, tracks and points for the posed images `image_ids`
    of `rec` (BGR images from `images`, a callable). pairs: index pairs into
    image_ids. `progress(desc, iterable)` wraps long loops."""
    from . import matching
    from .cameras import observations, pose_arrays
    from .tracks import retriangulate_tracks
    timing = {}
    t0 = time.perf_counter()
    cams = [rec.cameras[rec.images[i].camera_id] for i in image_ids]
    poses = [pose_arrays(rec.images[i].cam_from_world()) for i in image_ids]
    feats = {}
    for iid in _items(progress, "features", list(image_ids)):
        feats[iid] = matching.features(images(iid), features, max_features)
    timing["features"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    found, stages = [], {}
    for a, b in _items(progress, "matching", pairs):
        (Ra, ta), (Rb, tb) = poses[a], poses[b]
        R = Rb @ Ra.T
        t = tb - R @ ta
        if not np.linalg.norm((-Ra.T @ ta) - (-Rb.T @ tb)) > 0:
            continue   # one centre: nothing to triangulate
        m = matching.match(feats[image_ids[a]], feats[image_ids[b]], cams[a], cams[b], R, t, method,
                           max_error, min_parallax, epipolar_px, ratio, matcher)
        for k, v in m.stages.items():
            if k != "keypoints":
                stages[k] = stages.get(k, 0) + int(v)
        if len(m.i0):
            found.append((a, m.i0, b, m.i1, m.result.errors.sum(1)))
    timing["match"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    n_kp = [len(feats[i]) for i in image_ids]
    ptr, img, kp, refused = build_tracks(n_kp, found)
    ids = np.asarray(image_ids, np.int64)
    all_xy = np.concatenate([feats[i].xy for i in image_ids] + [np.empty((0, 2))])
    first = np.concatenate([[0], np.cumsum(n_kp)]).astype(np.int64)
    xy = all_xy[first[img] + kp]
    T = len(ptr) - 1
    arrays = dict(point_ids=np.arange(1, T + 1, dtype=np.uint64), xyz=np.full((T, 3), np.nan),
                  rgb=np.zeros((T, 3), np.uint8), ptr=ptr, image_ids=ids[img],
                  point2D_idx=kp.astype(np.int64), xy=xy.reshape(-1, 2))
    timing["tracks"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    obs = observations(rec, arrays)
    res = retriangulate_tracks(obs, method, max_error, min_parallax, max_pairs, refine,
                               cameras=rec.cameras)
    row_track = obs.row_track
    n_in = np.bincount(row_track, res.inlier, minlength=T)
    kept = res.kept & (n_in >= max(2, int(min_track_length)))
    rows = kept[row_track] & res.inlier
    err_sum = np.bincount(row_track, np.where(rows, res.errors, 0.0), minlength=T)
    k = np.flatnonzero(kept)
    kptr = np.concatenate([[0], np.cumsum(n_in[k])]).astype(np.int64)
    timing["triangulate"] = time.perf_counter() - t0
    return Triangulated(res.points[k], kptr, obs.image_ids[rows], obs.point2D_idx[rows],
                        err_sum[k] / np.maximum(n_in[k], 1), res.parallax[k], n_in[k], feats, stages,
                        res, obs, kept, list(pairs), refused, timing)


def _posed_images(rec, model_dir):
    ids = [i for i in sorted(rec.images) if rec.images[i].has_pose]
    if len(ids) < 2:
        raise ModelError(f"{model_dir}: {len(ids)} posed image(s); triangulation needs at least two")
    return ids


def _check_images(rec, ids, images):
    """{image_id: path}, or ModelError naming the images not found or of no
    image format OpenCV reads (decoding and sizes are checked as each
    image is loaded, before anything is written)."""
    import cv2
    images = Path(images)
    if not images.is_dir():
        raise ModelError(f"{images}: no such image folder")
    paths, missing = {}, []
    for i in ids:
        p = images / rec.images[i].name
        if p.is_file():
            paths[i] = p
        else:
            missing.append(rec.images[i].name)
    if missing:
        raise ModelError(f"{images}: {len(missing)} of the model's {len(ids)} posed images not found "
                         f"({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''})")
    for p in paths.values():
        if not cv2.haveImageReader(str(p)):
            raise ModelError(f"{p}: not a readable image")
    return paths


def _load(path, cam):
    from .imageio import read_bgr
    img = read_bgr(path)
    if img is None:
        raise ModelError(f"{path}: not a readable image")
    if img.shape[:2] != (cam.height, cam.width):
        raise ModelError(f"{path}: image is {img.shape[1]}x{img.shape[0]} but its camera is "
                         f"{cam.width}x{cam.height}")
    return img


def run_triangulate(model_dir, images, output, pairs=None, method="l1", max_error_deg=2.0,
                    min_parallax_deg=1.5, min_track_length=2, features="sift", max_features=None,
                    epipolar_px=2.0, ratio=None, matcher="verified", max_pairs=10, refine="angular",
                    overwrite=False, progress=None):
    """Read MODEL_DIR's cameras and poses, match the images under `images`,
    triangulate, and write sparse/, points.ply, report.json and report.html
    into `output` (all or nothing). Returns the report dict."""
    from .pipeline import cloud_views, colours_from_images, per_image_rows
    from .tracks import refine_mode
    refine = refine_mode(refine)
    t_start = time.perf_counter()
    step = (lambda s, seq=None: seq) if progress is None else progress
    inputs = (model_dir, images, pairs)
    export.check_target(output, overwrite, inputs)
    step("reading model")
    rec, arrays = colmap.read_model(model_dir, need_points=False, with_arrays=True)
    files = arrays["files"]   # parsed once, by read_model
    ids = _posed_images(rec, model_dir)
    paths = _check_images(rec, ids, images)
    names = [rec.images[i].name for i in ids]
    cams = [rec.cameras[rec.images[i].camera_id] for i in ids]
    if pairs is not None:
        pair_idx, how = read_pairs(pairs, names), f"from {pairs}"
        how = f"{len(pair_idx)} pairs {how}"
    else:
        from .cameras import pose_arrays
        pair_idx, how = select_pairs(cams, [pose_arrays(rec.images[i].cam_from_world()) for i in ids])
    cam_of = dict(zip(ids, cams))
    rad = lambda d: None if d is None else math.radians(d)  # noqa: E731
    res = _triangulate(rec, lambda i: _load(paths[i], cam_of[i]), ids, pair_idx, method,
                       rad(max_error_deg), rad(min_parallax_deg), min_track_length, features,
                       max_features, epipolar_px, ratio, matcher, max_pairs, refine,
                       progress)
    timing = dict(res.timing_s)
    if not len(res.points):
        raise ModelError(f"no point survived: {sum(len(f) for f in res.features.values())} keypoints, "
                         f"{res.stages.get('depth_support', res.stages.get('mutual', 0))} matches over "
                         f"{len(pair_idx)} pairs (wrong poses or cameras?)")

    t0 = time.perf_counter()
    step("writing outputs")
    obs, tr = res.observations, res.result
    from .cameras import reprojection_errors
    rep_err = reprojection_errors(rec, obs, np.nan_to_num(tr.points))
    rows = res.kept[obs.row_track] & tr.inlier
    T = len(res.kept)
    n_in = np.bincount(obs.row_track, rows, minlength=T)
    rep_mean = np.bincount(obs.row_track, np.where(rows, rep_err, 0.0), minlength=T) / np.maximum(n_in, 1)
    colours, unreadable = colours_from_images(rec, obs, rows, paths, np.full((T, 3), 128, np.uint8))
    k = np.flatnonzero(res.kept)
    new_id = np.zeros(T, np.uint64)
    new_id[k] = np.arange(1, len(k) + 1, dtype=np.uint64)
    points2D = {}
    for iid in files["images"]:
        if iid in res.features:
            xy = res.features[iid].xy
            p3d = np.full(len(xy), colmap.INVALID_POINT3D, np.uint64)
            sel = rows & (obs.image_ids == iid)
            p3d[obs.point2D_idx[sel]] = new_id[obs.row_track[sel]]
            points2D[iid] = (xy, p3d)
        else:
            points2D[iid] = (np.empty((0, 2)), np.empty(0, np.uint64))
    el = np.column_stack([res.image_ids, res.keypoints]).astype(np.uint32)
    points3D = (new_id[k], res.points, colours[k], rep_mean[k], res.ptr, el)
    lengths = np.diff(res.ptr)
    all_lengths = obs.track_lengths
    options = {"model": str(model_dir), "images": str(images), "pairs": None if pairs is None else str(pairs),
               "method": method, "max_error_deg": max_error_deg, "min_parallax_deg": min_parallax_deg,
               "min_track_length": min_track_length, "features": features, "max_features": max_features,
               "epipolar_px": epipolar_px, "ratio": ratio, "matcher": matcher, "max_pairs": max_pairs,
               "refine": refine}
    rep = {
        "method": method,
        "run": report.run_info(options),
        "options": options,
        "model": {"images": len(files["images"]), "posed_images": len(ids), "cameras": len(files["cameras"]),
                  "camera_models": sorted({c.model_name for c in cams})},
        "keypoints_per_image": {rec.images[i].name: len(res.features[i]) for i in ids},
        "pairs": {"matched": len(pair_idx), "chosen": how},
        "matches_by_stage": res.stages,
        "tracks": {"built": int(T), "refused_joins": res.refused,
                   "by_length_built": {int(v): int(c) for v, c in zip(*np.unique(all_lengths, return_counts=True))},
                   "by_length_kept": {int(v): int(c) for v, c in zip(*np.unique(lengths, return_counts=True))}},
        "counts": {"tracks": int(T), "kept": int(len(k)),
                   "discarded": {**report.discarded(tr.reasons[~tr.kept]),
                                 **({"short_after_inliers": int((tr.kept & ~res.kept).sum())}
                                    if (tr.kept & ~res.kept).any() else {})},
                   "observations": int(len(res.image_ids))},
        "angular_error_deg": report.stats(np.degrees(tr.errors[rows])),
        "reprojection_error_px": report.stats(rep_err[rows]),
        "points_with_mean_error_over_2px": float(np.mean(rep_mean[k] > 2)),
        "timing_s": timing,
    }
    with export.atomic_dir(output, overwrite, inputs) as tmp:
        (tmp / "sparse").mkdir()
        colmap.write_binary(tmp / "sparse", model_dir, files, points2D, points3D)
        export.write_ply(tmp / "points.ply", res.points, colours[k], error=np.degrees(res.mean_error),
                         parallax=np.degrees(res.parallax), n_inliers=res.n_inliers,
                         **export.split_id(new_id[k]))
        timing["write"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        c = rep["counts"]
        timing["total"] = t0 - t_start
        summary = [("method", method), ("model", str(model_dir)), ("total time", f"{timing['total']:.1f} s"),
                   ("images", f"{len(ids)} posed, from {images}"),
                   ("pairs", how),
                   ("matches by stage (all pairs)", " → ".join(f"{a} {b}" for a, b in res.stages.items())),
                   ("tracks", f"{T} built ({res.refused} joins refused: two keypoints of one image), "
                              f"{c['kept']} kept"),
                   ("discarded", ", ".join(f"{a}: {b}" for a, b in c["discarded"].items()) or "none")]
        stat_rows = [("angular error (inliers)", rep["angular_error_deg"], "°"),
                     ("reprojection error (inliers)", rep["reprojection_error_px"], "px")]
        figs = cloud_views(res.points, rep_mean[k], "mean reprojection error (px)") + [
            report.hist_svg([("built", all_lengths), ("kept (inliers)", lengths)], "Track length",
                            "observations", integer=True),
            report.hist_svg([("inliers", rep_err[rows])], "Reprojection error", "pixels"),
            report.scatter_svg(np.degrees(res.parallax), rep_mean[k], "Error against parallax",
                               "parallax of the winning pair (degrees)", "mean reprojection error (px)", logy=True),
            report.bars_svg(c["discarded"], "Discarded tracks", "nothing discarded")]
        tables = [("Per image (worst mean reprojection error first)",
                   ("image", "observations", "kept", "dropped", "mean reproj. px", "mean angular °"),
                   per_image_rows(rec, obs, rows, rep_err, tr.errors))]
        report.write_html(tmp / "report.html", f"angtri triangulate — {method}", summary, stat_rows, figs,
                          tables, run=rep["run"])
        timing["report"] = time.perf_counter() - t0
        timing["total"] = time.perf_counter() - t_start
        report.write_json(tmp / "report.json", rep)
    return rep
