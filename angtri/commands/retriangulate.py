"""`angtri retriangulate`: every track of a COLMAP model retriangulated, as compute -> result -> outputs.

    scene = io.colmap.read_model("sparse/0")
    result = compute(scene, method="l1")          # a Retriangulated
    with export.atomic_dir("out") as tmp:
        write(result, tmp)                        # sparse/, points.ply, report.json, report.html
or `main(model="sparse/0", output="out")` for all of it.
"""
import math
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from .. import export, images as _images, report, view3d
from ..cameras import reprojection_errors, track_rays
from ..control import Stage, checkpoint
from ..io import colmap
from ..scene import Scene
from ..tracks import TrackResult, per_track_mean, refine_mode, retriangulate_tracks, track_errors

DEG = 180.0 / math.pi


@dataclass(frozen=True)
class Retriangulated:
    """What `compute` found; no file paths, no HTML.

    input     the Scene read (T tracks, M observations)
    scene     the output: its cameras and images, the kept tracks (K) with
              their inlier observations, ids kept, points refined, colours,
              `error` the mean reprojection error (px) of each point's inliers
    tracks    the `tracks.TrackResult` over all T tracks
    input_angular, input_reproj   (M,) the input points' errors (rad, px)
    reproj    (M,) ours in pixels against the point each track ends with
    mean_error, parallax (K,) radians: mean angular error over the inliers,
              parallax of the winning pair
    options   the options as given (angles in radians)
    colours   None without an image folder, else {found, missing, unreadable, names}
    timing_s  seconds per stage
    """
    input: Scene
    scene: Scene
    tracks: TrackResult
    input_angular: np.ndarray
    input_reproj: np.ndarray
    reproj: np.ndarray
    mean_error: np.ndarray
    parallax: np.ndarray
    options: dict
    colours: dict
    timing_s: dict

    @property
    def kept(self):
        return self.tracks.kept

    def to_pycolmap(self):
        """The output model as a `pycolmap.Reconstruction` (what sparse/ holds)."""
        return colmap.to_reconstruction(self.scene)

    @cached_property
    def report(self):
        """report.json's content (`report_dict`), made once."""
        return report_dict(self)


def compute(scene: Scene, *, method="l1", max_error=math.radians(2.0), min_parallax=math.radians(1.5),
            max_pairs=10, refine="angular", max_reproj_error=4.0, min_track_length=2, images=None,
            progress=None, cancelled=None) -> Retriangulated:
    """Retriangulate every track of `scene` (see `tracks.retriangulate_tracks`
    for the method, the discard rules, `refine` and the pixel bound
    `max_reproj_error`, pixels, None: off). Angles in radians. images: an
    image folder to colour the points from (their mean colour over the
    inlier observations; points seen only in missing images keep theirs).
    progress(stage, done, total) and cancelled() as in `angtri.control`.
    scene: a Scene, a `pycolmap.Reconstruction` or a model folder's path."""
    scene = colmap.as_scene(scene)
    refine = refine_mode(refine)
    if scene.num_points == 0:
        raise colmap.ModelError("the model has no 3D points to retriangulate")
    timing = {}
    t0 = time.perf_counter()
    paths, missing = {}, []
    if images is not None:
        paths, missing = _images.find(images, scene.names)
        if not paths:
            raise colmap.ModelError(f"{images}: none of the model's {scene.num_images} images is there "
                                    f"(looked for {scene.names[0]}, ...)")
    rays = track_rays(scene)
    timing["rays"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    tr = retriangulate_tracks(scene, rays, method=method, max_error=max_error, min_parallax=min_parallax,
                              max_pairs=max_pairs, refine=refine, max_reproj_error=max_reproj_error,
                              min_track_length=min_track_length, progress=progress, cancelled=cancelled)
    timing["retriangulate"] = time.perf_counter() - t0
    timing.update({f"retriangulate.{k}": v for k, v in tr.timing_s.items()})

    stage = Stage(progress, cancelled, "measuring errors", 1)
    t0 = time.perf_counter()
    input_angular = track_errors(scene.xyz, scene.track_ptr, rays)
    rays = None   # 72 bytes per observation back
    input_reproj = reprojection_errors(scene)
    reproj = tr.reproj if tr.reproj is not None else reprojection_errors(scene, np.nan_to_num(tr.points))
    timing["errors"] = time.perf_counter() - t0
    stage.step()

    t0 = time.perf_counter()
    track_of, kept, inlier = scene.track_of, tr.kept, tr.inlier
    colours = scene.rgb
    info = None
    if images is not None:
        checkpoint(cancelled)
        colours, unreadable = _images.track_colours(scene, inlier, paths, scene.rgb)
        info = {"found": len(paths), "missing": len(missing), "unreadable": len(unreadable),
                "names": (missing + unreadable)[:50]}
    mean_px = per_track_mean(track_of, reproj, inlier, scene.num_points)
    mean_ang = per_track_mean(track_of, tr.errors, inlier, scene.num_points)
    out = scene.with_points(scene.point_ids[kept], tr.points[kept], colours[kept], mean_px[kept],
                            *_kept_tracks(scene, kept, inlier))
    timing["result"] = time.perf_counter() - t0
    options = dict(method=method, max_error=max_error, min_parallax=min_parallax, max_pairs=max_pairs,
                   refine=refine, max_reproj_error=max_reproj_error, min_track_length=min_track_length,
                   images=None if images is None else str(images))
    return Retriangulated(scene, out, tr, input_angular, input_reproj, reproj, mean_ang[kept],
                          tr.parallax[kept], options, info, timing)


def _kept_tracks(scene, kept, inlier):
    """(track_ptr, track_image, track_kp) of the kept tracks' inliers."""
    rows = kept[scene.track_of] & inlier
    n = np.bincount(scene.track_of[rows], minlength=scene.num_points)[kept]
    return np.concatenate([[0], np.cumsum(n)]).astype(np.int64), scene.track_image[rows], scene.track_kp[rows]


# --- outputs ------------------------------------------------------------------------------------

def write(result: Retriangulated, folder, *, cancelled=None):
    """sparse/ (binary COLMAP model), points.ply, report.json and
    report.html into the existing folder `folder`. The model is written in
    a thread of its own beside the report (its kernels and file writes
    release the GIL); an error or a cancellation here waits for it.
    Returns the result with the write's and the report's timings added (a
    copy)."""
    import dataclasses
    from concurrent.futures import ThreadPoolExecutor
    folder = Path(folder)
    (folder / "sparse").mkdir()
    s = result.scene
    timing = dict(result.timing_s)   # the result given stays as it is
    result = dataclasses.replace(result, timing_s=timing)

    def model():
        t0 = time.perf_counter()
        colmap.write_model(s, folder / "sparse")
        timing["write.model"] = time.perf_counter() - t0
    with ThreadPoolExecutor(1, thread_name_prefix="angtri-writer") as pool:
        written = pool.submit(model)
        t0 = time.perf_counter()
        export.write_ply(folder / "points.ply", s.xyz, s.rgb, error=result.mean_error * DEG,
                         parallax=result.parallax * DEG, n_inliers=s.track_lengths, **export.split_id(s.point_ids))
        timing["write.cloud"] = time.perf_counter() - t0
        checkpoint(cancelled)
        t0 = time.perf_counter()
        rep = result.report
        _report_page(result, rep, folder / "report.html")
        timing["report"] = time.perf_counter() - t0
        written.result()
    report.write_json(folder / "report.json", rep)
    return result


def report_dict(result: Retriangulated):
    """report.json's content: counts, discard reasons, errors before and after, timings."""
    s, tr, inp = result.scene, result.tracks, result.input
    kept_rows = tr.kept[inp.track_of]
    o = result.options
    return {
        "method": o["method"],
        "run": report.run_info(report.options_in_degrees(o)),
        "options": report.options_in_degrees(o),
        "model": {"images": inp.num_images, "cameras": len(inp.cameras),
                  "camera_models": sorted({c.model_name for c in inp.cameras.values()})},
        "counts": {"tracks": inp.num_points, "kept": s.num_points,
                   "discarded": report.discarded(tr.reasons),
                   "observations": inp.num_observations, "inlier_observations": s.num_observations,
                   "observations_over_max_reproj_error": tr.dropped_reproj},
        "images": result.colours,
        "input": {"angular_error_deg": report.stats(result.input_angular, DEG),
                  "reprojection_error_px": report.stats(result.input_reproj)},
        "ours": {"angular_error_deg": report.stats(tr.errors[tr.inlier], DEG),
                 "reprojection_error_px": report.stats(result.reproj[tr.inlier])},
        "ours_all_observations_of_kept_tracks": {
            "angular_error_deg": report.stats(tr.errors[kept_rows], DEG),
            "reprojection_error_px": report.stats(result.reproj[kept_rows])},
        "moved": report.stats(np.linalg.norm(s.xyz - inp.xyz[tr.kept], axis=1)),
        "timing_s": result.timing_s,
    }


def summary(result: Retriangulated):
    """The command line's lines about a result."""
    rep = result.report
    c = rep["counts"]
    lines = [f"method {rep['method']}, refine {result.options['refine']}: kept {c['kept']} of "
             f"{c['tracks']} tracks ({100 * c['kept'] / max(c['tracks'], 1):.1f}%), "
             f"{c['inlier_observations']} of {c['observations']} observations"]
    if c["discarded"]:
        lines.append("discarded: " + ", ".join(f"{k} {v}" for k, v in c["discarded"].items()))
    for name, key in (("input", "input"), ("ours ", "ours")):
        a, r = rep[key]["angular_error_deg"], rep[key]["reprojection_error_px"]
        if a["mean"] is not None:
            lines.append(f"{name} error: angular mean {a['mean']:.4f}° median {a['median']:.4f}°;"
                         f" reprojection mean {r['mean']:.3f} px median {r['median']:.3f} px")
    im = result.colours
    if im and (im["missing"] or im["unreadable"]):
        lines.append(f"colours: {im['missing']} image(s) missing and {im['unreadable']} unreadable "
                     f"of {im['found'] + im['missing']}; their points keep the model's colours")
    return lines


def _report_page(result, rep, path):
    """report.html: the summary, error statistics, figures and the per-image table."""
    s, tr, inp = result.scene, result.tracks, result.input
    c, o = rep["counts"], rep["options"]
    kept = tr.kept
    rows = [("method", rep["method"]), ("images / cameras", f"{rep['model']['images']} / "
            f"{rep['model']['cameras']} ({', '.join(rep['model']['camera_models'])})"),
            ("tracks", c["tracks"]), ("kept", f"{c['kept']} ({100 * c['kept'] / max(c['tracks'], 1):.1f}%)"),
            ("discarded", ", ".join(f"{k}: {v}" for k, v in c["discarded"].items()) or "none"),
            ("observations kept", f"{c['inlier_observations']} of {c['observations']} "
                                  f"({c['observations_over_max_reproj_error']} over the pixel bound)"),
            ("max error / min parallax / max reprojection error",
             f"{o['max_error_deg']}° / {o['min_parallax_deg']}° / {o['max_reproj_error']} px")]
    if result.colours:
        im = result.colours
        rows.append(("colour images", f"{im['found']} found, {im['missing']} missing, "
                                      f"{im['unreadable']} unreadable (those keep the input colours)"))
    rows.append(("total time", f"{sum(v for k, v in result.timing_s.items() if '.' not in k):.2f} s"))
    stat_rows = [("input angular error", rep["input"]["angular_error_deg"], "°"),
                 ("ours angular error (inliers)", rep["ours"]["angular_error_deg"], "°"),
                 ("input reprojection error", rep["input"]["reprojection_error_px"], "px"),
                 ("ours reprojection error (inliers)", rep["ours"]["reprojection_error_px"], "px"),
                 ("distance moved from the input point", rep["moved"], "(model units)")]
    mean_px = s.error
    depth = report.mean_depths(inp, np.nan_to_num(tr.points), tr.inlier)[kept]
    figs = [
        report.hist_svg([("input", result.input_angular * DEG), ("ours (inliers)", tr.errors[tr.inlier] * DEG)],
                        "Angular error", "degrees"),
        report.hist_svg([("input", result.input_reproj), ("ours (inliers)", result.reproj[tr.inlier])],
                        "Reprojection error", "pixels"),
        report.scatter_svg(result.parallax * DEG, mean_px, "Error against parallax",
                           "parallax of the winning pair (degrees)", "mean reprojection error (px)", logy=True),
        report.scatter_svg(depth, mean_px, "Error against depth", "mean distance from the cameras (model units)",
                           "mean reprojection error (px)", logy=True),
        report.hist_svg([("moved", np.linalg.norm(s.xyz - inp.xyz[kept], axis=1))],
                        "Distance moved from the input point", "model units"),
        report.hist_svg([("input", inp.track_lengths), ("ours (inliers)", s.track_lengths)],
                        "Track length", "observations", integer=True),
        report.bars_svg(c["discarded"], "Discarded tracks", "nothing discarded"),
    ]
    table = report.per_image_table(inp, tr.inlier, result.reproj, tr.errors)
    report.write_html(path, f"angtri retriangulate — {rep['method']}", rows, stat_rows, figs, [table],
                      run=rep["run"], view=view3d.cloud_view(s.xyz, s.rgb, s.error, s))


def main(*, model, output, overwrite=False, undistort=False, progress=None, cancelled=None,
         **options) -> Retriangulated:
    """Read the COLMAP model at `model`, retriangulate (`compute`'s
    options), and write the outputs into `output`, whole or not at all.
    undistort: also undistorted/ (`export.write_undistorted`; needs the
    `images` option, every image there)."""
    inputs = (model, options.get("images"))
    export.check_target(output, overwrite, inputs)
    if undistort and options.get("images") is None:
        raise colmap.ModelError("--undistort needs --images (the folder holding the model's images)")
    t0 = time.perf_counter()
    Stage(progress, cancelled, "reading model", 1)
    scene = colmap.read_model(model)
    if undistort:
        export.check_undistortable(scene)
        missing = _images.find(options["images"], scene.names)[1]
        if missing:
            raise colmap.ModelError(f"--undistort: {len(missing)} of the model's images are not under "
                                    f"{options['images']} ({missing[0]}, ...)")
    t_read = time.perf_counter() - t0
    result = compute(scene, progress=progress, cancelled=cancelled, **options)
    import dataclasses
    result = dataclasses.replace(result, timing_s={**result.timing_s, "read": t_read},
                                 options={**result.options, "model": str(model)})
    Stage(progress, cancelled, "writing outputs", 1)
    with export.atomic_dir(output, overwrite, inputs, cancelled) as tmp:
        result = write(result, tmp, cancelled=cancelled)
        if undistort:
            Stage(progress, cancelled, "undistorting images", 1)
            export.write_undistorted(tmp / "sparse", options["images"], tmp / export.UNDISTORTED)
    return result
