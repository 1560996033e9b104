"""Posed images from any format angtri reads -> one `Scene` and its image files.

    posed = read_posed("data/")          # detected by content
    posed.scene, posed.paths, posed.format, posed.notes

Formats, one reader module each (all to the same `Scene`):

    colmap       a COLMAP model folder (cameras, images; binary or text):
                 `io.colmap`, the images in a folder the caller names
    transforms   a transforms.json (nerfstudio, instant-ngp, NeRF-synthetic):
                 `io.nerfstudio`
    llff         poses_bounds.npy beside images/: `io.llff`
    neus         cameras_sphere.npz / cameras.npz (NeuS, IDR; DTU,
                 BlendedMVS): `io.neus`

A folder is taken by what it holds (cameras.bin/txt, transforms.json,
poses_bounds.npy, cameras_sphere.npz, cameras.npz, in that order); a file
by what is in it (JSON with frames, an (N, 17) array, an npz of world_mat_i),
not by its name.

Every Scene's image names are relative to one image folder (`image_root`):
the folder the model's sparse/ goes with, as COLMAP, nerfstudio's and
gsplat's colmap loaders and the reference 3DGS loader join them.
"""
import zipfile
from pathlib import Path
from typing import NamedTuple, Optional

from . import colmap, llff, nerfstudio, neus
from .colmap import ModelError

FORMATS = ("colmap", "transforms", "llff", "neus")


class Posed(NamedTuple):
    """Posed images read from a file or folder.

    scene          cameras and cam_from_world poses, no points; names
                   relative to `image_root`
    paths          one image file per image row, or None for a COLMAP model
                   (its images are found by name under the folder given)
    image_root     the folder the names are relative to (None: the folder
                   the caller gives for a COLMAP model)
    format         one of FORMATS
    notes          for the user (intrinsics scaled, fields ignored)
    transforms     the `io.nerfstudio.Transforms` of a transforms.json
                   (written back beside the outputs), else None
    normalisation  the `io.neus.Normalisation` of a NeuS/IDR capture with a
                   scale_mat, else None
    source         the file read
    """
    scene: object
    paths: Optional[list]
    image_root: Optional[Path]
    format: str
    notes: list
    transforms: object = None
    normalisation: object = None
    source: Optional[Path] = None


def detect(path):
    """(format, file) of the posed images at `path`, by content; a
    ModelError naming the path where it is none of FORMATS."""
    path = Path(path)
    if not path.exists():
        raise ModelError(f"{path}: no such file or folder")
    if path.is_dir():
        if any((path / f"{s}.{e}").is_file() for s in ("cameras", "images") for e in ("bin", "txt")):
            return "colmap", path
        for name, fmt in ((nerfstudio.TRANSFORMS, "transforms"), (llff.POSES, "llff"),
                          *((n, "neus") for n in neus.NAMES)):
            if (path / name).is_file():
                return fmt, path / name
        raise ModelError(f"{path}: holds no posed images angtri reads (a COLMAP model, transforms.json, "
                         f"{llff.POSES}, {' or '.join(neus.NAMES)})")
    with open(path, "rb") as f:
        head = f.read(8)
    if head.startswith(b"\x93NUMPY"):
        return "llff", path
    if head.startswith(b"PK") and zipfile.is_zipfile(path):
        return "neus", path
    if head.lstrip()[:1] in (b"{", b"["):
        return "transforms", path
    raise ModelError(f"{path}: not a transforms.json, a poses_bounds.npy nor a NeuS/IDR cameras npz "
                     "(for a COLMAP model give its folder)")


def read_posed(path, images=None) -> Posed:
    """The posed images at `path` (a file or folder of any of FORMATS, by
    content). images: the image folder; required for a COLMAP model, for
    the others it replaces the one the format names (a downscaled copy such
    as images_4/ scales the intrinsics to its size)."""
    fmt, file = detect(path)
    if fmt == "colmap":
        if images is None:
            raise ModelError(f"{path}: a COLMAP model needs --images (the folder holding its images)")
        return Posed(colmap.read_model(file, points=False), None, Path(images), fmt, [], source=file)
    if fmt == "transforms":
        tf = nerfstudio.read_transforms(file, images)
        return Posed(tf.scene, tf.paths, tf.root, fmt, list(tf.notes), transforms=tf, source=tf.path)
    if fmt == "llff":
        scene, files, notes = llff.read_llff(file, images)
        return Posed(scene, files, files[0].parent.absolute(), fmt, notes, source=file)
    scene, files, notes, norm = neus.read_neus(file, images)
    return Posed(scene, files, files[0].parent.absolute(), fmt, notes, normalisation=norm, source=file)
