"""Files out: binary PLY point clouds with per-point fields, written atomically."""
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import open3d as o3d


def write_ply(path, xyz, rgb, **fields):
    """Binary little-endian PLY: x, y, z (float64), red, green, blue (uchar)
    and each extra field as one scalar property (float32, or int32 for
    integer arrays). Readable by Open3D, trimesh, MeshLab and CloudCompare."""
    if len(xyz) == 0:
        raise ValueError("no points to write: every track or match was discarded")
    pcd = o3d.t.geometry.PointCloud()
    pcd.point.positions = o3d.core.Tensor(np.ascontiguousarray(xyz, dtype=np.float64))
    pcd.point.colors = o3d.core.Tensor(np.ascontiguousarray(rgb, dtype=np.uint8))
    for name, values in fields.items():
        v = np.asarray(values)
        if np.issubdtype(v.dtype, np.integer):
            if v.size and (v.max() > np.iinfo(np.int32).max or v.min() < np.iinfo(np.int32).min):
                raise ValueError(f"PLY field {name} does not fit in int32")
            v = v.astype(np.int32)
        else:
            v = v.astype(np.float32)
        pcd.point[name] = o3d.core.Tensor(np.ascontiguousarray(v.reshape(-1, 1)))
    if not o3d.t.io.write_point_cloud(str(path), pcd, write_ascii=False):
        raise OSError(f"could not write {path}")


def check_target(target, overwrite=False):
    """Refuse, before any work, an output that `atomic_dir` would refuse."""
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise FileExistsError(f"{target}: exists and is not a folder")
    if target.is_dir() and any(target.iterdir()) and not overwrite:
        raise FileExistsError(f"{target}: not empty (use --overwrite to replace it)")


@contextmanager
def atomic_dir(target, overwrite=False):
    """Yield a fresh temporary folder beside `target`; on success it replaces
    `target` in one rename, on any error it is removed and `target` is left
    as it was. A non-empty `target` is refused unless `overwrite`."""
    target = Path(target)
    check_target(target, overwrite)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        yield tmp
        if target.exists():
            old = target.with_name(f".{target.name}.old-{os.getpid()}")
            target.rename(old)
            tmp.rename(target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
