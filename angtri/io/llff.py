"""LLFF's `poses_bounds.npy` -> `Scene` (posed images, no points).

The file is an (N, 17) float array, one row per image of the capture's
`images/` folder in sorted file-name order (the LLFF loader's order: files
ending .JPG, .jpg or .png). Each row is a 3x5 matrix, row by row, and two
scene bounds (near, far):

    [ r_down  r_right  r_back | c | hwf ]      (3 x 5)

columns 0-2 are the camera's axes in the world frame in the order [down,
right, back] (camera-to-world; LLFF's own order, which its loader then turns
into OpenGL's [right, up, back]), column 3 the camera centre, column 4
(height, width, focal) in pixels of the full-size images in `images/`.
LLFF has one focal length and puts the principal point at the image centre,
(w/2, h/2) in COLMAP's pixel convention (the convention of the COLMAP model
that LLFF's `imgs2poses` reads the poses and focal from). Downscaled copies
(`images_4/`, ...) take the focal length scaled to their size.

In COLMAP's terms: camera x (right) = r_right, y (down) = r_down, z
(forward) = -r_back, so cam_from_world R = [r_right, r_down, -r_back]^T,
t = -R c.
"""
from pathlib import Path

import numpy as np

from ..scene import Camera, Scene, quaternion_from_rotation
from .colmap import ModelError, check_camera

POSES = "poses_bounds.npy"
IMAGE_SUFFIXES = (".JPG", ".jpg", ".png")


def llff_path(path):
    """The poses_bounds.npy at `path` (the file, whatever its name, or the
    folder holding one), or None."""
    path = Path(path)
    if path.is_file():
        return path
    if path.is_dir() and (path / POSES).is_file():
        return path / POSES
    return None


def image_files(folder):
    """The capture's images in `folder`, in LLFF's order (sorted names)."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_file() and p.name.endswith(IMAGE_SUFFIXES))


def read_llff(path, images=None):
    """(Scene, [image path per row], [notes]) of the poses_bounds.npy at
    `path` (or the folder holding it). images: the folder of the images the
    rows describe (default `images/` beside the file); a downscaled copy
    (`images_4/`) scales the focal length to its size."""
    from .nerfstudio import image_size
    npy = llff_path(path)
    if npy is None:
        raise ModelError(f"{path}: no {POSES}")
    try:
        arr = np.load(npy, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ModelError(f"{npy}: not a numpy array file ({e.__class__.__name__})") from None
    if arr.ndim != 2 or arr.shape[1] != 17 or not len(arr):
        raise ModelError(f"{npy}: must be an (N, 17) array of poses and bounds, is {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ModelError(f"{npy}: holds a number that is not finite")
    folder = Path(images) if images is not None else npy.parent / "images"
    if not folder.is_dir():
        raise ModelError(f"{folder}: no such image folder (LLFF's images/ beside {npy.name})")
    files = image_files(folder)
    if len(files) != len(arr):
        raise ModelError(f"{npy}: {len(arr)} poses, but {folder} holds {len(files)} images "
                         f"(files ending {', '.join(IMAGE_SUFFIXES)})")
    m = arr[:, :15].reshape(-1, 3, 5)
    R_cam = np.stack([m[:, :, 1], m[:, :, 0], -m[:, :, 2]], axis=1)   # rows: right, down, forward in world
    R, t, notes, cams, cam_of = [], [], [], {}, []
    for k, (Rk, mk, f) in enumerate(zip(R_cam, m, files)):
        where = f"{npy}: row {k}"
        if np.abs(Rk @ Rk.T - np.eye(3)).max() > 1e-4 or np.linalg.det(Rk) <= 0:
            raise ModelError(f"{where}: its [down, right, back] columns are not a rotation (within 1e-4)")
        U, _, Vt = np.linalg.svd(Rk)
        Rk = U @ Vt
        R.append(Rk)
        t.append(-Rk @ mk[:, 3])
        h, w, focal = mk[:, 4]
        if not (h > 0 and w > 0 and focal > 0):
            raise ModelError(f"{where}: height, width and focal must be positive")
        iw, ih = image_size(f)
        s = iw / w
        if abs(w * s - iw) > 0.5 or abs(h * s - ih) > 1:
            raise ModelError(f"{where}: {f.name} is {iw}x{ih}, the poses say {w:g}x{h:g} (nor a scaled copy)")
        if (iw, ih) != (w, h):
            note = f"images are {iw}x{ih}, LLFF's hwf says {w:g}x{h:g}: focal scaled by {s:g}"
            if note not in notes:
                notes.append(note)
        cam = Camera(0, "SIMPLE_PINHOLE", iw, ih, np.array([focal * s, iw / 2, ih / 2]))
        check_camera(cam, where)
        key = (iw, ih, float(focal * s))
        if key not in cams:
            cam.camera_id = len(cams) + 1
            cams[key] = cam
        cam_of.append(cams[key].camera_id)
    scene = Scene.from_poses({c.camera_id: c for c in cams.values()}, np.arange(1, len(arr) + 1),
                             [f.name for f in files], cam_of, quaternion_from_rotation(np.array(R)), np.array(t))
    return scene, files, notes


def write_llff(scene: Scene, path, bounds=None):
    """A poses_bounds.npy at `path` for `scene` (SIMPLE_PINHOLE or PINHOLE
    cameras with fx == fy, the principal point at the centre; rows in the
    scene's order, which must be its images' sorted names); bounds (N, 2),
    default (1, 100). For fixtures and tests."""
    n = scene.num_images
    rows = np.empty((n, 17))
    for k in range(n):
        R, t = scene.pose(k)
        cam = scene.camera(k)
        c = -R.T @ t
        right, down, fwd = R
        mat = np.stack([down, right, -fwd, c, [cam.height, cam.width, cam.params[0]]], axis=1)
        rows[k, :15] = mat.reshape(-1)
    rows[:, 15:] = (1.0, 100.0) if bounds is None else bounds
    np.save(path, rows)
    return Path(path)
