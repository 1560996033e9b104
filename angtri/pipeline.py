"""`angtri retriangulate` as a library call: model folder in, output folder out."""
import math
import time
from pathlib import Path

import numpy as np

from . import colmap, export, report
from .cameras import reprojection_errors
from .tracks import retriangulate, track_errors



def run_retriangulate(model_dir, output, method="l1", max_error_deg=2.0, min_parallax_deg=1.5,
                      max_pairs=10, refine=True, images=None, overwrite=False, progress=None):
    """Read MODEL_DIR, retriangulate, write points.ply, sparse/, report.json
    and report.html into `output` (all or nothing). Returns the report dict.
    `progress(stage)` is called as each stage starts."""
    step = progress or (lambda stage: None)
    timing = {}
    t = time.perf_counter()
    step("reading model")
    export.check_target(output, overwrite)
    rec = colmap.read_model(model_dir)
    if images is not None and not Path(images).is_dir():
        raise colmap.ModelError(f"{images}: no such image folder")
    timing["read"] = time.perf_counter() - t

    t = time.perf_counter()
    step("triangulating")
    rad = lambda d: None if d is None else math.radians(d)  # noqa: E731
    res = retriangulate(rec, method, rad(max_error_deg), rad(min_parallax_deg), refine, max_pairs)
    timing["retriangulate"] = time.perf_counter() - t
    timing.update({f"retriangulate.{k}": v for k, v in res.tracks.timing_s.items()})
    obs, tr = res.observations, res.tracks

    t = time.perf_counter()
    step("measuring errors")
    original = obs.xyz
    ang_in = track_errors(original, obs)
    rep_in = reprojection_errors(rec, obs, original)
    rep_ours = reprojection_errors(rec, obs, np.nan_to_num(tr.points))
    row_track = obs.row_track
    kept_rows = tr.kept[row_track]
    n_in = np.bincount(row_track, tr.inlier, minlength=len(tr.kept))
    rep_mean = np.bincount(row_track, np.where(tr.inlier, rep_ours, 0.0), minlength=len(tr.kept))
    rep_mean = rep_mean / np.maximum(n_in, 1)
    timing["errors"] = time.perf_counter() - t

    t = time.perf_counter()
    step("writing outputs")
    kept = np.flatnonzero(tr.kept)
    colors = obs.rgb.copy()
    tracks = [list(zip(obs.image_ids[obs.ptr[k]:obs.ptr[k + 1]][tr.inlier[obs.ptr[k]:obs.ptr[k + 1]]],
                       obs.point2D_idx[obs.ptr[k]:obs.ptr[k + 1]][tr.inlier[obs.ptr[k]:obs.ptr[k + 1]]]))
              for k in kept]
    out_rec = colmap.with_points(rec, obs.point_ids[kept], tr.points[kept], colors[kept], tracks,
                                 rep_mean[kept])
    if images is not None:
        out_rec.extract_colors_for_all_images(str(images))
        colors[kept] = np.array([out_rec.points3D[int(p)].color for p in obs.point_ids[kept]])
    rep = {
        "method": method,
        "options": {"max_error_deg": max_error_deg, "min_parallax_deg": min_parallax_deg,
                    "max_pairs": max_pairs, "refine": refine, "model": str(model_dir),
                    "images": None if images is None else str(images)},
        "counts": {"tracks": int(len(tr.kept)), "kept": int(len(kept)),
                   "discarded": report.discarded(tr.reasons),
                   "observations": int(len(obs.xy)), "inlier_observations": int(tr.inlier.sum())},
        "input": {"angular_error_deg": report.stats(np.degrees(ang_in)),
                  "reprojection_error_px": report.stats(rep_in)},
        "ours": {"angular_error_deg": report.stats(np.degrees(tr.errors[tr.inlier])),
                 "reprojection_error_px": report.stats(rep_ours[tr.inlier])},
        "ours_all_observations_of_kept_tracks": {
            "angular_error_deg": report.stats(np.degrees(tr.errors[kept_rows])),
            "reprojection_error_px": report.stats(rep_ours[kept_rows])},
        "timing_s": timing,
    }
    with export.atomic_dir(output, overwrite) as tmp:
        export.write_ply(tmp / "points.ply", tr.points[kept], colors[kept],
                         error=np.degrees(res.mean_error), parallax=np.degrees(res.parallax),
                         n_inliers=res.n_inliers, point3D_id=res.point_ids)
        (tmp / "sparse").mkdir()
        out_rec.write_binary(str(tmp / "sparse"))
        timing["write"] = time.perf_counter() - t
        report.write_json(tmp / "report.json", rep)
        _html(tmp / "report.html", rep, ang_in, rep_in, tr, rep_ours, obs, n_in)
    return rep


def _html(path, rep, ang_in, rep_in, tr, rep_ours, obs, n_in):
    c = rep["counts"]
    summary = [("method", rep["method"]), ("model", rep["options"]["model"]),
               ("tracks", c["tracks"]), ("kept", f"{c['kept']} ({100 * c['kept'] / max(c['tracks'], 1):.1f}%)"),
               ("discarded", ", ".join(f"{k}: {v}" for k, v in c["discarded"].items()) or "none"),
               ("max error / min parallax", f"{rep['options']['max_error_deg']}° / {rep['options']['min_parallax_deg']}°"),
               ("total time", f"{sum(v for k, v in rep['timing_s'].items() if '.' not in k):.2f} s")]
    stat_rows = [("input angular error", rep["input"]["angular_error_deg"], "°"),
                 ("ours angular error (inliers)", rep["ours"]["angular_error_deg"], "°"),
                 ("input reprojection error", rep["input"]["reprojection_error_px"], "px"),
                 ("ours reprojection error (inliers)", rep["ours"]["reprojection_error_px"], "px")]
    plots = [("Angular error", "degrees", [("input", np.degrees(ang_in)), ("ours (inliers)", np.degrees(tr.errors[tr.inlier]))]),
             ("Reprojection error", "pixels", [("input", rep_in), ("ours (inliers)", rep_ours[tr.inlier])]),
             ("Parallax of the winning pair", "degrees", [("ours", np.degrees(tr.parallax[tr.kept]))]),
             ("Track length", "observations", [("input", obs.track_lengths),
                                                ("ours (inliers)", n_in[tr.kept])]),
             ("Discard reasons", None, c["discarded"] or {"none": 0})]
    report.write_html(path, f"angtri retriangulate — {rep['method']}", summary, stat_rows, plots)
