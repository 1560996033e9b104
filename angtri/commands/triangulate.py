"""`angtri triangulate`: a sparse model from posed images, any camera model, as compute -> result -> outputs.

    scene = io.colmap.read_model("model", points=False)   # or io.nerfstudio.read_transforms(...)
    result = compute(scene, "images/")                    # a Triangulated
    with export.atomic_dir("out") as tmp:
        write(result, tmp)                                # sparse/, points.ply, report.json, report.html
or `main(model=..., images=..., output=...)` for all of it.

Features once per image (`matching.features`), pose-guided matching per pair
(`matching.match`), both kept on disk (`io.h5`); tracks by union of the
matches (`multiview.build_tracks`), then the track machinery of
`retriangulate` (pairwise hypotheses, discard rules, scoring, refinement,
pixel bound).
"""
import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import export, images as _images, multiview, report
from ..cameras import track_rays
from ..control import Stage, checkpoint
from ..io import colmap, h5
from ..io.colmap import ModelError
from ..scene import Scene, csr
from ..tracks import TrackResult, per_track_mean, refine_mode, retriangulate_tracks

DEG = 180.0 / math.pi


@dataclass(frozen=True)
class Triangulated:
    """What `compute` found; no file paths, no HTML.

    input     the Scene of posed images given
    built     the input's cameras and images with every image's keypoints
              and the tracks built from the matches (T)
    scene     the output: the same with the kept points (K, ids 1..K), their
              inlier observations, colours from the images, `error` the mean
              reprojection error (px) of each point's inliers
    tracks    `tracks.TrackResult` over the T built tracks
    reproj    (M,) pixels, each built observation against its track's point
    mean_error, parallax (K,) radians
    pairs     the image row pairs matched; pairs_how: how they were chosen
    stages    matches left after each matcher stage, summed over the pairs
    refused   track joins refused (they would put two keypoints of one image
              into a track)
    options   as given (angles in radians); timing_s seconds per stage
    """
    input: Scene
    built: Scene
    scene: Scene
    tracks: TrackResult
    reproj: np.ndarray
    mean_error: np.ndarray
    parallax: np.ndarray
    pairs: list
    pairs_how: str
    stages: dict
    refused: int
    options: dict
    timing_s: dict


def compute(scene: Scene, images, *, pairs=None, cache=None, method="l1", max_error=math.radians(2.0),
            min_parallax=math.radians(1.5), min_track_length=2, max_pairs=10, refine="angular",
            max_reproj_error=4.0, features="sift", max_features=None, epipolar_px=2.0, ratio=None,
            matcher="verified", progress=None, cancelled=None) -> Triangulated:
    """Match and triangulate the posed images of `scene` (its points are
    ignored), found by name under the folder `images`.

    pairs: None (chosen from the poses: `multiview.select_pairs`), or
    (name0, name1) pairs; cache: a folder for features.h5 and matches.h5
    (hloc's layout): a run with the same folder and settings reuses what is
    there (default: a temporary folder). Angles in radians; the other
    options as `retriangulate.compute` and `matching.match` take them."""
    refine = refine_mode(refine)
    if scene.num_images < 2:
        raise ModelError(f"{scene.num_images} posed image(s); triangulation needs at least two")
    timing = {}
    paths, missing = _images.find(images, scene.names)
    if missing:
        raise ModelError(f"{images}: {len(missing)} of the {scene.num_images} posed images not found "
                         f"({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''})")
    import cv2
    for p in paths.values():
        if not cv2.haveImageReader(str(p)):
            raise ModelError(f"{p}: not a readable image")
    if pairs is None:
        pair_rows, how = multiview.select_pairs(scene)
    else:
        pos = {n: k for k, n in enumerate(scene.names)}
        unknown = [n for pr in pairs for n in pr if n not in pos]
        if unknown:
            raise ModelError(f"{unknown[0]!r} is not a posed image")
        pair_rows = sorted({(min(pos[a], pos[b]), max(pos[a], pos[b])) for a, b in pairs if a != b})
        how = f"{len(pair_rows)} pairs given"
    settings = dict(features=features, max_features=max_features)
    match_settings = dict(settings, method=method, max_error=max_error, min_parallax=min_parallax,
                          epipolar_px=epipolar_px, ratio=ratio, matcher=matcher)
    cache_dir = tempfile.TemporaryDirectory(prefix="angtri-cache-") if cache is None else None
    folder = Path(cache_dir.name) if cache_dir is not None else Path(cache)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        image_cache = multiview.ImageCache(scene, paths)
        with h5.FeatureStore(folder / "features.h5", settings) as fs:
            t0 = time.perf_counter()
            n_kp = multiview.extract(scene, image_cache, fs, features=features, max_features=max_features,
                                     progress=progress, cancelled=cancelled)
            timing["features"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            with h5.MatchStore(folder / "matches.h5", match_settings) as ms:
                found, stages = multiview.match_pairs(
                    scene, pair_rows, image_cache, fs, ms, method=method, max_error=max_error,
                    min_parallax=min_parallax, epipolar_px=epipolar_px, ratio=ratio, matcher=matcher,
                    progress=progress, cancelled=cancelled)
            timing["match"] = time.perf_counter() - t0
            keypoints = [fs.get(name).xy for name in scene.names]
    finally:
        if cache_dir is not None:
            cache_dir.cleanup()

    checkpoint(cancelled)
    t0 = time.perf_counter()
    ptr, img, kp, refused = multiview.build_tracks(n_kp, found)
    T = len(ptr) - 1
    built = scene.with_keypoints(keypoints).with_points(
        np.arange(1, T + 1, dtype=np.uint64), np.full((T, 3), np.nan), np.zeros((T, 3), np.uint8),
        np.zeros(T), ptr, img, kp)
    timing["tracks"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    rays = track_rays(built)
    tr = retriangulate_tracks(built, rays, method=method, max_error=max_error, min_parallax=min_parallax,
                              max_pairs=max_pairs, refine=refine, max_reproj_error=max_reproj_error,
                              min_track_length=min_track_length, progress=progress, cancelled=cancelled)
    timing["triangulate"] = time.perf_counter() - t0
    timing.update({f"triangulate.{k}": v for k, v in tr.timing_s.items()})
    if not tr.kept.any():
        raise ModelError(f"no point survived: {sum(n_kp)} keypoints, {stages.get('depth_support', stages.get('mutual', 0))} "
                         f"matches over {len(pair_rows)} pairs (wrong poses or cameras?)")

    checkpoint(cancelled)
    t0 = time.perf_counter()
    from ..cameras import reprojection_errors
    reproj = tr.reproj if tr.reproj is not None else reprojection_errors(built, np.nan_to_num(tr.points))
    kept, inlier = tr.kept, tr.inlier
    colours, _ = _images.track_colours(built, inlier, paths, np.full((T, 3), 128, np.uint8))
    mean_px = per_track_mean(built.track_of, reproj, inlier, T)
    mean_ang = per_track_mean(built.track_of, tr.errors, inlier, T)
    rows = inlier
    n = np.bincount(built.track_of[rows], minlength=T)[kept]
    K = int(kept.sum())
    out = built.with_points(np.arange(1, K + 1, dtype=np.uint64), tr.points[kept], colours[kept], mean_px[kept],
                            csr(n), built.track_image[rows], built.track_kp[rows])
    timing["result"] = time.perf_counter() - t0
    options = dict(method=method, max_error=max_error, min_parallax=min_parallax,
                   min_track_length=min_track_length, max_pairs=max_pairs, refine=refine,
                   max_reproj_error=max_reproj_error, features=features, max_features=max_features,
                   epipolar_px=epipolar_px, ratio=ratio, matcher=matcher, images=str(images),
                   cache=None if cache is None else str(cache))
    return Triangulated(scene, built, out, tr, reproj, mean_ang[kept], tr.parallax[kept], pair_rows, how,
                        stages, refused, options, timing)


# --- outputs ------------------------------------------------------------------------------------

def write(result: Triangulated, folder, *, cancelled=None):
    """sparse/ (binary COLMAP model: cameras and poses as given, every
    image's keypoints as its points2D, the new points3D), points.ply,
    report.json and report.html into the existing folder `folder`."""
    folder = Path(folder)
    s = result.scene
    t0 = time.perf_counter()
    (folder / "sparse").mkdir()
    colmap.write_model(s, folder / "sparse")
    checkpoint(cancelled)
    export.write_ply(folder / "points.ply", s.xyz, s.rgb, error=result.mean_error * DEG,
                     parallax=result.parallax * DEG, n_inliers=s.track_lengths, **export.split_id(s.point_ids))
    result.timing_s["write"] = time.perf_counter() - t0
    checkpoint(cancelled)
    t0 = time.perf_counter()
    rep = report_dict(result)
    _report_page(result, rep, folder / "report.html")
    result.timing_s["report"] = time.perf_counter() - t0
    report.write_json(folder / "report.json", rep)


def report_dict(result: Triangulated):
    s, tr, b = result.scene, result.tracks, result.built
    opts = report.options_in_degrees(result.options)
    lengths, built_lengths = s.track_lengths, b.track_lengths
    return {
        "method": opts["method"],
        "run": report.run_info(opts),
        "options": opts,
        "model": {"images": result.input.num_images, "cameras": len(result.input.cameras),
                  "camera_models": sorted({c.model_name for c in result.input.cameras.values()})},
        "keypoints_per_image": {n: int(b.kp_ptr[k + 1] - b.kp_ptr[k]) for k, n in enumerate(b.names)},
        "pairs": {"matched": len(result.pairs), "chosen": result.pairs_how},
        "matches_by_stage": result.stages,
        "tracks": {"built": b.num_points, "refused_joins": result.refused,
                   "by_length_built": {int(v): int(c) for v, c in zip(*np.unique(built_lengths, return_counts=True))},
                   "by_length_kept": {int(v): int(c) for v, c in zip(*np.unique(lengths, return_counts=True))}},
        "counts": {"tracks": b.num_points, "kept": s.num_points, "discarded": report.discarded(tr.reasons),
                   "observations": s.num_observations,
                   "observations_over_max_reproj_error": tr.dropped_reproj},
        "angular_error_deg": report.stats(tr.errors[tr.inlier], DEG),
        "reprojection_error_px": report.stats(result.reproj[tr.inlier]),
        "points_with_mean_error_over_2px": float(np.mean(s.error > 2)),
        "timing_s": result.timing_s,
    }


def summary(result: Triangulated):
    rep = report_dict(result)
    c, r = rep["counts"], rep["reprojection_error_px"]
    lines = [f"method {rep['method']}, refine {result.options['refine']}: {result.input.num_images} images, "
             f"{result.pairs_how}; {c['tracks']} tracks, kept {c['kept']} points ({c['observations']} observations)",
             "matches by stage (all pairs): " + " -> ".join(f"{k} {v}" for k, v in rep["matches_by_stage"].items())]
    if r["mean"] is not None:
        lines.append(f"reprojection error mean {r['mean']:.3f} px, median {r['median']:.3f} px; "
                     f"{100 * rep['points_with_mean_error_over_2px']:.2f}% of points over 2 px")
    return lines


def _report_page(result, rep, path):
    s, tr, b = result.scene, result.tracks, result.built
    c = rep["counts"]
    rows = [("method", rep["method"]), ("images", f"{result.input.num_images} posed, from {result.options['images']}"),
            ("pairs", result.pairs_how),
            ("matches by stage (all pairs)", " → ".join(f"{k} {v}" for k, v in result.stages.items())),
            ("tracks", f"{c['tracks']} built ({result.refused} joins refused: two keypoints of one image), "
                       f"{c['kept']} kept"),
            ("discarded", ", ".join(f"{k}: {v}" for k, v in c["discarded"].items()) or "none"),
            ("total time", f"{sum(v for k, v in result.timing_s.items() if '.' not in k):.1f} s")]
    stat_rows = [("angular error (inliers)", rep["angular_error_deg"], "°"),
                 ("reprojection error (inliers)", rep["reprojection_error_px"], "px")]
    figs = report.cloud_views(s.xyz, s.error, "mean reprojection error (px)") + [
        report.hist_svg([("built", b.track_lengths), ("kept (inliers)", s.track_lengths)], "Track length",
                        "observations", integer=True),
        report.hist_svg([("inliers", result.reproj[tr.inlier])], "Reprojection error", "pixels"),
        report.scatter_svg(result.parallax * DEG, s.error, "Error against parallax",
                           "parallax of the winning pair (degrees)", "mean reprojection error (px)", logy=True),
        report.bars_svg(c["discarded"], "Discarded tracks", "nothing discarded")]
    table = report.per_image_table(b, tr.inlier, result.reproj, tr.errors)
    report.write_html(path, f"angtri triangulate — {rep['method']}", rows, stat_rows, figs, [table], run=rep["run"])


def main(*, model, images, output, pairs=None, overwrite=False, progress=None, cancelled=None,
         **options) -> Triangulated:
    """Read the posed images of the COLMAP model at `model`, match the images
    under `images`, triangulate (`compute`'s options) and write the outputs
    into `output`, whole or not at all. pairs: an hloc-style pairs file."""
    inputs = (model, images, pairs, options.get("cache"))
    export.check_target(output, overwrite, inputs)
    Stage(progress, cancelled, "reading model", 1)
    t0 = time.perf_counter()
    scene = colmap.read_model(model, points=False)
    pair_names = None if pairs is None else multiview.read_pairs(pairs, scene.names)
    t_read = time.perf_counter() - t0
    result = compute(scene, images, pairs=pair_names, progress=progress, cancelled=cancelled, **options)
    result.timing_s["read"] = t_read
    result.options.update(model=str(model), pairs=None if pairs is None else str(pairs))
    Stage(progress, cancelled, "writing outputs", 1)
    with export.atomic_dir(output, overwrite, inputs, cancelled) as tmp:
        write(result, tmp, cancelled=cancelled)
    return result
