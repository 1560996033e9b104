"""COLMAP models (binary and text) <-> `Scene`, from COLMAP's documented layouts.

pycolmap reads a damaged binary model without complaint (zeros, garbage),
loops on some truncations, aborts the process on others, and names problems
in messages of its own internals. So every file is parsed here, in one pass,
and validated before use: each count and record against the file's length,
every id and index against the other files (tracks against the points2D
that name them), cameras (finite parameters, positive focal length and
size), poses (finite, non-zero quaternion, normalised as COLMAP normalises
them), rigs and frames (COLMAP >= 3.12) against the images they pose. A
refusal is one `ModelError` line naming the file and what is wrong.
pycolmap is the reference in the tests, and is imported here only for a
camera model the table below lacks.
"""
import os
import struct
from pathlib import Path

import numpy as np
from numba import njit, prange

from ..scene import INVALID_POINT3D, Camera, Scene, csr, rotation_from_quaternion

FILES = ("cameras", "images", "points3D")


class ModelError(ValueError):
    """A model that cannot be used; the message is one line for the user."""


def model_format(path) -> str:
    """'bin' or 'txt' for a COLMAP model folder, or ModelError saying why not."""
    path = Path(path)
    if not path.exists():
        raise ModelError(f"{path}: no such folder")
    if not path.is_dir():
        raise ModelError(f"{path}: is a file; give the folder that holds cameras, images and points3D")
    for ext in ("bin", "txt"):
        have = [(path / f"{f}.{ext}").is_file() for f in FILES]
        if all(have):
            empty = [f"{f}.{ext}" for f in FILES if ext == "bin" and (path / f"{f}.{ext}").stat().st_size == 0]
            if empty:
                raise ModelError(f"{path}: empty file {empty[0]}")
            return ext
        if any(have):
            missing = [f"{f}.{ext}" for f, h in zip(FILES, have) if not h]
            raise ModelError(f"{path}: incomplete COLMAP model, missing {', '.join(missing)}")
    subs = sorted(d.name for d in path.iterdir() if d.is_dir() and any(
        (d / f"cameras.{e}").is_file() for e in ("bin", "txt")))
    if subs:
        raise ModelError(f"{path}: not a COLMAP model itself; did you mean {path / subs[0]}?")
    raise ModelError(f"{path}: not a COLMAP model (no cameras/images/points3D .bin or .txt)")


# --- camera models ---------------------------------------------------------------------
# COLMAP's models (sensor/models.h): id -> (name, number of parameters,
# indices of those that must be positive). Written out so that reading a
# model never imports pycolmap; a model this table lacks (a newer COLMAP's)
# is looked up in pycolmap, and the tests check the table against it.
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3, [0]), 1: ("PINHOLE", 4, [0, 1]), 2: ("SIMPLE_RADIAL", 4, [0]),
    3: ("RADIAL", 5, [0]), 4: ("OPENCV", 8, [0, 1]), 5: ("OPENCV_FISHEYE", 8, [0, 1]),
    6: ("FULL_OPENCV", 12, [0, 1]), 7: ("FOV", 5, [0, 1]), 8: ("SIMPLE_RADIAL_FISHEYE", 4, [0]),
    9: ("RADIAL_FISHEYE", 5, [0]), 10: ("THIN_PRISM_FISHEYE", 12, [0, 1]),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16, [0, 1]), 12: ("SIMPLE_DIVISION", 4, [0]),
    13: ("DIVISION", 5, [0, 1]), 14: ("SIMPLE_FISHEYE", 3, [0]), 15: ("FISHEYE", 4, [0, 1]),
    16: ("EUCM", 6, [0, 1]), 17: ("EQUIRECTANGULAR", 2, [0, 1])}
MODEL_ID = {v[0]: k for k, v in CAMERA_MODELS.items()}


def pycolmap_camera_models():
    """COLMAP's camera models as pycolmap knows them, in CAMERA_MODELS' form."""
    import pycolmap
    out = {}
    for name, mid in pycolmap.CameraModelId.__members__.items():
        if name == "INVALID":
            continue
        cam = pycolmap.Camera.create_from_model_name(0, name, 1.0, 1, 1)
        names = [n.strip() for n in cam.params_info.split(",")]
        positive = [i for i, n in enumerate(names) if n in ("f", "fx", "fy", "w", "h")]
        out[int(mid)] = (name, len(names), positive)
    return out


def known_model(mid=None, name=None):
    """Whether a camera model (by id or by name) exists, the table above
    extended from pycolmap the first time it lacks one."""
    if mid in CAMERA_MODELS or name in MODEL_ID:
        return True
    CAMERA_MODELS.update(pycolmap_camera_models())
    MODEL_ID.update({v[0]: k for k, v in CAMERA_MODELS.items()})
    return mid in CAMERA_MODELS or name in MODEL_ID


def check_camera(cam: Camera, where):
    """ModelError unless the camera is usable: known model, the right number
    of finite parameters, positive focal length and size."""
    if not known_model(name=cam.model_name):
        raise ModelError(f"{where}: camera {cam.camera_id}: unknown camera model {cam.model_name!r}")
    _, n, positive = CAMERA_MODELS[MODEL_ID[cam.model_name]]
    if len(cam.params) != n:
        raise ModelError(f"{where}: camera {cam.camera_id}: {cam.model_name} takes {n} parameters, "
                         f"got {len(cam.params)}")
    if not (0 <= cam.camera_id < 2**32):
        raise ModelError(f"{where}: camera id {cam.camera_id} out of range")
    if not (0 < cam.width < 2**31 and 0 < cam.height < 2**31):
        raise ModelError(f"{where}: camera {cam.camera_id}: size {cam.width}x{cam.height} is not a "
                         "positive image size")
    if not np.isfinite(cam.params).all():
        raise ModelError(f"{where}: camera {cam.camera_id} ({cam.model_name}): a parameter is not finite")
    if not (cam.params[positive] > 0).all():
        raise ModelError(f"{where}: camera {cam.camera_id} ({cam.model_name}): its focal length must "
                         "be positive")


# --- low-level reading ---------------------------------------------------------------------

class _Reader:
    """Bounds-checked little-endian reads from one binary file."""

    def __init__(self, path: Path):
        self.path, self.buf, self.o = path, path.read_bytes(), 0

    def need(self, n, what):
        if n < 0 or self.o + n > len(self.buf):
            raise ModelError(f"{self.path}: truncated or corrupt ({what} runs past the end of the file)")

    def take(self, dtype, count=1, what="record"):
        dtype = np.dtype(dtype)
        self.need(dtype.itemsize * count, what)
        a = np.frombuffer(self.buf, dtype, count, self.o)
        self.o += dtype.itemsize * count
        return a

    def one(self, dtype, what="record"):
        return self.take(dtype, 1, what)[0]

    def count(self, record_size, what):
        n = int(self.one("<u8", f"the number of {what}"))
        if n * record_size > len(self.buf) - self.o:
            raise ModelError(f"{self.path}: corrupt: claims {n} {what}, more than the file can hold")
        return n

    def end(self):
        if self.o != len(self.buf):
            raise ModelError(f"{self.path}: corrupt: {len(self.buf) - self.o} bytes after the last record")


def _text(path, raw=None):
    raw = path.read_bytes() if raw is None else raw
    try:
        return raw.decode()
    except UnicodeDecodeError:
        raise ModelError(f"{path}: not a text file") from None


def _data_lines(lines):
    """(line number, stripped line) of the non-comment, non-blank lines."""
    for i, ln in enumerate(lines, 1):
        s = ln.strip()
        if s and not s.startswith("#"):
            yield i, s


def _num(tok, path, ln, kind=float):
    try:
        return kind(tok)
    except ValueError:
        raise ModelError(f"{path}: line {ln}: {tok!r} is not a number") from None


# --- cameras ---------------------------------------------------------------------------------

def _read_cameras(path: Path, fmt):
    cams = {}
    if fmt == "bin":
        r = _Reader(path)
        for _ in range(r.count(24, "cameras")):
            cid, mid = int(r.one("<u4", "a camera id")), int(r.one("<i4", "a camera model"))
            w, h = int(r.one("<u8", "a width")), int(r.one("<u8", "a height"))
            if not known_model(mid=mid):
                raise ModelError(f"{path}: camera {cid}: unknown camera model id {mid}")
            params = r.take("<f8", CAMERA_MODELS[mid][1], f"camera {cid}'s parameters").astype(np.float64)
            if cid in cams:
                raise ModelError(f"{path}: camera id {cid} appears twice")
            cams[cid] = Camera(cid, CAMERA_MODELS[mid][0], w, h, params)
            check_camera(cams[cid], path)
        r.end()
        return cams
    for ln, s in _data_lines(_text(path).splitlines()):
        tok = s.split()
        if len(tok) < 4:
            raise ModelError(f"{path}: line {ln}: a camera needs CAMERA_ID MODEL WIDTH HEIGHT PARAMS")
        cid = _num(tok[0], path, ln, int)
        if not known_model(name=tok[1]):
            raise ModelError(f"{path}: line {ln}: unknown camera model {tok[1]!r}")
        cam = Camera(cid, tok[1], _num(tok[2], path, ln, int), _num(tok[3], path, ln, int),
                     np.array([_num(t, path, ln) for t in tok[4:]], np.float64))
        if cid in cams:
            raise ModelError(f"{path}: camera id {cid} appears twice")
        check_camera(cam, f"{path}: line {ln}")
        cams[cid] = cam
    return cams


# --- images --------------------------------------------------------------------------------

def _read_images(path: Path, fmt):
    """{image_id: (q (4,), t (3,), camera_id, name, xy (n, 2), point3D_ids (n,) uint64)}."""
    imgs = {}
    if fmt == "bin":
        r = _Reader(path)
        for _ in range(r.count(73, "images")):
            iid = int(r.one("<u4", "an image id"))
            q, t = r.take("<f8", 4, "a pose").copy(), r.take("<f8", 3, "a pose").copy()
            cid = int(r.one("<u4", "a camera id"))
            end = r.buf.find(b"\0", r.o)
            if end < 0:
                raise ModelError(f"{path}: truncated or corrupt (image {iid}'s name has no end)")
            try:
                name = r.buf[r.o:end].decode()
            except UnicodeDecodeError:
                raise ModelError(f"{path}: corrupt (image {iid}'s name is not text)") from None
            r.o = end + 1
            n = r.count(24, f"points2D of image {iid}")
            p = r.take([("xy", "<f8", 2), ("id", "<u8")], n, f"image {iid}'s points2D")
            if iid in imgs:
                raise ModelError(f"{path}: image id {iid} appears twice")
            imgs[iid] = (q, t, cid, name, p["xy"], p["id"])
        r.end()
        return imgs
    lines = _text(path).splitlines()
    i = 0
    while i < len(lines):
        s = lines[i].strip()
        i += 1
        if not s or s.startswith("#"):
            continue
        ln, tok = i, s.split(maxsplit=9)
        if len(tok) < 10:
            raise ModelError(f"{path}: line {ln}: an image needs IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        iid = _num(tok[0], path, ln, int)
        qt = np.array([_num(v, path, ln) for v in tok[1:8]])
        cid = _num(tok[8], path, ln, int)
        text = lines[i] if i < len(lines) else ""
        i += 1
        xy, ids = _points2D_text(text) or _points2D_text_by_token(path, ln + 1, text)
        if iid in imgs:
            raise ModelError(f"{path}: image id {iid} appears twice")
        imgs[iid] = (qt[:4], qt[4:], cid, tok[9], xy, ids)
    return imgs


# --- text in one pass ------------------------------------------------------------------------
# `_scan_numbers` reads the numbers of points3D.txt (or of one POINTS2D line)
# in one pass over its bytes: integers exactly, floating-point tokens copied
# out for Python's own correctly rounded float(). Anything it does not expect
# (a sign, a non-ASCII byte, a line break other than \n or \r\n, a token
# that is not a number) sends the file to the token-by-token parse, which
# then names the line at fault or reads it as before.

@njit(cache=True)
def _scan_numbers(b, points2D):
    """(tokens per data line, the integer tokens, the other tokens joined by
    spaces, ok) of the text `b` (uint8): comment and blank lines skipped;
    integer columns are those of points3D.txt (POINT3D_ID, R, G, B and the
    track) or, with points2D (one line, no comments), every third
    (POINT3D_ID, -1 allowed)."""
    n = len(b)
    ntok = np.zeros(n // 2 + 1, np.int64)
    ints = np.empty(n // 2 + 1, np.int64)
    fbuf = np.empty(n + 1, np.uint8)
    L = K = F = 0
    t = 0
    start, comment = True, False
    i = 0
    fail = (np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.uint8), False)
    while i <= n:
        c = b[i] if i < n else 10
        if c >= 128 or c == 11 or c == 12 or 28 <= c <= 31 or (c == 13 and (i + 1 >= n or b[i + 1] != 10)):
            return fail
        if c == 10:
            if t:
                ntok[L] = t
                L += 1
            t, start, comment = 0, True, False
            i += 1
            continue
        if comment or c == 32 or c == 9 or c == 13:
            i += 1
            continue
        if start and c == 35 and not points2D:   # '#': a comment line
            comment = True
            i += 1
            continue
        start = False
        j = i
        while j < n and b[j] > 32 and b[j] < 128:
            j += 1
        if points2D:
            whole = t % 3 == 2
        else:
            whole = t == 0 or 4 <= t <= 6 or t >= 8
        if whole:
            neg = points2D and b[i] == 45   # '-'
            k = i + 1 if neg else i
            if k == j or j - k > 18:   # below 10^18: exact in int64
                return fail
            v = 0
            for m in range(k, j):
                d = np.int64(b[m]) - 48
                if d < 0 or d > 9:
                    return fail
                v = v * 10 + d
            ints[K] = -v if neg else v
            K += 1
        else:
            fbuf[F:F + j - i] = b[i:j]
            fbuf[F + j - i] = 32
            F += j - i + 1
        t += 1
        i = j
    return ntok[:L].copy(), ints[:K].copy(), fbuf[:F].copy(), True


def _floats(buf):
    """float() of each space-separated token of `buf` (uint8); None where one is
    not a number."""
    try:
        return np.array(buf.tobytes().split(), np.float64)
    except ValueError:
        return None


def _points2D_text(text):
    """(xy (n, 2), point3D ids (n,) uint64, -1 as 2^64-1) of a POINTS2D line;
    None where it is off (the parse by token below names it)."""
    n, ints, fl, ok = _scan_numbers(np.frombuffer(text.encode(), np.uint8), True)
    xy = _floats(fl) if ok and len(n) <= 1 and (not len(n) or n[0] % 3 == 0) else None
    if xy is None or len(xy) != 2 * len(ints):
        return None
    return xy.reshape(-1, 2), ints.astype(np.uint64)


def _points2D_text_by_token(path, ln, text):
    pts = text.split()
    if len(pts) % 3:
        raise ModelError(f"{path}: line {ln}: POINTS2D must be triples X Y POINT3D_ID")
    try:
        a = np.array(pts, dtype=np.float64).reshape(-1, 3)
        ids = [int(v) for v in pts[2::3]]
    except ValueError:
        raise ModelError(f"{path}: line {ln}: POINTS2D holds something not a number") from None
    if not all(-2**63 <= v < 2**64 for v in ids):
        raise ModelError(f"{path}: line {ln}: a POINT3D_ID out of range")
    return a[:, :2].copy(), np.array([v % 2**64 for v in ids], np.uint64)   # -1: 2^64 - 1


# --- points3D ----------------------------------------------------------------------------------

def _read_points3D(path: Path, fmt):
    """ids (T,) uint64, xyz (T, 3), rgb (T, 3) uint8, error (T,), ptr (T+1,),
    track elements (M, 2) uint32 (image_id, point2D_idx), in file order."""
    if fmt == "bin":
        buf = np.fromfile(path, np.uint8)
        head, length = _scan_points3D(buf)
        if len(length) == 1 and length[0] < 0:
            what = "bytes after the last record" if length[0] == -2 else "a record runs past the end"
            raise ModelError(f"{path}: truncated or corrupt ({what})")
        ptr = csr(length)
        T, M = len(head), int(ptr[-1])
        ids, xyz, rgb = np.empty(T, np.uint64), np.empty((T, 3)), np.empty((T, 3), np.uint8)
        err, el = np.empty(T), np.empty((M, 2), np.uint32)
        _gather_points3D(buf, head, length, ptr, ids, xyz, rgb, err, el)
        return ids, xyz, rgb, err, ptr, el
    raw = path.read_bytes()
    return _points3D_text(raw) or _points3D_text_by_line(path, _text(path, raw).splitlines())


def _points3D_text(raw):
    """points3D.txt's arrays from its bytes in one pass; None where any line is
    off (the line-by-line parse below then names it)."""
    n, ints, fl, ok = _scan_numbers(np.frombuffer(raw, np.uint8), False)
    if not ok or ((n < 8) | (n % 2 == 1)).any():
        return None
    f = _floats(fl)
    if f is None or len(f) != 4 * len(n):
        return None
    per = n - 4   # integers per line: id, r, g, b and the track
    first = np.cumsum(per) - per
    col = np.arange(len(ints)) - np.repeat(first, per)
    rgb, el = ints[first[:, None] + np.arange(1, 4)], ints[col >= 4]
    if (rgb > 255).any() or (el >= 2**32).any():
        return None
    f = f.reshape(-1, 4)
    return (ints[first].astype(np.uint64), f[:, :3].copy(), rgb.astype(np.uint8), f[:, 3].copy(),
            csr((n - 8) // 2), el.astype(np.uint32).reshape(-1, 2))


def _points3D_text_by_line(path, lines):
    ids, xyz, rgb, err, lens, els = [], [], [], [], [], []
    for ln, s in _data_lines(lines):
        tok = s.split()
        if len(tok) < 8 or (len(tok) - 8) % 2:
            raise ModelError(f"{path}: line {ln}: a point needs POINT3D_ID X Y Z R G B ERROR and "
                             "(IMAGE_ID, POINT2D_IDX) pairs")
        try:
            ids.append(int(tok[0]))
            xyz.append([float(v) for v in tok[1:4]])
            rgb.append([int(v) for v in tok[4:7]])
            err.append(float(tok[7]))
            e = [int(v) for v in tok[8:]]
        except ValueError:
            raise ModelError(f"{path}: line {ln}: holds something not a number") from None
        if not all(0 <= v < 2**32 for v in e) or not all(0 <= v <= 255 for v in rgb[-1]):
            raise ModelError(f"{path}: line {ln}: an id, index or colour out of range")
        lens.append(len(e) // 2)
        els.extend(e)
    if any(not 0 <= i < 2**64 for i in ids):
        raise ModelError(f"{path}: a point3D id out of range (COLMAP ids are unsigned 64-bit)")
    return (np.array(ids, np.uint64), np.array(xyz, np.float64).reshape(-1, 3),
            np.array(rgb, np.uint8).reshape(-1, 3), np.array(err, np.float64), csr(lens),
            np.array(els, np.uint32).reshape(-1, 2))


@njit(cache=True)
def _scan_points3D(buf):
    """Offsets and track lengths of the records of points3D.bin (u64 count,
    then per point: u64 id, 3 f64 xyz, 3 u8 rgb, f64 error, u64 track length,
    track length x (u32 image_id, u32 point2D_idx)); a negative length where
    the file is truncated or corrupt."""
    if len(buf) < 8:
        return np.empty(0, np.int64), np.full(1, -1, np.int64)
    n = buf[0:8].view(np.uint64)[0]
    if n > (len(buf) - 8) // 51:
        return np.empty(0, np.int64), np.full(1, -1, np.int64)
    head = np.empty(n, np.int64)
    length = np.empty(n, np.int64)
    o = 8
    for k in range(n):
        if o + 51 > len(buf):
            return head[:k], np.full(1, -1, np.int64)
        head[k] = o
        L = buf[o + 43:o + 51].view(np.uint64)[0]
        if L > (len(buf) - o - 51) // 8:
            return head[:k], np.full(1, -1, np.int64)
        length[k] = L
        o += 51 + 8 * np.int64(L)
    if o != len(buf):
        return head, np.full(1, -2, np.int64)
    return head, length


@njit(cache=True, parallel=True)
def _gather_points3D(buf, head, length, ptr, ids, xyz, rgb, err, elements):
    for k in prange(len(head)):
        o = head[k]
        ids[k] = buf[o:o + 8].view(np.uint64)[0]
        xyz[k] = buf[o + 8:o + 32].view(np.float64)
        rgb[k] = buf[o + 32:o + 35]
        err[k] = buf[o + 35:o + 43].view(np.float64)[0]
        e = buf[o + 51:o + 51 + 8 * length[k]].view(np.uint32)
        for j in range(length[k]):
            elements[ptr[k] + j, 0] = e[2 * j]
            elements[ptr[k] + j, 1] = e[2 * j + 1]


# --- rigs and frames (COLMAP >= 3.12) ----------------------------------------------------------
# rigs   {rig_id: (ref (type, id) or None, [(type, id, pose (7,) or None)])}
# frames {frame_id: (rig_id, pose (7,), [(type, sensor_id, data_id)])}
# poses are (qw, qx, qy, qz, tx, ty, tz): sensor_from_rig, rig_from_world.

SENSOR_TYPES = {-1: "INVALID", 0: "CAMERA", 1: "IMU"}
_SENSOR_ID = {v: k for k, v in SENSOR_TYPES.items()}
CAMERA_SENSOR = 0


def _read_rigs(path: Path, fmt):
    rigs = {}
    if fmt == "bin":
        r = _Reader(path)
        for _ in range(r.count(8, "rigs")):
            rid = int(r.one("<u4", "a rig id"))
            n = int(r.one("<u4", "a rig's sensor count"))
            ref, sensors = None, []
            if n > 0:
                ref = (int(r.one("<i4", "a reference sensor")), int(r.one("<u4", "a reference sensor")))
            for _ in range(max(n - 1, 0)):
                kind, sid = int(r.one("<i4", "a sensor")), int(r.one("<u4", "a sensor"))
                pose = r.take("<f8", 7, "a sensor pose").copy() if r.one("u1", "a sensor") else None
                sensors.append((kind, sid, pose))
            if rid in rigs:
                raise ModelError(f"{path}: rig id {rid} appears twice")
            rigs[rid] = (ref, sensors)
        r.end()
        return rigs
    for ln, s in _data_lines(_text(path).splitlines()):
        tok = s.split()
        try:
            rid, n = int(tok[0]), int(tok[1])
            k, ref, sensors = 2, None, []
            if n > 0:
                ref, k = (_SENSOR_ID[tok[2]], int(tok[3])), 4
            for _ in range(max(n - 1, 0)):
                kind, sid, has = _SENSOR_ID[tok[k]], int(tok[k + 1]), int(tok[k + 2])
                k += 3
                pose = None
                if has:
                    pose = np.array(tok[k:k + 7], np.float64)
                    if len(pose) != 7:
                        raise IndexError
                    k += 7
                sensors.append((kind, sid, pose))
            if k != len(tok) or n < 0:
                raise IndexError
        except (IndexError, KeyError, ValueError):
            raise ModelError(f"{path}: line {ln}: a rig needs RIG_ID NUM_SENSORS REF_SENSOR_TYPE "
                             "REF_SENSOR_ID and (SENSOR_TYPE SENSOR_ID HAS_POSE [pose]) per other sensor") from None
        if rid in rigs:
            raise ModelError(f"{path}: rig id {rid} appears twice")
        rigs[rid] = (ref, sensors)
    return rigs


def _read_frames(path: Path, fmt):
    frames = {}
    if fmt == "bin":
        r = _Reader(path)
        for _ in range(r.count(68, "frames")):
            fid, rid = (int(v) for v in r.take("<u4", 2, "a frame id"))
            pose = r.take("<f8", 7, "a frame pose").copy()
            n = int(r.one("<u4", "a frame's data count"))
            d = r.take([("type", "<i4"), ("sensor", "<u4"), ("id", "<u8")], n, "a frame's data ids")
            if fid in frames:
                raise ModelError(f"{path}: frame id {fid} appears twice")
            frames[fid] = (rid, pose, [(int(a), int(b), int(c)) for a, b, c in d.tolist()])
        r.end()
        return frames
    for ln, s in _data_lines(_text(path).splitlines()):
        tok = s.split()
        try:
            fid, rid = int(tok[0]), int(tok[1])
            pose = np.array(tok[2:9], np.float64)
            n = int(tok[9])
            data = [(_SENSOR_ID[tok[10 + 3 * j]], int(tok[11 + 3 * j]), int(tok[12 + 3 * j]))
                    for j in range(n)]
            if len(pose) != 7 or len(tok) != 10 + 3 * n:
                raise IndexError
        except (IndexError, KeyError, ValueError):
            raise ModelError(f"{path}: line {ln}: a frame needs FRAME_ID RIG_ID QW QX QY QZ TX TY TZ "
                             "NUM_DATA_IDS and (SENSOR_TYPE SENSOR_ID DATA_ID) per data id") from None
        if fid in frames:
            raise ModelError(f"{path}: frame id {fid} appears twice")
        frames[fid] = (rid, pose, data)
    return frames


def normalised(q):
    """Quaternions q (..., 4) scaled to unit length where they are not
    (within 1e-12 in the squared norm), as COLMAP reads a pose; in place."""
    qq = np.einsum("...i,...i->...", q, q)
    off = np.abs(qq - 1.0) > 1e-12
    if np.any(off):
        q[off] /= np.sqrt(qq[off])[..., None]
    return q


def _rigs_frames(path: Path, fmt, cams, image_ids, camera_ids, R, t):
    """(rigs, frames) of the model at `path`, checked against its cameras and
    images: every frame's rig exists, every image is the data of exactly one
    frame, through a sensor of that frame's rig that is its camera, and its
    pose in images.* is the frame's (COLMAP poses an image by its frame).
    (None, None) for a model of COLMAP before 3.12, which has neither file."""
    rp, fp = path / f"rigs.{fmt}", path / f"frames.{fmt}"
    if not rp.is_file() and not fp.is_file():
        return None, None
    if not rp.is_file() or not fp.is_file():
        have, lack = (rp, fp) if rp.is_file() else (fp, rp)
        raise ModelError(f"{path}: {have.name} without {lack.name} (a COLMAP 3.12 model has both, an "
                         "older one neither)")
    rigs, frames = _read_rigs(rp, fmt), _read_frames(fp, fmt)
    for rid, (ref, sensors) in rigs.items():
        for kind, sid, pose in ([(*ref, None)] if ref else []) + sensors:
            if kind == CAMERA_SENSOR and sid not in cams:
                raise ModelError(f"{rp}: rig {rid} names camera {sid}, which is not in cameras.{fmt}")
            if pose is not None and not (np.isfinite(pose).all() and pose[:4] @ pose[:4] > 1e-12):
                raise ModelError(f"{rp}: rig {rid}: the pose of sensor {sid} is not finite or its "
                                 "quaternion is zero")
            if pose is not None:
                normalised(pose[:4])
    row_of = {int(i): k for k, i in enumerate(image_ids)}
    frame_of = np.full(len(image_ids), -1, np.int64)
    for fid, (rid, pose, data) in frames.items():
        if rid not in rigs:
            raise ModelError(f"{fp}: frame {fid} names rig {rid}, which is not in {rp.name}")
        if not (np.isfinite(pose).all() and pose[:4] @ pose[:4] > 1e-12):
            raise ModelError(f"{fp}: frame {fid}: its pose is not finite or its quaternion is zero")
        normalised(pose[:4])
        ref, sensors = rigs[rid]
        sensor_pose = {(k, s): p for k, s, p in sensors}
        if ref is not None:
            sensor_pose[ref] = None
        Rf, tf = rotation_from_quaternion(pose[:4])[0], pose[4:]
        for kind, sid, did in data:
            if (kind, sid) not in sensor_pose:
                raise ModelError(f"{fp}: frame {fid} holds data of sensor {sid}, which its rig {rid} "
                                 "lacks")
            if kind != CAMERA_SENSOR:
                continue
            if did not in row_of:
                raise ModelError(f"{fp}: frame {fid} names image {did}, which is not in images.{fmt}")
            k = row_of[did]
            if camera_ids[k] != sid:
                raise ModelError(f"{fp}: frame {fid} gives image {did} camera {sid}, images.{fmt} "
                                 f"camera {camera_ids[k]}")
            if frame_of[k] >= 0:
                raise ModelError(f"{fp}: image {did} is in frames {frame_of[k]} and {fid}")
            frame_of[k] = fid
            sp = sensor_pose[(kind, sid)]
            Rc, tc = (Rf, tf) if sp is None else (
                rotation_from_quaternion(sp[:4])[0] @ Rf, rotation_from_quaternion(sp[:4])[0] @ tf + sp[4:])
            scale = 1.0 + np.abs(tc).max()
            if np.abs(Rc - R[k]).max() > 1e-6 or np.abs(tc - t[k]).max() > 1e-6 * scale:
                raise ModelError(f"{path / f'images.{fmt}'}: image {did}'s pose differs from its frame "
                                 f"{fid}'s in {fp.name} (COLMAP takes the frame's)")
    lost = np.flatnonzero(frame_of < 0)
    if len(lost):
        raise ModelError(f"{fp}: image {int(image_ids[lost[0]])} is in no frame"
                         + (f" ({len(lost)} images are not)" if len(lost) > 1 else ""))
    return rigs, frames


# --- the whole model ---------------------------------------------------------------------------

def _some(names, n=3):
    names = list(names)
    return ", ".join(map(str, names[:n])) + (f" and {len(names) - n} more" if len(names) > n else "")


def read_model(path, *, points=True) -> Scene:
    """The validated `Scene` of the COLMAP model at `path` (binary or text).

    points=False: cameras, poses and keypoints only; points3D is not read
    (`triangulate` makes its own)."""
    path = Path(path)
    fmt = model_format(path)
    cams = _read_cameras(path / f"cameras.{fmt}", fmt)
    imgs = _read_images(path / f"images.{fmt}", fmt)
    where = path / f"images.{fmt}"
    if not imgs:
        raise ModelError(f"{path}: the model has no images")
    ids = np.array(sorted(imgs), np.int64)
    if ids[0] < 0 or ids[-1] >= 2**32:
        raise ModelError(f"{where}: image id {int(ids[0] if ids[0] < 0 else ids[-1])} out of range "
                         "(COLMAP ids are unsigned 32-bit)")
    q = np.array([imgs[i][0] for i in ids], np.float64).reshape(-1, 4)
    t = np.array([imgs[i][1] for i in ids], np.float64).reshape(-1, 3)
    cids = np.array([imgs[i][2] for i in ids], np.int64)
    names = [imgs[i][3] for i in ids]
    qq = np.einsum("ij,ij->i", q, q)
    bad = ~(np.isfinite(q).all(1) & np.isfinite(t).all(1) & (qq > 1e-12))
    if bad.any():
        raise ModelError(f"{where}: image {_some(names[k] or ids[k] for k in np.flatnonzero(bad))}: the "
                         "pose is not finite or its quaternion is zero")
    normalised(q)
    no_cam = [names[k] or ids[k] for k in range(len(ids)) if cids[k] not in cams]
    if no_cam:
        raise ModelError(f"{where}: image {_some(no_cam)}: its camera is not in cameras.{fmt}")
    rigs, frames = _rigs_frames(path, fmt, cams, ids, cids, rotation_from_quaternion(q), t)
    scene = Scene.from_poses(cams, ids, names, cids, q, t, [imgs[i][4] for i in ids], rigs, frames)
    if not points:
        return scene
    back = np.concatenate([imgs[i][5] for i in ids] + [np.empty(0, np.uint64)]).astype(np.uint64)
    return _with_tracks(scene, path / f"points3D.{fmt}", _read_points3D(path / f"points3D.{fmt}", fmt),
                        back)


def _with_tracks(scene, where, points, back):
    """The scene with the points of points3D (sorted by id), each track
    element checked against the image it names and the point2D there,
    whose back-reference must be the point; no point2D may name a point
    whose track lacks it (one naming no existing point is read as naming
    none, as pycolmap reads it)."""
    pids, xyz, rgb, err, ptr, el = points
    order = np.argsort(pids, kind="stable")
    if len(pids) > 1 and (pids[order][1:] == pids[order][:-1]).any():
        k = np.flatnonzero(pids[order][1:] == pids[order][:-1])[0]
        raise ModelError(f"{where}: point3D id {int(pids[order][k])} appears twice")
    if len(order) and not (order == np.arange(len(order))).all():   # tracks into id order
        L = np.diff(ptr)[order]
        new_ptr = csr(L)
        el = el[np.repeat(ptr[:-1][order] - new_ptr[:-1], L) + np.arange(int(new_ptr[-1]))]
        pids, xyz, rgb, err, ptr = pids[order], xyz[order], rgb[order], err[order], new_ptr
    rows = np.empty(len(el), np.int64)
    n2d = np.diff(scene.kp_ptr)
    bad = _element_rows(el, scene.image_ids, n2d, rows)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        if bad[k] == 1:
            raise ModelError(f"{where}: a track names image {int(el[k, 0])}, which is not in "
                             f"images.{where.suffix[1:]}")
        raise ModelError(f"{where}: a track names point2D {int(el[k, 1])} of image {int(el[k, 0])}, "
                         f"which has only {int(n2d[rows[k]])}")
    kp = el[:, 1].astype(np.int64)
    flat = scene.kp_ptr[rows] + kp
    owner = np.repeat(pids, np.diff(ptr))
    wrong = np.flatnonzero(back[flat] != owner)
    images = where.with_name(f"images{where.suffix}")
    if len(wrong):
        k = int(wrong[0])
        named = int(back[flat[k]])
        raise ModelError(f"{images}: image {int(el[k, 0])} point2D {int(kp[k])} names point3D "
                         f"{'none' if named == int(INVALID_POINT3D) else named}, but point3D "
                         f"{int(owner[k])}'s track in {where.name} holds it")
    claims = np.bincount(flat, minlength=len(back))
    if (claims > 1).any():
        raise ModelError(f"{where}: a track holds one point2D twice")
    claimed = claims > 0
    extra = np.flatnonzero((back != INVALID_POINT3D) & ~claimed)
    if len(extra):   # a point2D naming a point: dangling (no such point, as pycolmap reads it) or refused
        at = np.minimum(np.searchsorted(pids, back[extra]), max(len(pids) - 1, 0))
        exists = np.flatnonzero(pids[at] == back[extra]) if len(pids) else []
        if len(exists):
            k = int(extra[exists[0]])
            row = int(np.searchsorted(scene.kp_ptr, k, side="right") - 1)
            raise ModelError(f"{images}: image {int(scene.image_ids[row])} point2D "
                             f"{k - int(scene.kp_ptr[row])} names point3D {int(back[k])}, whose track "
                             f"in {where.name} does not hold it")
    return scene.with_points(pids, xyz, rgb, err, ptr, rows, kp)


@njit(cache=True, parallel=True)
def _element_rows(el, iids, n2d, rows):
    """rows: each track element's image as a row of the sorted image ids
    (binary search); returns per element 0, 1 (image unknown) or 2
    (point2D index past the image's points2D)."""
    n = len(iids)
    bad = np.zeros(len(el), np.int8)
    for m in prange(len(el)):
        img = np.int64(el[m, 0])
        lo, hi = 0, n
        while lo < hi:
            mid = (lo + hi) >> 1
            if iids[mid] < img:
                lo = mid + 1
            else:
                hi = mid
        rows[m] = lo
        if lo >= n or iids[lo] != img:
            bad[m] = 1
            rows[m] = 0
        elif np.int64(el[m, 1]) >= n2d[lo]:
            bad[m] = 2
    return bad


# --- writing ----------------------------------------------------------------------------------
# COLMAP's binary layout from the scene's arrays in a few numpy/numba passes
# (pycolmap's per-object API costs ~1 us per point2D). Cameras and poses are
# written from the values read, so they stay bit-identical.

def _cameras_bin(cams):
    out = [np.uint64(len(cams)).tobytes()]
    for cid in sorted(cams):
        c = cams[cid]
        known_model(name=c.model_name)
        out.append(struct.pack("<IiQQ", cid, MODEL_ID[c.model_name], c.width, c.height)
                   + np.asarray(c.params, "<f8").tobytes())
    return b"".join(out)


def _pose_bytes(pose):
    return np.asarray(pose, "<f8").tobytes()


def _rigs_bin(rigs):
    out = [np.uint64(len(rigs)).tobytes()]
    for rid in sorted(rigs):
        ref, sensors = rigs[rid]
        out.append(struct.pack("<II", rid, len(sensors) + (ref is not None)))
        if ref is not None:
            out.append(struct.pack("<iI", *ref))
        for kind, sid, pose in sensors:
            out.append(struct.pack("<iIB", kind, sid, pose is not None) + (b"" if pose is None else _pose_bytes(pose)))
    return b"".join(out)


def _frames_bin(frames):
    out = [np.uint64(len(frames)).tobytes()]
    for fid in sorted(frames):
        rid, pose, data = frames[fid]
        out.append(struct.pack("<II", fid, rid) + _pose_bytes(pose) + struct.pack("<I", len(data))
                   + b"".join(struct.pack("<iIQ", *d) for d in data))
    return b"".join(out)


def trivial_rigs_frames(scene):
    """One rig per camera (id = camera id, the camera its reference sensor)
    and one frame per image (id = image id, the image's pose), as COLMAP
    makes them for a model that has none."""
    rigs = {int(c): ((CAMERA_SENSOR, int(c)), []) for c in scene.cameras}
    frames = {int(i): (int(c), np.concatenate([q, t]), [(CAMERA_SENSOR, int(c), int(i))])
              for i, c, q, t in zip(scene.image_ids, scene.camera_ids, scene.quats, scene.trans)}
    return rigs, frames


def _write_images_bin(path, scene):
    """images.bin, streamed image by image, the points2D's back-references
    from the scene's tracks."""
    back = scene.point3D_of_keypoints()
    rec = np.dtype([("xy", "<f8", 2), ("id", "<u8")])
    with open(path, "wb") as f:
        f.write(np.uint64(scene.num_images).tobytes())
        for k, iid in enumerate(scene.image_ids):
            a, b = scene.kp_ptr[k], scene.kp_ptr[k + 1]
            p = np.empty(b - a, rec)
            p["xy"], p["id"] = scene.kp_xy[a:b], back[a:b]
            f.write(struct.pack("<I", iid) + _pose_bytes(scene.quats[k]) + _pose_bytes(scene.trans[k])
                    + struct.pack("<I", scene.camera_ids[k]) + scene.names[k].encode() + b"\0"
                    + np.uint64(b - a).tobytes())
            f.write(p.data)


@njit(cache=True, nogil=True)
def _fill_points3D(buf, head, el, ptr):
    """Interleave the 51-byte point records `head` (T, 51) and their track
    elements `el` (8 bytes each, (M*8,)) into buf after its u64 count."""
    o = 8
    for k in range(len(head)):
        buf[o:o + 51] = head[k]
        o += 51
        n = 8 * (ptr[k + 1] - ptr[k])
        buf[o:o + n] = el[8 * ptr[k]:8 * ptr[k] + n]
        o += n


_POINT3D = np.dtype([("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("error", "<f8"),
                     ("length", "<u8")])   # packed: 51 bytes


def _points3D_bin(scene):
    head = np.empty(scene.num_points, _POINT3D)
    head["id"], head["xyz"], head["rgb"], head["error"] = scene.point_ids, scene.xyz, scene.rgb, scene.error
    head["length"] = scene.track_lengths
    el = np.empty((scene.num_observations, 2), "<u4")
    el[:, 0] = scene.image_ids[scene.track_image]
    el[:, 1] = scene.track_kp
    buf = np.empty(8 + 51 * scene.num_points + 8 * scene.num_observations, np.uint8)
    buf[:8] = np.frombuffer(np.uint64(scene.num_points).tobytes(), np.uint8)
    _fill_points3D(buf, head.view(np.uint8).reshape(-1, 51), el.view(np.uint8).reshape(-1), scene.track_ptr)
    return buf


def write_model(scene: Scene, folder):
    """Write `scene` as a binary COLMAP model (cameras, images, points3D,
    rigs and frames) into the existing folder `folder`. ValueError where a
    keypoint is in two tracks (a model COLMAP refuses)."""
    folder = Path(folder)
    if (np.bincount(scene.kp_ptr[scene.track_image] + scene.track_kp, minlength=len(scene.kp_xy)) > 1).any():
        raise ValueError("a keypoint is in two tracks: not a valid COLMAP model")
    (folder / "cameras.bin").write_bytes(_cameras_bin(scene.cameras))
    _write_images_bin(folder / "images.bin", scene)
    _points3D_bin(scene).tofile(folder / "points3D.bin")
    rigs, frames = (scene.rigs, scene.frames) if scene.rigs is not None else trivial_rigs_frames(scene)
    (folder / "rigs.bin").write_bytes(_rigs_bin(rigs))
    (folder / "frames.bin").write_bytes(_frames_bin(frames))


# --- pycolmap adapters ----------------------------------------------------------------------

def as_scene(model, *, points=True) -> Scene:
    """The `Scene` of `model`: a Scene (as it is), a `pycolmap.Reconstruction`
    (`from_reconstruction`) or the path of a COLMAP model folder
    (`read_model`; points=False skips its points3D). A TypeError naming
    these for anything else."""
    if isinstance(model, Scene):
        return model
    if isinstance(model, (str, os.PathLike)):
        return read_model(model, points=points)
    import pycolmap
    if isinstance(model, pycolmap.Reconstruction):
        return from_reconstruction(model)
    raise TypeError(f"expected an angtri Scene, a pycolmap.Reconstruction or the path of a COLMAP model "
                    f"folder, not {type(model).__module__}.{type(model).__qualname__}")


def from_reconstruction(rec) -> Scene:
    """The `Scene` of a `pycolmap.Reconstruction` (written by pycolmap's own
    binary writer, read back here: validated like any model)."""
    import tempfile
    with tempfile.TemporaryDirectory(prefix="angtri-") as tmp:
        rec.write_binary(tmp)
        return read_model(tmp)


def to_reconstruction(scene: Scene):
    """A `pycolmap.Reconstruction` of `scene` (by way of the binary writer)."""
    import tempfile
    import pycolmap
    with tempfile.TemporaryDirectory(prefix="angtri-") as tmp:
        write_model(scene, tmp)
        return pycolmap.Reconstruction(tmp)
