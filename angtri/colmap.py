"""Read, validate and write COLMAP models (through pycolmap)."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
from numba import njit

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
            empty = [f"{f}.{ext}" for f in FILES if (path / f"{f}.{ext}").stat().st_size == 0]
            if empty:
                raise ModelError(f"{path}: empty file {empty[0]}")
            return ext
        if any(have):
            missing = [f"{f}.{ext}" for f, h in zip(FILES, have) if not h]
            raise ModelError(f"{path}: incomplete COLMAP model, missing {', '.join(missing)}")
    raise ModelError(f"{path}: not a COLMAP model (no cameras/images/points3D .bin or .txt)")


_PROBE = ("import zlib, sys, pycolmap\n"
          "r = pycolmap.Reconstruction()\n"
          "r.read(sys.argv[1])\n"
          "print(r.num_points3D())\n")


def _probe(path: Path, timeout: float):
    """Read the model once in a child process: pycolmap can loop forever on a
    truncated binary file or abort the process on other damage."""
    try:
        p = subprocess.run([sys.executable, "-c", _PROBE, str(path)], capture_output=True,
                           text=True, timeout=timeout, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    except subprocess.TimeoutExpired:
        raise ModelError(f"{path}: could not be read within {timeout:.0f} s (truncated or corrupt file?)") from None
    if p.returncode != 0:
        lines = [ln.strip() for ln in (p.stderr or "").splitlines() if ln.strip()]
        msg = next((ln for ln in reversed(lines) if "Error" in ln or "Check failed" in ln),
                   lines[-1] if lines else f"reader exited with code {p.returncode}")
        raise ModelError(f"{path}: corrupt COLMAP model ({msg[:200]})")


def read_model(path) -> pycolmap.Reconstruction:
    """A validated `pycolmap.Reconstruction` from a binary or text model folder."""
    path = Path(path)
    model_format(path)
    size = sum((path / f).stat().st_size for f in os.listdir(path) if (path / f).is_file())
    _probe(path, timeout=10.0 + size / 20e6)
    rec = pycolmap.Reconstruction()
    try:
        rec.read(str(path))
    except Exception as e:  # pycolmap raises plain RuntimeError/ValueError
        raise ModelError(f"{path}: {str(e).splitlines()[0][:200]}") from None
    if rec.num_points3D() == 0:
        raise ModelError(f"{path}: the model has no 3D points to retriangulate")
    if rec.num_reg_images() == 0:
        raise ModelError(f"{path}: the model has no registered images")
    return rec


def with_points(rec: pycolmap.Reconstruction, point_ids, xyz, colors, tracks, errors):
    """A copy of `rec` with its points3D replaced (ids kept).

    tracks: for each point, a list of (image_id, point2D_idx); errors: the
    per-point mean reprojection error in pixels stored in the model.
    """
    out = pycolmap.Reconstruction(rec)
    for pid in list(out.point3D_ids()):
        out.delete_point3D(pid)
    for pid, x, c, tr, e in zip(point_ids, xyz, colors, tracks, errors):
        p = pycolmap.Point3D()
        p.xyz = np.asarray(x, dtype=np.float64)
        p.color = np.asarray(c, dtype=np.uint8)
        p.track = pycolmap.Track([pycolmap.TrackElement(int(i), int(j)) for i, j in tr])
        p.error = float(e)
        out.add_point3D_with_id(int(pid), p)
    return out


# --- bulk arrays of a model -------------------------------------------------
# pycolmap exposes observations one Python object at a time (about 1 us per
# point2D), which dominates a million-observation model. Its own binary
# writer is fast, so `model_arrays` has pycolmap write the model to a
# temporary folder and reads the documented binary layout back as arrays.

_I32, _U64, _F64 = np.dtype("<i4"), np.dtype("<u8"), np.dtype("<f8")
_POINT2D = np.dtype([("xy", "<f8", 2), ("point3D_id", "<i8")])


@njit(cache=True)
def _scan_points3D(buf):
    """Offsets of each record of points3D.bin (u64 count, then per point:
    u64 id, 3 f64 xyz, 3 u8 rgb, f64 error, u64 track length, and
    track length x (u32 image_id, u32 point2D_idx))."""
    n = buf[0:8].view(np.uint64)[0]
    head = np.empty(n, np.int64)
    length = np.empty(n, np.int64)
    o = 8
    for k in range(n):
        head[k] = o
        L = buf[o + 43:o + 51].view(np.int64)[0]
        length[k] = L
        o += 51 + 8 * L
    return head, length


@njit(cache=True)
def _gather_points3D(buf, head, length, ptr, ids, xyz, rgb, elements):
    for k in range(len(head)):
        o = head[k]
        ids[k] = buf[o:o + 8].view(np.int64)[0]
        xyz[k] = buf[o + 8:o + 32].view(np.float64)
        rgb[k] = buf[o + 32:o + 35]
        e = buf[o + 51:o + 51 + 8 * length[k]].view(np.uint32)
        for j in range(length[k]):
            elements[ptr[k] + j, 0] = e[2 * j]
            elements[ptr[k] + j, 1] = e[2 * j + 1]


def model_arrays(rec: pycolmap.Reconstruction) -> dict:
    """The tracks and keypoints of `rec` as arrays, points sorted by id:
    point_ids (T,), xyz (T, 3), rgb (T, 3) uint8, ptr (T+1,) CSR offsets,
    image_ids, point2D_idx (M,) and xy (M, 2) of each track element."""
    import tempfile
    with tempfile.TemporaryDirectory(prefix="angtri-") as tmp:
        rec.write_binary(tmp)
        pts = np.fromfile(os.path.join(tmp, "points3D.bin"), np.uint8)
        imgs = open(os.path.join(tmp, "images.bin"), "rb").read()
    head, length = _scan_points3D(pts)
    order = np.argsort(pts[head[:, None] + np.arange(8)].copy().view(np.int64).ravel(), kind="stable")
    head, length = head[order], length[order]
    ptr = np.concatenate([[0], np.cumsum(length)]).astype(np.int64)
    T, M = len(head), int(ptr[-1])
    ids, xyz, rgb = np.empty(T, np.int64), np.empty((T, 3)), np.empty((T, 3), np.uint8)
    el = np.empty((M, 2), np.uint32)
    _gather_points3D(pts, head, length, ptr, ids, xyz, rgb, el)

    # images.bin: u64 count; per image: i32 id, 4 f64 qvec, 3 f64 tvec,
    # i32 camera id, NUL-terminated name, u64 n, n x (f64 x, f64 y, i64 id).
    keypoints, start, total, o = [], {}, 0, 8
    for _ in range(int(np.frombuffer(imgs, _U64, 1)[0])):
        image_id = int(np.frombuffer(imgs, _I32, 1, o)[0])
        o = imgs.index(b"\0", o + 64) + 1
        n = int(np.frombuffer(imgs, _U64, 1, o)[0])
        start[image_id], total = total, total + n
        keypoints.append(np.frombuffer(imgs, _POINT2D, n, o + 8)["xy"])
        o += 8 + n * _POINT2D.itemsize
    image_ids = el[:, 0].astype(np.int64)
    p2d = el[:, 1].astype(np.int64)
    first = np.zeros(max(start, default=0) + 1, np.int64)
    first[list(start)] = list(start.values())
    xy = np.concatenate(keypoints + [np.empty((0, 2))])[first[image_ids] + p2d]
    return dict(point_ids=ids, xyz=xyz, rgb=rgb, ptr=ptr, image_ids=image_ids,
                point2D_idx=p2d, xy=xy)


def group(keys):
    """(key, rows) for each distinct key of an integer array, in key order."""
    if len(keys) and keys.min() == keys.max():
        return [(int(keys[0]), np.arange(len(keys)))]
    order = np.argsort(keys, kind="stable")
    uniq, start = np.unique(keys[order], return_index=True)
    bounds = np.append(start, len(keys))
    return [(int(k), order[bounds[i]:bounds[i + 1]]) for i, k in enumerate(uniq)]
