"""nerfstudio's, instant-ngp's and NeRF-synthetic's transforms.json <-> `Scene` (posed images, no points).

The three are one format family (instant-ngp's colmap2nerf.py defined it,
nerfstudio extended it): the same frames, poses and pixel convention; they
differ in how the intrinsics are given (below), which one reader covers.
instant-ngp's `aabb_scale`, `scale` and `offset` only place its own
training volume and are ignored: points are in the json's world frame.

A transforms.json gives each frame's `file_path` (relative to the json's
folder) and `transform_matrix`, camera-to-world in OpenGL's convention (x
right, y up, z backwards); intrinsics fl_x, fl_y, cx, cy, w, h and the
distortion k1..k4, p1, p2 at the top level or per frame, and
`camera_model` OPENCV (default), OPENCV_FISHEYE, EQUIRECTANGULAR or
PINHOLE. nerfstudio's pixels follow COLMAP's convention (the centre of the
top-left pixel at (0.5, 0.5)), so intrinsics carry over as they are; a
pose becomes COLMAP's cam_from_world as R = (c2w_gl diag(1, -1, -1))^T,
t = -R C. Points triangulated from such a scene are in the json's world
frame, the one nerfstudio's `ply_file_path` expects.
"""
import json
import math
import os
import struct
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..scene import Camera, Scene, quaternion_from_rotation
from .colmap import ModelError, check_camera

TRANSFORMS = "transforms.json"
MODELS = ("OPENCV", "OPENCV_FISHEYE", "EQUIRECTANGULAR", "PINHOLE")
_INTRINSICS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2", "camera_model",
               "camera_angle_x", "camera_angle_y", "is_fisheye")
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])


def transforms_path(path):
    """The transforms.json at `path` (the file, whatever its name, or the
    folder holding one), or None where `path` is neither."""
    path = Path(path)
    if path.is_file():
        return path
    if path.is_dir() and (path / TRANSFORMS).is_file() and not any(
            (path / f"cameras.{e}").is_file() for e in ("bin", "txt")):
        return path / TRANSFORMS
    return None


def _number(d, key, where, default=None):
    v = d.get(key, default)
    if v is None:
        raise ModelError(f"{where}: lacks {key!r}")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise ModelError(f"{where}: {key} must be a finite number")
    return float(v)


def _camera(d, where, size):
    """(Camera, note) of the intrinsics in `d` for an image of `size` (w, h):
    scaled where the image is the json's size divided by a whole number.
    instant-ngp's and NeRF-synthetic's forms: no camera_model (OPENCV, or
    OPENCV_FISHEYE where `is_fisheye`), w and h absent (the image's size),
    the focal length as a field of view `camera_angle_x` (and `_y`) in
    radians where fl_x (fl_y) is absent: fl = w / 2 / tan(angle / 2)."""
    model = d.get("camera_model", "OPENCV_FISHEYE" if d.get("is_fisheye") is True else "OPENCV")
    if model not in MODELS:
        raise ModelError(f"{where}: camera_model {model!r} is not one of {', '.join(MODELS)}")
    iw, ih = size
    w, h = _number(d, "w", where, iw), _number(d, "h", where, ih)
    d = dict(d)
    for fl, angle, side in (("fl_x", "camera_angle_x", w), ("fl_y", "camera_angle_y", h)):
        if d.get(fl) is None and d.get(angle) is not None:
            a = _number(d, angle, where)
            if not 0 < a < math.pi:
                raise ModelError(f"{where}: {angle} must be a field of view in (0, pi) radians")
            d[fl] = side / 2 / math.tan(a / 2)
    if model != "EQUIRECTANGULAR" and d.get("fl_x") is None:
        raise ModelError(f"{where}: lacks 'fl_x' (or 'camera_angle_x')")
    note = None
    if (iw, ih) != (w, h):
        k = round(w / iw) if iw else 0
        if not (k >= 2 and abs(w / k - iw) < 1 and abs(h / k - ih) < 1):
            raise ModelError(f"{where}: the image is {iw}x{ih}, the json says {w:g}x{h:g} (nor a whole "
                             "fraction of it)")
        note = f"images are 1/{k} of transforms.json's {w:g}x{h:g}: intrinsics scaled to {iw}x{ih}"
    sx, sy = iw / w, ih / h
    if model == "EQUIRECTANGULAR":
        return Camera(0, "EQUIRECTANGULAR", iw, ih, np.array([float(iw), float(ih)])), note
    fx, fy = _number(d, "fl_x", where) * sx, _number(d, "fl_y", where, d.get("fl_x")) * sy
    cx, cy = _number(d, "cx", where, w / 2) * sx, _number(d, "cy", where, h / 2) * sy
    k1, k2, k3, k4, p1, p2 = (_number(d, k, where, 0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2"))
    if model == "OPENCV_FISHEYE":
        cam = Camera(0, "OPENCV_FISHEYE", iw, ih, np.array([fx, fy, cx, cy, k1, k2, k3, k4]))
    elif model == "PINHOLE" or not any((k1, k2, k3, k4, p1, p2)):
        cam = Camera(0, "PINHOLE", iw, ih, np.array([fx, fy, cx, cy]))
    elif k4:
        raise ModelError(f"{where}: OPENCV with k4 (a radial r^8 term) has no COLMAP camera model")
    elif k3:   # nerfstudio's 1 + k1 r^2 + k2 r^4 + k3 r^6: FULL_OPENCV's numerator
        cam = Camera(0, "FULL_OPENCV", iw, ih, np.array([fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]))
    else:
        cam = Camera(0, "OPENCV", iw, ih, np.array([fx, fy, cx, cy, k1, k2, p1, p2]))
    check_camera(cam, where)
    return cam, note


def _pose(m, where):
    """(R, t) cam_from_world of an OpenGL camera-to-world matrix."""
    m = np.asarray(m, dtype=np.float64) if isinstance(m, list) else None
    if m is None or m.shape not in ((4, 4), (3, 4)) or not np.isfinite(m).all():
        raise ModelError(f"{where}: transform_matrix must be 4x4 (or 3x4) finite numbers")
    Rw = m[:3, :3] @ _GL_TO_CV
    if np.abs(Rw.T @ Rw - np.eye(3)).max() > 1e-4 or np.linalg.det(Rw) <= 0:
        raise ModelError(f"{where}: transform_matrix's rotation is not a rotation (within 1e-4)")
    U, _, Vt = np.linalg.svd(Rw)   # printed to float32's digits: back onto SO(3)
    R = (U @ Vt).T
    return R, -R @ m[:3, 3]


def camera_to_world(R, t):
    """The OpenGL camera-to-world 4x4 matrix (transforms.json's
    transform_matrix) of the cam_from_world pose (R, t): `_pose`'s inverse."""
    m = np.eye(4)
    m[:3, :3] = R.T @ _GL_TO_CV
    m[:3, 3] = -R.T @ t
    return m


def image_size(path):
    """(width, height) of the image file at `path`: from a PNG's or JPEG's
    header where it is one (their documented layouts), else decoded by
    OpenCV."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(65536)
    except OSError:
        raise ModelError(f"{path}: no such image file" if not path.exists() else f"{path}: cannot be read") from None
    size = _png_size(head) or _jpeg_size(head)
    if size:
        return size
    from ..images import read_bgr
    img = read_bgr(path)
    if img is None:
        raise ModelError(f"{path}: not a readable image")
    return img.shape[1], img.shape[0]


def _png_size(b):
    if b[:8] == b"\x89PNG\r\n\x1a\n" and b[12:16] == b"IHDR":
        return struct.unpack(">II", b[16:24])
    return None


def _jpeg_size(b):
    """The first SOFn marker's size (n not 4, 8, 12: DHT, JPG, DAC), within
    the header bytes `b`."""
    if b[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 <= len(b):
        if b[i] != 0xFF:
            return None
        m = b[i + 1]
        if m == 0xFF:
            i += 1
            continue
        if 0xD0 <= m <= 0xD9 or m == 0x01:
            i += 2
            continue
        n = struct.unpack(">H", b[i + 2:i + 4])[0]
        if 0xC0 <= m <= 0xCF and m not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", b[i + 5:i + 9])
            return (w, h) if w and h else None
        i += 2 + n
    return None


class Transforms(NamedTuple):
    """A transforms.json read: the Scene (posed images, no points; each
    image named by its path relative to `root`), each image row's file,
    notes for the user (intrinsics scaled), the json as read, its path, and
    `root`: the deepest folder holding every image (`images/` for
    nerfstudio's layout), the one a COLMAP loader joins the names to."""
    scene: Scene
    paths: list
    notes: list
    source: dict
    path: Path
    root: Path


def read_transforms(path, images=None) -> Transforms:
    """The transforms.json at `path` (or the folder holding it). images: a
    folder holding the frames by file name (nerfstudio's downscaled copies,
    images_2/ ...) instead of `file_path` relative to the json."""
    json_path = transforms_path(path)
    if json_path is None:
        raise ModelError(f"{path}: no transforms.json")
    try:
        d = json.loads(json_path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise ModelError(f"{json_path}: cannot be read ({e.__class__.__name__})") from None
    except json.JSONDecodeError as e:
        raise ModelError(f"{json_path}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    frames = d.get("frames") if isinstance(d, dict) else None
    if not isinstance(frames, list) or not frames:
        raise ModelError(f"{json_path}: holds no frames")
    cams, cam_of, paths, R, t, notes = {}, [], [], [], [], []
    keys = {}
    for n, fr in enumerate(frames):
        where = f"{json_path}: frame {n}"
        if not isinstance(fr, dict) or not isinstance(fr.get("file_path"), str):
            raise ModelError(f"{where}: needs a file_path and a transform_matrix")
        p = json_path.parent / fr["file_path"]   # an absolute file_path stays as it is
        if images is not None:
            p = Path(images) / Path(fr["file_path"]).name
        paths.append(_with_suffix(Path(os.path.abspath(p))))
        intr = {k: fr.get(k, d.get(k)) for k in _INTRINSICS}
        cam, note = _camera({k: v for k, v in intr.items() if v is not None}, where, image_size(paths[-1]))
        if note and note not in notes:
            notes.append(note)
        key = (cam.model_name, cam.width, cam.height, tuple(cam.params))
        if key not in keys:
            keys[key] = len(keys) + 1
            cam.camera_id = keys[key]
            cams[keys[key]] = cam
        cam_of.append(keys[key])
        Ri, ti = _pose(fr.get("transform_matrix"), where)
        R.append(Ri)
        t.append(ti)
    root = Path(images) if images is not None else Path(os.path.commonpath([p.parent for p in paths]))
    names = [p.relative_to(root).as_posix() if images is None else p.name for p in paths]
    if len(set(names)) < len(names):
        raise ModelError(f"{json_path}: a file_path appears twice")
    n = len(frames)
    scene = Scene.from_poses(cams, np.arange(1, n + 1), names, cam_of, quaternion_from_rotation(np.array(R)),
                             np.array(t))
    return Transforms(scene, paths, notes, d, json_path, root)


def _with_suffix(p):
    """nerfstudio's blender-style file paths may lack the extension."""
    if p.suffix or p.is_file():
        return p
    for ext in (".png", ".jpg", ".jpeg", ".PNG", ".JPG"):
        if p.with_name(p.name + ext).is_file():
            return p.with_name(p.name + ext)
    return p


def write_transforms(tf: Transforms, path, *, ply_file_path=None):
    """A copy of the json `tf` at `path` for a dataset folder `path.parent`:
    every file_path made relative to that folder, `ply_file_path` set. A
    frame whose json file (full size) is missing points at the image read
    instead (a downscaled copy), with its intrinsics scaled to it."""
    folder = Path(os.path.realpath(Path(path).parent))
    d = json.loads(json.dumps(tf.source))
    for k, (fr, used) in enumerate(zip(d["frames"], tf.paths)):
        full = _with_suffix(tf.path.parent / fr["file_path"])
        target = full if full.is_file() else Path(used)
        fr["file_path"] = os.path.relpath(os.path.realpath(target), folder)
        if target != full:
            fr.update(_intrinsics(tf.scene.camera(k)))
        for key in ("mask_path", "depth_file_path"):   # nerfstudio's other per-frame files
            if isinstance(fr.get(key), str):
                fr[key] = os.path.relpath(os.path.realpath(tf.path.parent / fr[key]), folder)
    if ply_file_path is not None:
        d["ply_file_path"] = str(ply_file_path)
    tmp = Path(f"{path}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(d, indent=2) + "\n")
    os.replace(tmp, path)


def _intrinsics(cam):
    """nerfstudio's intrinsics fields of a camera that `_camera` made."""
    p = [float(v) for v in cam.params]
    d = {"w": cam.width, "h": cam.height}
    if cam.model_name == "EQUIRECTANGULAR":
        return d
    d.update(fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3])
    if cam.model_name == "OPENCV_FISHEYE":
        d.update(k1=p[4], k2=p[5], k3=p[6], k4=p[7])
    elif cam.model_name in ("OPENCV", "FULL_OPENCV"):
        d.update(k1=p[4], k2=p[5], p1=p[6], p2=p[7], k3=p[8] if len(p) > 8 else 0.0)
    return d
