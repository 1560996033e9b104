"""`angtri pair`: read an image pair with known cameras and relative pose
(POSE.json or a COLMAP model), match it (`matching`), triangulate, and
write points.ply, report.json and report.html.
"""
import json
import math
import time
from pathlib import Path

import numpy as np
import pycolmap

from . import colmap, export, report
from .cameras import project
from .matching import FEATURES, features as detect_features, match
from .colmap import ModelError

_MODELS = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]


# --- inputs -----------------------------------------------------------------

def _number_list(v, n, what):
    if not isinstance(v, list) or len(v) != n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise ModelError(f"{what} must be a list of {n} numbers")
    a = np.array(v, dtype=np.float64)
    if not np.isfinite(a).all():
        raise ModelError(f"{what} must be finite")
    return a


def camera_from_dict(d, what) -> pycolmap.Camera:
    """A pycolmap.Camera from {"model", "width", "height", "params"}."""
    if not isinstance(d, dict):
        raise ModelError(f"{what} must be an object with model, width, height and params")
    missing = [k for k in ("model", "width", "height", "params") if k not in d]
    if missing:
        raise ModelError(f"{what} lacks {', '.join(missing)}")
    model = d["model"]
    if not isinstance(model, str) or model not in _MODELS:
        raise ModelError(f"{what}: unknown camera model {model!r} (COLMAP models: {', '.join(_MODELS)})")
    w, h = d["width"], d["height"]
    if not all(isinstance(v, int) and not isinstance(v, bool) and 0 < v < 2**31 for v in (w, h)):
        raise ModelError(f"{what}: width and height must be positive integers (below 2^31)")
    cam = pycolmap.Camera.create_from_model_name(0, model, 1.0, w, h)
    n = len(cam.params)
    if not isinstance(d["params"], list) or len(d["params"]) != n:
        got = len(d["params"]) if isinstance(d["params"], list) else "no list"
        raise ModelError(f"{what}: {model} takes {n} params ({cam.params_info}), got {got}")
    params = _number_list(d["params"], n, f"{what} params")
    positive = colmap.CAMERA_MODELS[colmap._MODEL_ID[model]][2]
    if not (params[positive] > 0).all():
        raise ModelError(f"{what}: the focal length of {model} must be positive")
    cam.params = params
    return cam


def load_pose(path):
    """(camera0, camera1, R, t) from a POSE.json (see the README)."""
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


def poses_from_model(model_dir, name0, name1):
    """(camera0, camera1, (R0, t0), (R1, t1)) of two images of a COLMAP model
    found by file name (exact, or the base name)."""
    from .cameras import pose_arrays
    rec = colmap.read_model(model_dir, need_points=False) if not isinstance(model_dir, pycolmap.Reconstruction) else model_dir
    out = []
    for name in (name0, name1):
        base = Path(name).name
        hits = [im for im in rec.images.values() if im.name == str(name) or Path(im.name).name == base]
        if not hits:
            raise ModelError(f"{model_dir}: no image named {base}")
        if len(hits) > 1:
            raise ModelError(f"{model_dir}: several images named {base}; give the model's own name")
        im = hits[0]
        if not im.has_pose:
            raise ModelError(f"{model_dir}: image {base} is not registered")
        out.append((rec.cameras[im.camera_id], pose_arrays(im.cam_from_world())))
    return out[0][0], out[1][0], out[0][1], out[1][1]


def read_image(path, cam, what):
    """BGR uint8 image, checked against the camera's size."""
    from .imageio import read_bgr
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such image file")
    img = read_bgr(path)
    if img is None:
        raise ModelError(f"{path}: not a readable image")
    h, w = img.shape[:2]
    if (w, h) != (cam.width, cam.height):
        raise ModelError(f"{path}: image is {w}x{h} but {what} is {cam.width}x{cam.height}")
    return img


# --- the command ------------------------------------------------------------

def run_pair(image0, image1, output, pose=None, model=None, method="l1", features="sift",
             max_error_deg=2.0, min_parallax_deg=1.5, epipolar_px=2.0, ratio=None,
             max_features=None, overwrite=False, progress=None, matcher="verified"):
    """Match, triangulate and write points.ply, report.json and report.html
    into `output` (all or nothing). Exactly one of `pose` (POSE.json; points
    in camera 0's frame) and `model` (COLMAP model folder; points in its
    world frame). Returns the report dict."""
    step = progress or (lambda stage: None)
    timing = {}
    t_start = t_ = time.perf_counter()
    step("reading inputs")
    inputs = (image0, image1, pose, model)
    export.check_target(output, overwrite, inputs)
    if (pose is None) == (model is None):
        raise ModelError("give exactly one of --pose POSE.json and --model MODEL_DIR")
    if features not in FEATURES:
        raise ModelError(f"unknown features {features!r}; choose from {', '.join(FEATURES)}")
    if pose is not None:
        cam0, cam1, R, t = load_pose(pose)
        world = None
    else:
        cam0, cam1, (R0, t0), (R1, t1) = poses_from_model(model, image0, image1)
        R, t = R1 @ R0.T, t1 - R1 @ R0.T @ t0
        c0, c1 = -R0.T @ t0, -R1.T @ t1
        if not np.linalg.norm(c0 - c1) > 1e-6 * max(1.0, np.linalg.norm(c0), np.linalg.norm(c1)):
            raise ModelError(f"{model}: {Path(image0).name} and {Path(image1).name} have the same "
                             "camera centre (zero baseline): nothing can be triangulated")
        world = (R0, t0)
    img0 = read_image(image0, cam0, "camera0" if world is None else "its camera")
    img1 = read_image(image1, cam1, "camera1" if world is None else "its camera")
    timing["read"] = time.perf_counter() - t_

    t_ = time.perf_counter()
    step("detecting features")
    feat0 = detect_features(img0, features, max_features)
    feat1 = detect_features(img1, features, max_features)
    timing["features"] = time.perf_counter() - t_

    t_ = time.perf_counter()
    step("matching and verifying")
    rad = lambda d: None if d is None else math.radians(d)  # noqa: E731
    m = match(feat0, feat1, cam0, cam1, R, t, method, rad(max_error_deg), rad(min_parallax_deg),
              epipolar_px, ratio, matcher)
    res, i0, i1 = m.result, m.i0, m.i1
    x_cam0 = m.points
    pts = x_cam0 if world is None else (x_cam0 - world[1]) @ world[0]   # R0^T (x0 - t0)
    xy0, xy1 = feat0.xy[i0], feat1.xy[i1]
    uv = np.clip(np.floor(xy0).astype(int), 0, [cam0.width - 1, cam0.height - 1])
    rgb = img0[uv[:, 1], uv[:, 0], ::-1] if len(uv) else np.empty((0, 3), np.uint8)
    rep0 = np.linalg.norm(project(cam0, x_cam0) - xy0, axis=1) if len(i0) else np.empty(0)
    rep1 = np.linalg.norm(project(cam1, res.points) - xy1, axis=1) if len(i1) else np.empty(0)
    timing["match"] = time.perf_counter() - t_

    t_ = time.perf_counter()
    step("writing outputs")
    err_deg = np.degrees(res.errors)
    # per point: l1 moves one ray only, so its figure is the sum; else the larger angle
    per_point = err_deg.sum(1) if method == "l1" else err_deg.max(1)
    stages = m.stages
    options = {"image0": str(image0), "image1": str(image1),
               "pose": None if pose is None else str(pose),
               "model": None if model is None else str(model), "features": features,
               "matcher": matcher, "max_features": max_features, "max_error_deg": max_error_deg,
               "min_parallax_deg": min_parallax_deg, "epipolar_px": epipolar_px,
               "epipolar_tol_deg": math.degrees(m.tol), "ratio": ratio,
               "upsampled": [feat0.upsampled, feat1.upsampled]}
    rep = {
        "method": method,
        "run": report.run_info(options),
        "options": options,
        "frame": "camera0" if world is None else "world",
        "counts": {"keypoints": {"image0": int(len(feat0)), "image1": int(len(feat1))},
                   "epipolar_candidates_per_keypoint": report.stats(m.n_candidates),
                   "candidate_matches": int(stages["mutual"]), "kept": int(len(i0)),
                   "discarded": m.discarded,
                   "stages": stages,
                   "removed_by_stage": _removed(stages)},
        "angular_error_deg": report.stats(per_point),
        "angular_error_deg_definition": "per point: θ0+θ1 for l1 (one ray moves), max(θ0, θ1) otherwise",
        "reprojection_error_px": report.stats(np.fmax(rep0, rep1)),
        "parallax_deg": report.stats(np.degrees(res.parallax)),
        "timing_s": timing,
    }
    if not len(i0):
        raise ModelError(f"no point survived: {len(feat0)} / {len(feat1)} keypoints, "
                         f"{stages['mutual']} matches (wrong pose or camera? try a larger --epipolar-px)")
    rep["warnings"] = _pose_warnings(stages, m.n_candidates)
    with export.atomic_dir(output, overwrite, inputs) as tmp:
        export.write_ply(tmp / "points.ply", pts, rgb, error=per_point,
                         parallax=np.degrees(res.parallax), u0=xy0[:, 0], v0=xy0[:, 1],
                         u1=xy1[:, 0], v1=xy1[:, 1])
        timing["write"] = time.perf_counter() - t_
        t_ = time.perf_counter()
        c = rep["counts"]
        summary = [("method", method), ("images", f"{image0} · {image1}"),
                   ("features", f"{features}: {len(feat0)} / {len(feat1)} keypoints"
                                + (" (SIFT on the image upsampled x2)" if feat0.upsampled else "")),
                   ("matcher", f"{matcher}, epipolar tolerance {math.degrees(m.tol):.3g}°"),
                   ("matches by stage", " → ".join(f"{k} {v}" for k, v in stages.items()
                                                   if k != "keypoints")),
                   ("kept", f"{c['kept']} ({100 * c['kept'] / max(c['candidate_matches'], 1):.1f}% of the mutual matches)"),
                   ("frame", rep["frame"]),
                   ("total time", f"{time.perf_counter() - t_start:.2f} s")] + [("warning", w) for w in rep["warnings"]]
        stat_rows = [("angular error per point (kept)", rep["angular_error_deg"], "°"),
                     ("reprojection error, larger of the two images (kept)", rep["reprojection_error_px"], "px"),
                     ("parallax (kept)", rep["parallax_deg"], "°")]
        depth = np.linalg.norm(x_cam0, axis=1)
        figs = [report.bars_svg(c["removed_by_stage"], "Matches removed by stage", "nothing removed"),
                report.hist_svg([("θ0", err_deg[:, 0]), ("θ1", err_deg[:, 1])], "Angular error", "degrees"),
                report.hist_svg([("image 0", rep0), ("image 1", rep1)], "Reprojection error", "pixels"),
                report.hist_svg([("kept", np.degrees(res.parallax))], "Parallax", "degrees"),
                report.scatter_svg(xy0[:, 0], -xy0[:, 1], "Depth of the points over image 0",
                                   "u (px)", "-v (px)", depth, "depth"),
                report.scatter_svg(np.degrees(res.parallax), np.fmax(rep0, rep1), "Error against parallax",
                                   "parallax (degrees)", "reprojection error (px)", logy=True)]
        report.write_html(tmp / "report.html", f"angtri pair — {method}", summary, stat_rows, figs,
                          extra_images=[("matches", _matches_jpeg(img0, img1, xy0, xy1,
                                                                  Path(image0).name, Path(image1).name))],
                          run=rep["run"])
        timing["report"] = time.perf_counter() - t_
        timing["total"] = time.perf_counter() - t_start
        report.write_json(tmp / "report.json", rep)
    return rep


def _removed(stages):
    names = [k for k in stages if k not in ("keypoints", "candidates")]
    return {b: stages[a] - stages[b] for a, b in zip(names, names[1:])}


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


def _matches_jpeg(img0, img1, p0, p1, name0, name1, width=1600, max_lines=300):
    """The pair side by side, labelled, with a subsample of the kept matches
    drawn; base64 JPEG."""
    import cv2
    from .imageio import jpeg_base64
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
    return jpeg_base64(canvas)
