"""`angtri triangulate`: a sparse model from posed images, any camera model, as compute -> result -> outputs.

    scene = io.colmap.read_model("model", points=False)
    result = compute(scene, "images/")     # a Triangulated
    with export.atomic_dir("out") as tmp:
        write(result, tmp)                 # sparse/, points.ply, report.json, report.html
or, from any pose format angtri reads (`io.posed`: transforms.json,
poses_bounds.npy, cameras_sphere.npz, ...),
    posed = io.posed.read_posed("data/transforms.json")
    result = compute(posed.scene, posed.paths)
    ... write(result, tmp, transforms=posed.transforms)  # and sparse_pc.ply, transforms.json
or `main(model=..., images=..., output=...)` for all of it.

`compute` is the composition of the pipeline's steps, each a module with a
keyword `main()` over files (hloc's layout) for running them one by one:
the pairs (`angtri.pairs`, `commands.pairs.main`: pairs.txt), the features
once per image (`angtri.features`: features.h5), pose-guided matching and
verification per pair (`angtri.matches`: matches.h5), tracks by union of
the matches and their points (`angtri.tracks.build`: the model), with the
track machinery of `retriangulate` (pairwise hypotheses, discard rules,
scoring, refinement, pixel bound).
"""
import dataclasses
import math
import os
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import _dask, export, features as _features, images as _images, matches as _matches, pairs as _pairs, \
    report, view3d
from ..control import Stage, checkpoint
from ..io import colmap, h5, hloc, nerfstudio
from ..io.posed import read_posed
from ..io.colmap import ModelError
from ..images import ImageCache
from ..scene import Scene
from ..tracks import TrackResult, build, refine_mode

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
    notes: tuple = ()

    def to_pycolmap(self):
        """The output model as a `pycolmap.Reconstruction` (what sparse/ holds)."""
        return colmap.to_reconstruction(self.scene)


def compute(scene: Scene, images, *, pairs=None, cache=None, method="l1", max_error=math.radians(2.0),
            min_parallax=math.radians(1.5), min_track_length=2, max_pairs=10, refine="angular",
            max_reproj_error=4.0, features="sift", matches=None, max_features=None, epipolar_px=2.0,
            ratio=None, matcher="verified", workers=1, scheduler=None, progress=None,
            cancelled=None) -> Triangulated:
    """Match and triangulate the posed images of `scene` (its points are
    ignored): `images` a folder holding them by name, or one path per image
    row.

    pairs: None (chosen from the poses: `pairs.select`), or
    (name0, name1) pairs; cache: a folder for features.h5 and matches.h5
    (hloc's layout): a run with the same folder and settings reuses what is
    there (default: a temporary folder, the matches in memory). workers:
    processes for the pair stages (matching, the deferred dense check) and
    threads for the features, these in a process of their own
    (`features.extract`, `_pool.Workers`); 1: all here, features on two
    threads. With more than one, a script that calls this needs the
    `if __name__ == "__main__":` guard that Python's multiprocessing asks
    for (the workers are spawned and import the main module). Angles in
    radians; the other options as `retriangulate.compute` and
    `matching.match` take them. scene: a Scene, a `pycolmap.Reconstruction`
    or a COLMAP model folder's path (its points ignored).

    features: an OpenCV detector (sift, orb, akaze, brisk), or the path of
    hloc's features.h5, with `matches` the path of its matches.h5 and
    `pairs` given: hloc's keypoints and matches (`io.hloc`) instead of
    angtri's own, verified against the poses (`matches.verified_hloc`), then
    tracks and points as for angtri's own matches.

    scheduler: the address of a Dask scheduler (`dask scheduler`): the
    features (one task an image) and the pair stages (matching, the
    deferred checks) run on its workers (`_dask.DaskWorkers`), which read
    the images and `cache` (required: a folder they share) at the paths
    given here; the tracks and points are built here. The same model as
    without it."""
    scene = colmap.as_scene(scene, points=False)
    refine = refine_mode(refine)
    if scene.num_images < 2:
        raise ModelError(f"{scene.num_images} posed image(s); triangulation needs at least two")
    timing = {}
    paths = _images.posed_paths(scene, images)
    pair_rows, how = _pair_rows(scene, pairs)
    from_hloc = hloc.is_h5(features)
    if from_hloc != (matches is not None) or (from_hloc and pairs is None):
        raise ModelError("hloc's files go together: --features FEATURES.h5 --matches MATCHES.h5 --pairs PAIRS.txt")
    if scheduler is not None and cache is None and not from_hloc:
        raise ModelError("a Dask cluster (--scheduler) needs --cache DIR: a folder its workers share, for "
                         "features.h5")
    feature_settings = _features.settings(features, max_features)
    match_options = dict(method=method, max_error=max_error, min_parallax=min_parallax, epipolar_px=epipolar_px,
                         ratio=ratio, matcher=matcher)
    stores = (_hloc_stores(features, matches) if from_hloc else
              _stores(cache, feature_settings, _matches.settings(feature_settings, **match_options)))
    notes = []
    with stores as (fs, ms), _dask.client(scheduler) as client:
        if client is not None:
            notes += _dask.worker_notes(client)
        if from_hloc:
            t0 = time.perf_counter()
            n_kp, found, stages = _matches.verified_hloc(scene, pair_rows, fs, ms, method=method,
                                                         max_error=max_error, min_parallax=min_parallax,
                                                         epipolar_px=epipolar_px, progress=progress,
                                                         cancelled=cancelled)
            timing["match"] = time.perf_counter() - t0
            third = _matches.third_view_confirmed(n_kp, found)
        else:   # the steps: features, then matches (`features.main`, `matches.main` over files)
            image_cache = ImageCache(scene, paths, fs)
            t0 = time.perf_counter()
            n_kp = _features.extract(scene, image_cache, fs, features=features, max_features=max_features,
                                     progress=progress, cancelled=cancelled, workers=workers, client=client)
            timing["features"] = time.perf_counter() - t0
            found, third, stages = _matches.run(scene, pair_rows, image_cache, ms, workers=workers, client=client,
                                                progress=progress, cancelled=cancelled, timing=timing,
                                                **match_options)
        # then tracks and points (`tracks.build.main` over files)
        t0 = time.perf_counter()
        stages["third_view_confirmed"] = int(third.sum())
        joined = build.joins(n_kp, found, third)
        del found, third   # the pairs' matches, not needed from here on
        ms.close()
        timing["tracks"] = time.perf_counter() - t0
        # hloc's features without descriptors (dense matchers): no look for a track's keypoint elsewhere
        extend = pair_rows if not from_hloc or fs.has_descriptors(scene.names) else []
        built, tr, refused = build.points(scene, joined, extend, fs, method=method, max_error=max_error,
                                          min_parallax=min_parallax, min_track_length=min_track_length,
                                          max_pairs=max_pairs, refine=refine, max_reproj_error=max_reproj_error,
                                          epipolar_px=epipolar_px, progress=progress, cancelled=cancelled,
                                          timing=timing)
    if not tr.kept.any():
        raise ModelError(f"no point survived: {sum(n_kp)} keypoints, {stages.get('depth_support', stages.get('mutual', 0))} "
                         f"matches over {len(pair_rows)} pairs (wrong poses or cameras?)")
    checkpoint(cancelled)
    t0 = time.perf_counter()
    out, reproj, mean_ang = build.kept_model(built, tr, paths)
    timing["result"] = time.perf_counter() - t0
    options = dict(method=method, max_error=max_error, min_parallax=min_parallax,
                   min_track_length=min_track_length, max_pairs=max_pairs, refine=refine,
                   max_reproj_error=max_reproj_error, features=features, max_features=max_features,
                   epipolar_px=epipolar_px, ratio=ratio, matcher=matcher, workers=workers, scheduler=scheduler,
                   images=str(images) if isinstance(images, (str, os.PathLike)) else _images.folder_of(paths),
                   cache=None if cache is None else str(cache))
    return Triangulated(scene, built, out, tr, reproj, mean_ang, tr.parallax[tr.kept], pair_rows, how,
                        stages, refused, options, timing, tuple(notes))


def _pair_rows(scene, pairs):
    """(image row pairs (a < b), how they were chosen) of the (name0, name1)
    `pairs`, or chosen from the poses (`pairs.select`) where None."""
    if pairs is None:
        return _pairs.select(scene)
    pos = {n: k for k, n in enumerate(scene.names)}
    unknown = [n for pr in pairs for n in pr if n not in pos]
    if unknown:
        raise ModelError(f"{unknown[0]!r} is not a posed image")
    rows = sorted({(min(pos[a], pos[b]), max(pos[a], pos[b])) for a, b in pairs if a != b})
    return rows, f"{len(rows)} pairs given"


@contextmanager
def _hloc_stores(features, matches):
    """hloc's (features.h5, matches.h5), open read-only for the run."""
    with hloc.HlocFeatures(features) as fs, hloc.HlocMatches(matches) as ms:
        yield fs, ms


@contextmanager
def _stores(cache, feature_settings, match_settings):
    """(features.h5, matches.h5) stores in the folder `cache`; without one,
    features.h5 in a temporary folder removed afterwards and the matches in
    memory (`io.h5.MatchMemory`: the tracks need them all at once anyway)."""
    tmp = tempfile.TemporaryDirectory(prefix="angtri-cache-") if cache is None else None
    folder = Path(tmp.name if tmp is not None else cache)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with h5.FeatureStore(folder / "features.h5", feature_settings) as fs, \
                (h5.MatchStore(folder / "matches.h5", match_settings) if tmp is None else h5.MatchMemory()) as ms:
            yield fs, ms
    finally:
        if tmp is not None:
            tmp.cleanup()


# --- outputs ------------------------------------------------------------------------------------

def write(result: Triangulated, folder, *, transforms=None, normalisation=None, cancelled=None):
    """sparse/ (binary COLMAP model: cameras and poses as given, every
    image's keypoints as its points2D, the new points3D), points.ply,
    report.json and report.html into the existing folder `folder`; with
    `transforms` (the `io.nerfstudio.Transforms` the scene came from) also
    sparse_pc.ply (float x, y, z and uchar colours, as ns-process-data
    writes it) and a copy of the json for that folder, its ply_file_path
    set: a dataset folder `ns-train splatfacto --data` takes as it is;
    with `normalisation` (an `io.neus.Normalisation`) points_normalised.ply,
    the points in its unit-sphere frame. Returns the result with the
    write's and the report's timings added (a copy)."""
    folder = Path(folder)
    s = result.scene
    timing = dict(result.timing_s)   # the result given stays as it is: a copy with these timings is returned
    result = dataclasses.replace(result, timing_s=timing)
    t0 = time.perf_counter()
    (folder / "sparse").mkdir()
    colmap.write_model(s, folder / "sparse")
    checkpoint(cancelled)
    export.write_ply(folder / "points.ply", s.xyz, s.rgb, error=result.mean_error * DEG,
                     parallax=result.parallax * DEG, n_inliers=s.track_lengths, **export.split_id(s.point_ids))
    if transforms is not None:
        export.write_ply(folder / "sparse_pc.ply", s.xyz, s.rgb, xyz_type="<f4")
        nerfstudio.write_transforms(transforms, folder / "transforms.json", ply_file_path="sparse_pc.ply")
    if normalisation is not None:
        export.write_ply(folder / "points_normalised.ply", normalisation.to_normalised(s.xyz), s.rgb)
    timing["write"] = time.perf_counter() - t0
    checkpoint(cancelled)
    t0 = time.perf_counter()
    rep = report_dict(result)
    _report_page(result, rep, folder / "report.html")
    timing["report"] = time.perf_counter() - t0   # report.json's timings hold it (the same dict)
    report.write_json(folder / "report.json", rep)
    return result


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
        "notes": list(result.notes),
        "pairs": {"matched": len(result.pairs), "chosen": result.pairs_how},
        "matches_by_stage": result.stages,
        "tracks": {"built": b.num_points, "refused_joins": result.refused,
                   "by_length_built": {int(v): int(c) for v, c in zip(*np.unique(built_lengths, return_counts=True))},
                   "by_length_kept": {int(v): int(c) for v, c in zip(*np.unique(lengths, return_counts=True))}},
        "counts": {"tracks": b.num_points, "kept": s.num_points, "discarded": report.discarded(tr.reasons),
                   "observations": s.num_observations,
                   "observations_over_max_reproj_error": tr.dropped_reproj,
                   "observations_over_image_noise": tr.dropped_noise},
        "angular_error_deg": report.stats(tr.errors[tr.inlier], DEG),
        "reprojection_error_px": report.stats(result.reproj[tr.inlier]),
        "points_with_mean_error_over_2px": float(np.mean(s.error > 2)),
        "timing_s": result.timing_s,
    }


def summary(result: Triangulated):
    rep = report_dict(result)
    c, r = rep["counts"], rep["reprojection_error_px"]
    lines = [f"note: {n}" for n in result.notes]
    lines += [f"method {rep['method']}, refine {result.options['refine']}: {result.input.num_images} images, "
             f"{result.pairs_how}; {c['tracks']} tracks, kept {c['kept']} points ({c['observations']} observations)",
             "matches (all pairs): " + _stage_text(rep["matches_by_stage"])]
    if r["mean"] is not None:
        lines.append(f"reprojection error mean {r['mean']:.3f} px, median {r['median']:.3f} px; "
                     f"{100 * rep['points_with_mean_error_over_2px']:.2f}% of points over 2 px")
    return lines


_CHAIN = ("candidates", "mutual", "triangulated", "orientation_scale", "distinct")


def _stage_text(stages):
    """The matcher's chain of stages, then the counts beside it: candidate
    matches kept unverified, those a third view confirmed, and the two-view
    ones that went through the deferred checks."""
    chain = " -> ".join(f"{k} {stages[k]}" for k in _CHAIN if k in stages)
    rest = ", ".join(f"{k} {v}" for k, v in stages.items() if k not in _CHAIN)
    return chain + (f"; {rest}" if rest else "")


def _report_page(result, rep, path):
    s, tr, b = result.scene, result.tracks, result.built
    c = rep["counts"]
    rows = [("method", rep["method"]), ("images", f"{result.input.num_images} posed, from {result.options['images']}"),
            ("pairs", result.pairs_how),
            ("matches (all pairs)", _stage_text(result.stages)),
            ("tracks", f"{c['tracks']} built ({result.refused} joins refused: two keypoints of one image), "
                       f"{c['kept']} kept"),
            ("discarded", ", ".join(f"{k}: {v}" for k, v in c["discarded"].items()) or "none"),
            ("total time", f"{sum(v for k, v in result.timing_s.items() if '.' not in k):.1f} s")]
    stat_rows = [("angular error (inliers)", rep["angular_error_deg"], "°"),
                 ("reprojection error (inliers)", rep["reprojection_error_px"], "px")]
    figs = [
        report.hist_svg([("built", b.track_lengths), ("kept (inliers)", s.track_lengths)], "Track length",
                        "observations", integer=True),
        report.hist_svg([("inliers", result.reproj[tr.inlier])], "Reprojection error", "pixels"),
        report.scatter_svg(result.parallax * DEG, s.error, "Error against parallax",
                           "parallax of the winning pair (degrees)", "mean reprojection error (px)", logy=True),
        report.bars_svg(c["discarded"], "Discarded tracks", "nothing discarded")]
    table = report.per_image_table(b, tr.inlier, result.reproj, tr.errors)
    report.write_html(path, f"angtri triangulate — {rep['method']}", rows, stat_rows, figs, [table], run=rep["run"],
                      view=view3d.cloud_view(s.xyz, s.rgb, s.error, s))


def main(*, model, images=None, output, pairs=None, overwrite=False, normalised=False, undistort=False,
         progress=None, cancelled=None, **options) -> Triangulated:
    """Read the posed images of `model` (a COLMAP model folder, a
    transforms.json of nerfstudio, instant-ngp or NeRF-synthetic, LLFF's
    poses_bounds.npy, NeuS/IDR's cameras npz, or a folder holding one:
    `io.posed`), match the images (under `images`: required for a COLMAP
    model; for the others it replaces the folder the format names),
    triangulate (`compute`'s options) and write the outputs into `output`,
    whole or not at all. pairs: an hloc-style pairs file; normalised: also
    points_normalised.ply, the points in a NeuS/IDR capture's unit-sphere
    frame (its scale_mat); undistort: also undistorted/ (images/ and
    sparse/0/ with PINHOLE cameras, `export.write_undistorted`)."""
    Stage(progress, cancelled, "reading model", 1)
    t0 = time.perf_counter()
    inputs = (model, images, pairs, options.get("cache"), options.get("matches"),
              options.get("features") if hloc.is_h5(options.get("features")) else None)
    export.check_target(output, overwrite, inputs)
    posed = read_posed(model, images)
    if normalised and posed.normalisation is None:
        raise ModelError(f"{model}: --normalised needs a NeuS/IDR cameras npz with scale_mat_0")
    if undistort:
        export.check_undistortable(posed.scene)
    if posed.paths is not None:
        inputs += tuple({p.parent for p in posed.paths})
        export.check_target(output, overwrite, inputs)
    scene = posed.scene
    pair_names = None if pairs is None else _pairs.read_pairs(pairs, scene.names)
    t_read = time.perf_counter() - t0
    result = compute(scene, posed.paths if posed.paths is not None else images, pairs=pair_names,
                     progress=progress, cancelled=cancelled, **options)
    notes = list(posed.notes) + list(result.notes)
    if posed.paths is not None:
        notes.append(f"sparse/ names each image by its path relative to {posed.image_root}")
    result = dataclasses.replace(result, notes=tuple(notes), timing_s={**result.timing_s, "read": t_read},
                                 options={**result.options, "model": str(model), "poses": posed.format,
                                          "pairs": None if pairs is None else str(pairs)})
    Stage(progress, cancelled, "writing outputs", 1)
    with export.atomic_dir(output, overwrite, inputs, cancelled) as tmp:
        result = write(result, tmp, transforms=posed.transforms,
                       normalisation=posed.normalisation if normalised else None, cancelled=cancelled)
        if undistort:
            Stage(progress, cancelled, "undistorting images", 1)
            export.write_undistorted(tmp / "sparse", posed.image_root, tmp / export.UNDISTORTED)
    return result
