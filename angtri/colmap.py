"""Read, validate and write COLMAP models (through pycolmap)."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap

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
