"""Files out: binary PLY point clouds, and output folders that appear whole.

Output folders are guarded so that nothing of a user's is ever deleted:
- a folder angtri wrote holds a marker, `.angtri-output`, listing what it
  wrote; `--overwrite` replaces only such a folder, and only while it holds
  nothing else;
- an output that is, contains or lies inside an input (model, images, pose
  file) is refused before any work;
- a symlinked output is written through the link (the link stays);
- new folders get the user's umask, like any other folder.
"""
import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .control import checkpoint

MARKER = ".angtri-output"


class OutputError(ValueError):
    """An output folder that cannot be used; one line for the user."""


# --- PLY ----------------------------------------------------------------------
# Written by hand from the documented format (binary_little_endian 1.0): a
# numpy structured array is one write, where Open3D costs a 1.4 s import.
# Open3D and trimesh read it back in the tests.

_PLY_TYPES = {np.dtype("<f8"): "double", np.dtype("<f4"): "float", np.dtype("u1"): "uchar",
              np.dtype("<i4"): "int", np.dtype("<u4"): "uint"}


def _ply_field(v):
    """(numpy dtype, values) of one extra per-point field: float32 for reals,
    int32 / uint32 for integers that fit, float64 (exact below 2^53) beyond."""
    v = np.asarray(v).reshape(-1)
    if not np.issubdtype(v.dtype, np.integer) and v.dtype != np.bool_:
        return np.dtype("<f4"), v
    if v.size == 0 or (v.min() >= -2**31 and v.max() < 2**31):
        return np.dtype("<i4"), v
    if v.min() >= 0 and v.max() < 2**32:
        return np.dtype("<u4"), v
    return np.dtype("<f8"), v


def write_ply(path, xyz, rgb, *, xyz_type="<f8", **fields):
    """Binary little-endian PLY: x, y, z (double; xyz_type "<f4": float),
    red, green, blue (uchar) and each extra field as one scalar property
    (see `_ply_field`; split 64-bit ids with `split_id` first to keep them
    exact). Readable by Open3D, trimesh, MeshLab and CloudCompare."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if len(xyz) == 0:
        raise ValueError("no points to write: every track or match was discarded")
    t = np.dtype(xyz_type)
    cols = [("x", t, xyz[:, 0]), ("y", t, xyz[:, 1]), ("z", t, xyz[:, 2])]
    rgb = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
    cols += [(c, np.dtype("u1"), rgb[:, i]) for i, c in enumerate(("red", "green", "blue"))]
    cols += [(name, *_ply_field(v)) for name, v in fields.items()]
    rec = np.empty(len(xyz), dtype=[(n, d) for n, d, _ in cols])
    for n, _, v in cols:
        rec[n] = v
    header = ["ply", "format binary_little_endian 1.0", "comment written by angtri",
              f"element vertex {len(xyz)}"]
    header += [f"property {_PLY_TYPES[d]} {n}" for n, d, _ in cols] + ["end_header", ""]
    with open(path, "wb") as f:
        f.write("\n".join(header).encode("ascii"))
        rec.tofile(f)


def split_id(ids):
    """{name: values} for a point3D_id column: one uint32 field when every id
    fits, else exact 32-bit halves point3D_id_hi / point3D_id_lo."""
    ids = np.asarray(ids, dtype=np.uint64)
    if ids.size == 0 or ids.max() < 2**32:
        return {"point3D_id": ids.astype(np.uint32)}
    return {"point3D_id_hi": (ids >> np.uint64(32)).astype(np.uint32),
            "point3D_id_lo": (ids & np.uint64(0xFFFFFFFF)).astype(np.uint32)}


# --- output folders -------------------------------------------------------------

def _real(p):
    return Path(os.path.realpath(os.path.abspath(os.fspath(p))))


def _written_by_angtri(folder: Path):
    """The names the marker of `folder` lists, or None when it has none."""
    try:
        names = json.loads((folder / MARKER).read_text())["wrote"]
        return set(names) if isinstance(names, list) else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def check_target(target, overwrite=False, inputs=()):
    """Refuse, before any work, an output that `atomic_dir` would refuse.

    inputs: paths the command reads (None entries ignored)."""
    target = Path(target)
    real = _real(target)
    for inp in inputs:
        if inp is None:
            continue
        r = _real(inp)
        if real == r:
            raise OutputError(f"{target}: is the input {inp}; write the output to another folder")
        if real in r.parents:
            raise OutputError(f"{target}: holds the input {inp}; write the output to another folder")
        if r in real.parents:
            raise OutputError(f"{target}: lies inside the input {inp}; write the output elsewhere")
    if real.exists() and not real.is_dir():
        raise OutputError(f"{target}: exists and is not a folder")
    if not real.is_dir():
        return
    try:
        entries = sorted(e.name for e in real.iterdir())
    except OSError as e:
        raise OutputError(f"{target}: cannot be read ({e.strerror})") from None
    if not entries:
        return
    if not overwrite:
        raise OutputError(f"{target}: not empty (use --overwrite to replace an earlier angtri output)")
    wrote = _written_by_angtri(real)
    if wrote is None:
        raise OutputError(f"{target}: not an angtri output folder (no {MARKER}); --overwrite "
                          "replaces only folders angtri wrote")
    foreign = [e for e in entries if e not in wrote and e != MARKER]
    if foreign:
        raise OutputError(f"{target}: holds {foreign[0]!r}, which angtri did not write; "
                          "move it away before --overwrite")


def _umask():
    """The process's umask, read where the system shows it (Linux's
    /proc/self/status), so that the process's own is never changed; else
    by os.umask, set and put back at once (its only documented way)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


UNDISTORTED = "undistorted"
NO_PINHOLE = ("EQUIRECTANGULAR",)   # a 360 image has no pinhole view of all it sees


def check_undistortable(scene):
    """An OutputError (one line) where a camera of `scene` has no pinhole
    undistortion (`write_undistorted`), before any work."""
    bad = sorted({c.model_name for c in scene.cameras.values()} & set(NO_PINHOLE))
    if bad:
        raise OutputError(f"--undistort: {bad[0]} cameras have no pinhole undistortion "
                          "(undistorted/ is for loaders that take pinhole cameras only)")


def write_undistorted(sparse, images, folder):
    """`folder` (new) with images/ and sparse/0/: the model at `sparse`
    undistorted to PINHOLE cameras by COLMAP's image undistorter
    (`pycolmap.undistort_images`; the points3D as they are, the images
    resampled), the layout the reference 3D Gaussian splatting loader and
    nerfstudio's and gsplat's colmap loaders read. images: the folder the
    model's image names are relative to. COLMAP's extra outputs (stereo/,
    its scripts) are left out. The model's cameras must have a pinhole
    undistortion (`check_undistortable`)."""
    import pycolmap
    folder = Path(folder)
    work = folder.with_name(folder.name + ".work")
    level = pycolmap.logging.minloglevel   # COLMAP's progress lines off while it runs (warnings stay)
    try:
        pycolmap.logging.minloglevel = max(level, int(pycolmap.logging.WARNING))
        pycolmap.undistort_images(str(work), str(sparse), str(images), output_type="COLMAP")
        folder.mkdir()
        (work / "images").rename(folder / "images")
        (folder / "sparse").mkdir()
        (work / "sparse").rename(folder / "sparse" / "0")
    finally:
        pycolmap.logging.minloglevel = level
        shutil.rmtree(work, ignore_errors=True)
    return folder


@contextmanager
def atomic_dir(target, overwrite=False, inputs=(), cancelled=None):
    """Yield a fresh temporary folder beside `target`; on success it becomes
    `target` (marked as angtri's) in one rename, on any error (or
    `cancelled()` true just before the rename: `control.Cancelled`) it is
    removed and `target` is left as it was. See the module docstring for
    what is refused."""
    check_target(target, overwrite, inputs)
    real = _real(target)
    try:
        real.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{real.name}.angtri-", dir=real.parent))
    except OSError as e:
        raise OutputError(f"{target}: cannot create the output folder ({e.strerror or e})") from None
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        yield tmp
        wrote = sorted(e.name for e in tmp.iterdir())
        (tmp / MARKER).write_text(json.dumps({"wrote": wrote}) + "\n")
        checkpoint(cancelled)
        check_target(target, overwrite, inputs)  # nothing changed meanwhile
        if real.is_dir() and any(real.iterdir()):
            old = Path(tempfile.mkdtemp(prefix=f".{real.name}.old-", dir=real.parent))
            real.rename(old / "x")
            tmp.rename(real)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, real)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
