"""`angtri pair`: two images with known cameras and relative pose, matched and triangulated.

    inputs = read_inputs("im0.png", "im1.png", pose="pose.json")
    result = compute(inputs, method="l1")           # a PairResult
    with export.atomic_dir("out") as tmp:
        write(result, tmp)                          # points.ply, report.json, report.html
or `main(image0=..., image1=..., pose=..., output=...)` for all of it.

POSE.json: {"camera0": {"model", "width", "height", "params"}, "camera1":
{...} (optional, default camera0), "R": 3x3, "t": 3} with x1 = R x0 + t;
points come out in camera 0's frame, in the units of t. With a COLMAP model
instead, cameras and poses come from it and points are in its world frame.
"""
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import export, features as _features, images as _images, matching, report
from ..cameras import project
from ..control import Stage, checkpoint
from ..io import colmap
from ..io.colmap import ModelError
from ..scene import Camera

DEG = 180.0 / math.pi


# --- inputs ------------------------------------------------------------------------------------

def _number_list(v, n, what):
    if not isinstance(v, list) or len(v) != n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise ModelError(f"{what} must be a list of {n} numbers")
    a = np.array(v, dtype=np.float64)
    if not np.isfinite(a).all():
        raise ModelError(f"{what} must be finite")
    return a


def camera_from_dict(d, what) -> Camera:
    """A Camera from {"model", "width", "height", "params"} (COLMAP's names,
    parameter order and pixel convention), checked."""
    if not isinstance(d, dict):
        raise ModelError(f"{what} must be an object with model, width, height and params")
    missing = [k for k in ("model", "width", "height", "params") if k not in d]
    if missing:
        raise ModelError(f"{what} lacks {', '.join(missing)}")
    model, w, h = d["model"], d["width"], d["height"]
    if not isinstance(model, str) or not colmap.known_model(name=model):
        raise ModelError(f"{what}: unknown camera model {model!r} (COLMAP models: "
                         f"{', '.join(v[0] for v in colmap.CAMERA_MODELS.values())})")
    if not all(isinstance(v, int) and not isinstance(v, bool) and 0 < v < 2**31 for v in (w, h)):
        raise ModelError(f"{what}: width and height must be positive integers (below 2^31)")
    n = colmap.CAMERA_MODELS[colmap.MODEL_ID[model]][1]
    if not isinstance(d["params"], list) or len(d["params"]) != n:
        got = len(d["params"]) if isinstance(d["params"], list) else "no list"
        raise ModelError(f"{what}: {model} takes {n} params, got {got}")
    cam = Camera(0, model, w, h, _number_list(d["params"], n, f"{what} params"))
    colmap.check_camera(cam, what)
    return cam


def load_pose(path):
    """(camera0, camera1, R, t) from a POSE.json (see the module docstring)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ModelError(f"{path}: no such pose file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ModelError(f"{path}: cannot read the pose file ({e.__class__.__name__})") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ModelError(f"{path}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    if not isinstance(d, dict):
        raise ModelError(f"{path}: must hold a JSON object with camera0, R and t")
    for k in ("camera0", "R", "t"):
        if k not in d:
            raise ModelError(f"{path}: lacks {k!r}")
    cam0 = camera_from_dict(d["camera0"], f"{path}: camera0")
    cam1 = camera_from_dict(d["camera1"], f"{path}: camera1") if "camera1" in d else cam0
    R = d["R"]
    if not isinstance(R, list) or len(R) != 3:
        raise ModelError(f"{path}: R must be 3 rows of 3 numbers")
    R = np.stack([_number_list(r, 3, f"{path}: each row of R") for r in R])
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > 1e-6 or abs(np.linalg.det(R) - 1) > 1e-6:
        raise ModelError(f"{path}: R is not a rotation (orthonormal with det +1, within 1e-6; "
                         f"|R^T R - I| = {err:.2g}, det = {np.linalg.det(R):.6g})")
    t = _number_list(d["t"], 3, f"{path}: t")
    if not np.linalg.norm(t) > 0:
        raise ModelError(f"{path}: t is zero: two views from one centre cannot triangulate")
    return cam0, cam1, R, t


@dataclass(frozen=True)
class PairInputs:
    """Two images and their geometry: cameras, x1 = R x0 + t, and camera
    0's cam_from_world (R0, t0) where they come from a model (None: points
    in camera 0's frame)."""
    cam0: Camera
    cam1: Camera
    R: np.ndarray
    t: np.ndarray
    img0: np.ndarray
    img1: np.ndarray
    names: tuple
    world: tuple = None


def read_inputs(image0, image1, *, pose=None, model=None) -> PairInputs:
    """The images, and the cameras and pose from exactly one of `pose`
    (POSE.json) and `model` (a COLMAP model holding both images by name)."""
    if (pose is None) == (model is None):
        raise ModelError("give exactly one of --pose POSE.json and --model MODEL_DIR")
    if pose is not None:
        cam0, cam1, R, t = load_pose(pose)
        world, what = None, ("camera0", "camera1")
    else:
        scene = colmap.read_model(model, points=False)
        rows = [_image_row(scene, model, name) for name in (image0, image1)]
        cam0, cam1 = scene.camera(rows[0]), scene.camera(rows[1])
        (R0, t0), (R1, t1) = scene.pose(rows[0]), scene.pose(rows[1])
        R, t = R1 @ R0.T, t1 - R1 @ R0.T @ t0
        c0, c1 = scene.centres[rows[0]], scene.centres[rows[1]]
        if not np.linalg.norm(c0 - c1) > 1e-6 * max(1.0, np.linalg.norm(c0), np.linalg.norm(c1)):
            raise ModelError(f"{model}: {Path(image0).name} and {Path(image1).name} have the same "
                             "camera centre (zero baseline): nothing can be triangulated")
        world, what = (np.array(R0), np.array(t0)), ("its camera", "its camera")
    img0 = _images.load(image0, cam0, what[0])
    img1 = _images.load(image1, cam1, what[1])
    return PairInputs(cam0, cam1, np.asarray(R, float), np.asarray(t, float), img0, img1,
                      (Path(image0).name, Path(image1).name), world)


def _image_row(scene, model, name):
    """The row of the image named `name` (the model's name, or its base name)."""
    base = Path(name).name
    hits = [k for k, n in enumerate(scene.names) if n == str(name) or Path(n).name == base]
    if not hits:
        raise ModelError(f"{model}: no image named {base}")
    if len(hits) > 1:
        raise ModelError(f"{model}: several images named {base}; give the model's own name")
    return hits[0]


# --- compute ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PairResult:
    """What `compute` found; no file paths, no HTML.

    inputs     the PairInputs
    features   (Features of image 0, of image 1)
    matches    the `matching.PairMatches` that survived every stage (K)
    points     (K, 3) in camera 0's frame, or the model's world frame
    rgb        (K, 3) uint8 colour from image 0
    reproj     (K, 2) reprojection error (px) in image 0 and image 1
    options    as given (angles in radians)
    warnings   lines about a pose that looks wrong
    timing_s   seconds per stage
    """
    inputs: PairInputs
    features: tuple
    matches: matching.PairMatches
    points: np.ndarray
    rgb: np.ndarray
    reproj: np.ndarray
    options: dict
    warnings: list
    timing_s: dict

    @property
    def frame(self):
        return "camera0" if self.inputs.world is None else "world"

    @property
    def per_point_error(self):
        """(K,) radians: θ0+θ1 for l1 (one ray moves), max(θ0, θ1) otherwise."""
        e = self.matches.result.errors
        return e.sum(1) if self.options["method"] == "l1" else e.max(1)


def compute(inputs: PairInputs, *, method="l1", features="sift", max_features=None,
            max_error=math.radians(2.0), min_parallax=math.radians(1.5), epipolar_px=2.0, ratio=None,
            matcher="verified", progress=None, cancelled=None) -> PairResult:
    """Detect features in both images, match them along the known epipolar
    geometry (`matching.match`), triangulate with `method` and the discard
    rules (angles in radians). ModelError when no point survives."""
    if features not in _features.FEATURES:
        raise ModelError(f"unknown features {features!r}; choose from {', '.join(_features.FEATURES)}")
    timing = {}
    stage = Stage(progress, cancelled, "detecting features", 2)
    t0 = time.perf_counter()
    f0 = _features.detect(inputs.img0, features, max_features)
    stage.step()
    f1 = _features.detect(inputs.img1, features, max_features)
    stage.step()
    timing["features"] = time.perf_counter() - t0
    Stage(progress, cancelled, "matching and verifying", 1)
    t0 = time.perf_counter()
    m = matching.match(f0, f1, inputs.cam0, inputs.cam1, inputs.R, inputs.t,
                       gray0=matching.gray(inputs.img0), gray1=matching.gray(inputs.img1), method=method,
                       max_error=max_error, min_parallax=min_parallax, epipolar_px=epipolar_px,
                       ratio=ratio, matcher=matcher)
    checkpoint(cancelled)
    x0 = m.points
    pts = x0 if inputs.world is None else (x0 - inputs.world[1]) @ inputs.world[0]   # R0^T (x0 - t0)
    xy0, xy1 = f0.xy[m.i0], f1.xy[m.i1]
    cam0, cam1 = inputs.cam0, inputs.cam1
    uv = np.clip(np.floor(xy0).astype(int), 0, [cam0.width - 1, cam0.height - 1])
    rgb = inputs.img0[uv[:, 1], uv[:, 0], ::-1] if len(uv) else np.empty((0, 3), np.uint8)
    reproj = np.column_stack([np.linalg.norm(project(cam0, x0) - xy0, axis=1),
                              np.linalg.norm(project(cam1, m.result.points) - xy1, axis=1)]) \
        if len(xy0) else np.empty((0, 2))
    timing["match"] = time.perf_counter() - t0
    if not len(m.i0):
        raise ModelError(f"no point survived: {len(f0)} / {len(f1)} keypoints, {m.stages['mutual']} "
                         "matches (wrong pose or camera? try a larger --epipolar-px)")
    options = dict(method=method, features=features, max_features=max_features, max_error=max_error,
                   min_parallax=min_parallax, epipolar_px=epipolar_px, ratio=ratio, matcher=matcher,
                   epipolar_tol_deg=math.degrees(m.tol), upsample=[f0.upsample, f1.upsample])
    return PairResult(inputs, (f0, f1), m, pts, rgb, reproj, options, _pose_warnings(m.stages, m.n_candidates),
                      timing)


def _pose_warnings(stages, n_cand):
    """With the right pose most mutual matches (found within the epipolar
    band of --epipolar-px) triangulate within 1 px (80-97% on the real
    pairs measured); a wrong pose or camera leaves far fewer."""
    out = []
    mutual, tri = stages["mutual"], stages["triangulated"]
    has = int((n_cand > 0).sum())
    if mutual >= 50 and tri < 0.5 * mutual:
        out.append(f"only {tri} of {mutual} mutual matches fit the pose and the discard rules: "
                   "is the pose (or the camera) right?")
    elif has and mutual < 0.01 * has:
        out.append(f"only {mutual} mutual matches among {has} keypoints with epipolar candidates: "
                   "is the pose (or the camera) right?")
    return out


# --- outputs ---------------------------------------------------------------------------------------

def write(result: PairResult, folder, *, cancelled=None):
    """points.ply, report.json and report.html into the existing folder
    `folder`. Returns the result with the write's and the report's timings
    added (a copy)."""
    import dataclasses
    folder = Path(folder)
    timing = dict(result.timing_s)   # the result given stays as it is
    result = dataclasses.replace(result, timing_s=timing)
    m, (f0, f1) = result.matches, result.features
    xy0, xy1 = f0.xy[m.i0], f1.xy[m.i1]
    t0 = time.perf_counter()
    export.write_ply(folder / "points.ply", result.points, result.rgb, error=result.per_point_error * DEG,
                     parallax=m.result.parallax * DEG, u0=xy0[:, 0], v0=xy0[:, 1], u1=xy1[:, 0], v1=xy1[:, 1])
    timing["write"] = time.perf_counter() - t0
    checkpoint(cancelled)
    t0 = time.perf_counter()
    rep = report_dict(result)
    _report_page(result, rep, folder / "report.html")
    timing["report"] = time.perf_counter() - t0
    report.write_json(folder / "report.json", rep)
    return result


def _removed(stages):
    names = [k for k in stages if k not in ("keypoints", "candidates")]
    return {b: stages[a] - stages[b] for a, b in zip(names, names[1:])}


def report_dict(result: PairResult):
    m, (f0, f1), o = result.matches, result.features, result.options
    opts = report.options_in_degrees(o)
    return {
        "method": o["method"],
        "run": report.run_info(opts),
        "options": opts,
        "frame": result.frame,
        "counts": {"keypoints": {"image0": len(f0), "image1": len(f1)},
                   "epipolar_candidates_per_keypoint": report.stats(m.n_candidates),
                   "candidate_matches": int(m.stages["mutual"]), "kept": len(m.i0),
                   "discarded": m.discarded, "stages": m.stages, "removed_by_stage": _removed(m.stages)},
        "angular_error_deg": report.stats(result.per_point_error, DEG),
        "angular_error_deg_definition": "per point: θ0+θ1 for l1 (one ray moves), max(θ0, θ1) otherwise",
        "reprojection_error_px": report.stats(result.reproj.max(1)),
        "parallax_deg": report.stats(m.result.parallax, DEG),
        "warnings": result.warnings,
        "timing_s": result.timing_s,
    }


def summary(result: PairResult):
    """The command line's lines about a result."""
    rep = report_dict(result)
    c = rep["counts"]
    lines = [f"method {rep['method']}: {c['keypoints']['image0']} / {c['keypoints']['image1']} keypoints, "
             f"{c['candidate_matches']} mutual matches, kept {c['kept']}",
             "matches by stage: " + " -> ".join(f"{k} {v}" for k, v in c["stages"].items() if k != "keypoints")]
    a, r = rep["angular_error_deg"], rep["reprojection_error_px"]
    if a["mean"] is not None:
        lines.append(f"error per point: angular mean {a['mean']:.4f}° median {a['median']:.4f}°;"
                     f" reprojection mean {r['mean']:.3f} px median {r['median']:.3f} px")
    return lines


def _report_page(result, rep, path):
    m, (f0, f1), inp = result.matches, result.features, result.inputs
    c, o = rep["counts"], result.options
    xy0, xy1 = f0.xy[m.i0], f1.xy[m.i1]
    err = m.result.errors * DEG
    rows = [("method", rep["method"]), ("images", f"{inp.names[0]} · {inp.names[1]}"),
            ("features", f"{o['features']}: {len(f0)} / {len(f1)} keypoints"
                         + (f" (SIFT on the images enlarged x{f0.upsample:.3g})" if f0.upsample != 1 else "")),
            ("matcher", f"{o['matcher']}, epipolar tolerance {o['epipolar_tol_deg']:.3g}°"),
            ("matches by stage", " → ".join(f"{k} {v}" for k, v in m.stages.items() if k != "keypoints")),
            ("kept", f"{c['kept']} ({100 * c['kept'] / max(c['candidate_matches'], 1):.1f}% of the mutual matches)"),
            ("frame", rep["frame"]),
            ("total time", f"{sum(result.timing_s.values()):.2f} s")] + [("warning", w) for w in result.warnings]
    stat_rows = [("angular error per point (kept)", rep["angular_error_deg"], "°"),
                 ("reprojection error, larger of the two images (kept)", rep["reprojection_error_px"], "px"),
                 ("parallax (kept)", rep["parallax_deg"], "°")]
    depth = np.linalg.norm(m.points, axis=1)
    par = m.result.parallax * DEG
    figs = [report.bars_svg(c["removed_by_stage"], "Matches removed by stage", "nothing removed"),
            report.hist_svg([("θ0", err[:, 0]), ("θ1", err[:, 1])], "Angular error", "degrees"),
            report.hist_svg([("image 0", result.reproj[:, 0]), ("image 1", result.reproj[:, 1])],
                            "Reprojection error", "pixels"),
            report.hist_svg([("kept", par)], "Parallax", "degrees"),
            report.scatter_svg(xy0[:, 0], -xy0[:, 1], "Depth of the points over image 0", "u (px)", "-v (px)",
                               depth, "depth"),
            report.scatter_svg(par, result.reproj.max(1), "Error against parallax", "parallax (degrees)",
                               "reprojection error (px)", logy=True)]
    jpeg = _matches_jpeg(inp.img0, inp.img1, xy0, xy1, *inp.names)
    report.write_html(path, f"angtri pair — {rep['method']}", rows, stat_rows, figs,
                      extra_images=[("matches", jpeg)], run=rep["run"])


def _matches_jpeg(img0, img1, p0, p1, name0, name1, width=1600, max_lines=300):
    """The pair side by side, labelled, with a subsample of the kept matches
    drawn; base64 JPEG."""
    import cv2
    h = max(img0.shape[0], img1.shape[0])
    canvas = np.zeros((h, img0.shape[1] + img1.shape[1], 3), np.uint8)
    canvas[:img0.shape[0], :img0.shape[1]] = img0
    canvas[:img1.shape[0], img0.shape[1]:] = img1
    s = min(1.0, width / canvas.shape[1])
    canvas = cv2.resize(canvas, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else canvas
    rng = np.random.default_rng(0)
    pick = rng.choice(len(p0), min(len(p0), max_lines), replace=False) if len(p0) else []
    for k in pick:
        color = tuple(int(c) for c in rng.integers(64, 256, 3))
        a = tuple(int(v) for v in (p0[k] - 0.5) * s)
        b = tuple(int(v) for v in ((p1[k] - 0.5) + (img0.shape[1], 0)) * s)
        cv2.line(canvas, a, b, color, 1, cv2.LINE_AA)
        cv2.circle(canvas, a, 2, color, -1)
        cv2.circle(canvas, b, 2, color, -1)
    for x, text in ((8, f"image 0: {name0}"), (int(img0.shape[1] * s) + 8, f"image 1: {name1}")):
        cv2.putText(canvas, text, (x, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(canvas, text, (x, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    if len(p0) > max_lines:
        cv2.putText(canvas, f"{max_lines} of {len(p0)} matches drawn", (8, canvas.shape[0] - 12),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
    return _images.jpeg_base64(canvas)


def main(*, image0, image1, output, pose=None, model=None, overwrite=False, progress=None, cancelled=None,
         **options) -> PairResult:
    """Read the pair, compute (`compute`'s options) and write the outputs
    into `output`, whole or not at all."""
    inputs = (image0, image1, pose, model)
    export.check_target(output, overwrite, inputs)
    Stage(progress, cancelled, "reading inputs", 1)
    t0 = time.perf_counter()
    pair = read_inputs(image0, image1, pose=pose, model=model)
    t_read = time.perf_counter() - t0
    result = compute(pair, progress=progress, cancelled=cancelled, **options)
    import dataclasses
    result = dataclasses.replace(result, timing_s={**result.timing_s, "read": t_read},
                                 options={**result.options, "image0": str(image0), "image1": str(image1),
                                          "pose": None if pose is None else str(pose),
                                          "model": None if model is None else str(model)})
    Stage(progress, cancelled, "writing outputs", 1)
    with export.atomic_dir(output, overwrite, inputs, cancelled) as tmp:
        result = write(result, tmp, cancelled=cancelled)
    return result
