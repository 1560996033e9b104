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
from .cameras import cam_rays, project
from .matching import FEATURES, detect, epipolar_match, pixel_angle
from .colmap import ModelError
from .triangulate import triangulate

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
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (w, h)):
        raise ModelError(f"{what}: width and height must be positive integers")
    cam = pycolmap.Camera.create_from_model_name(0, model, 1.0, w, h)
    n = len(cam.params)
    if not isinstance(d["params"], list) or len(d["params"]) != n:
        got = len(d["params"]) if isinstance(d["params"], list) else "no list"
        raise ModelError(f"{what}: {model} takes {n} params ({cam.params_info}), got {got}")
    cam.params = _number_list(d["params"], n, f"{what} params")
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
    rec = colmap.read_model(model_dir) if not isinstance(model_dir, pycolmap.Reconstruction) else model_dir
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
    import cv2
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such image file")
    try:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    except cv2.error:
        img = None
    if img is None:
        raise ModelError(f"{path}: not a readable image")
    h, w = img.shape[:2]
    if (w, h) != (cam.width, cam.height):
        raise ModelError(f"{path}: image is {w}x{h} but {what} is {cam.width}x{cam.height}")
    return img


# --- the command ------------------------------------------------------------

def run_pair(image0, image1, output, pose=None, model=None, method="l1", features="sift",
             max_error_deg=2.0, min_parallax_deg=1.5, epipolar_px=2.0, ratio=0.7,
             max_features=8192, overwrite=False, progress=None):
    """Match, triangulate and write points.ply, report.json and report.html
    into `output` (all or nothing). Exactly one of `pose` (POSE.json; points
    in camera 0's frame) and `model` (COLMAP model folder; points in its
    world frame). Returns the report dict."""
    step = progress or (lambda stage: None)
    timing = {}
    t_ = time.perf_counter()
    step("reading inputs")
    export.check_target(output, overwrite)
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
        if not np.linalg.norm(t) > 0:
            raise ModelError(f"{model}: the two images have the same centre")
        world = (R0, t0)
    img0 = read_image(image0, cam0, "camera0" if world is None else "its camera")
    img1 = read_image(image1, cam1, "camera1" if world is None else "its camera")
    timing["read"] = time.perf_counter() - t_

    t_ = time.perf_counter()
    step("detecting features")
    xy0, desc0, binary = detect(img0, features, max_features)
    xy1, desc1, _ = detect(img1, features, max_features)
    timing["features"] = time.perf_counter() - t_

    t_ = time.perf_counter()
    step("matching")
    f0, f1 = cam_rays(cam0, xy0), cam_rays(cam1, xy1)
    tol = epipolar_px * 0.5 * (pixel_angle(cam0) + pixel_angle(cam1))
    if len(xy0) and len(xy1):
        i0, i1, n_cand = epipolar_match(f0, f1, desc0, desc1, R, t, tol, ratio, binary)
    else:
        i0 = i1 = np.empty(0, np.int64)
        n_cand = np.zeros(len(xy0), np.int64)
    timing["match"] = time.perf_counter() - t_

    t_ = time.perf_counter()
    step("triangulating")
    rad = lambda d: None if d is None else math.radians(d)  # noqa: E731
    res = triangulate(f0[i0], f1[i1], R, t, method,
                      max_error=rad(max_error_deg), min_parallax=rad(min_parallax_deg))
    keep = res.valid
    x_cam0 = (res.points - t) @ R                       # R^T (x1 - t)
    if world is None:
        pts = x_cam0
    else:
        pts = (x_cam0 - world[1]) @ world[0]            # R0^T (x0 - t0)
    uv = np.clip(np.floor(xy0[i0]).astype(int), 0, [cam0.width - 1, cam0.height - 1])
    rgb = img0[uv[:, 1], uv[:, 0], ::-1] if len(uv) else np.empty((0, 3), np.uint8)
    x1 = res.points
    rep0 = np.linalg.norm(project(cam0, x_cam0) - xy0[i0], axis=1) if len(i0) else np.empty(0)
    rep1 = np.linalg.norm(project(cam1, x1) - xy1[i1], axis=1) if len(i1) else np.empty(0)
    timing["triangulate"] = time.perf_counter() - t_

    t_ = time.perf_counter()
    step("writing outputs")
    err_deg = np.degrees(res.errors)
    rep = {
        "method": method,
        "options": {"image0": str(image0), "image1": str(image1),
                    "pose": None if pose is None else str(pose),
                    "model": None if model is None else str(model), "features": features,
                    "max_features": max_features, "max_error_deg": max_error_deg,
                    "min_parallax_deg": min_parallax_deg, "epipolar_px": epipolar_px,
                    "epipolar_tol_deg": math.degrees(tol), "ratio": ratio},
        "frame": "camera0" if world is None else "world",
        "counts": {"keypoints": {"image0": int(len(xy0)), "image1": int(len(xy1))},
                   "epipolar_candidates_per_keypoint": report.stats(n_cand),
                   "candidate_matches": int(len(i0)), "kept": int(keep.sum()),
                   "discarded": report.discarded(res.status)},
        "angular_error_deg": report.stats(err_deg[keep].ravel()),
        "reprojection_error_px": report.stats(np.concatenate([rep0[keep], rep1[keep]])),
        "parallax_deg": report.stats(np.degrees(res.parallax[keep])),
        "timing_s": timing,
    }
    if not keep.any():
        raise ModelError(f"no point survived: {len(xy0)} / {len(xy1)} keypoints, {len(i0)} matches, "
                         f"{len(i0) - int(keep.sum())} discarded (wrong pose or camera? try a "
                         f"larger --epipolar-px)")
    with export.atomic_dir(output, overwrite) as tmp:
        export.write_ply(tmp / "points.ply", pts[keep], rgb[keep],
                         error=err_deg[keep].mean(1),
                         parallax=np.degrees(res.parallax[keep]),
                         u0=xy0[i0][keep, 0], v0=xy0[i0][keep, 1])
        timing["write"] = time.perf_counter() - t_
        report.write_json(tmp / "report.json", rep)
        c = rep["counts"]
        summary = [("method", method), ("images", f"{image0} · {image1}"),
                   ("features", f"{features}: {len(xy0)} / {len(xy1)} keypoints"),
                   ("matches", f"{c['candidate_matches']} (epipolar tolerance {math.degrees(tol):.3g}°)"),
                   ("kept", f"{c['kept']} ({100 * c['kept'] / max(c['candidate_matches'], 1):.1f}%)"),
                   ("discarded", ", ".join(f"{k}: {v}" for k, v in c["discarded"].items()) or "none"),
                   ("frame", rep["frame"])]
        stat_rows = [("angular error (kept)", rep["angular_error_deg"], "°"),
                     ("reprojection error (kept)", rep["reprojection_error_px"], "px"),
                     ("parallax (kept)", rep["parallax_deg"], "°")]
        plots = [("Angular error", "degrees", [("θ0", err_deg[keep, 0]), ("θ1", err_deg[keep, 1])]),
                 ("Reprojection error", "pixels", [("image 0", rep0[keep]), ("image 1", rep1[keep])]),
                 ("Parallax", "degrees", [("kept", np.degrees(res.parallax[keep]))]),
                 ("Discard reasons", None, c["discarded"] or {"none": 0})]
        report.write_html(tmp / "report.html", f"angtri pair — {method}", summary, stat_rows, plots,
                          extra_images=[_matches_png(img0, img1, xy0[i0][keep], xy1[i1][keep])])
    return rep


def _matches_png(img0, img1, p0, p1, width=1600, max_lines=400):
    """The pair side by side with kept matches drawn, base64 PNG."""
    import base64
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
    ok, buf = cv2.imencode(".png", canvas)
    return base64.b64encode(buf.tobytes()).decode()
