"""NeuS / IDR camera files (`cameras_sphere.npz`, `cameras.npz`) -> `Scene`.

The npz holds, for each image i (the capture's `image/` folder in sorted
file-name order, as NeuS and IDR list it), `world_mat_i`: the 4x4 (or 3x4)
projection P = K [R | t] from the world frame to pixels, up to scale, and
usually `scale_mat_i`: the 4x4 similarity that maps the unit sphere around
the object into the world frame (NeuS and IDR train on P @ scale_mat). K,
R and t come from P by an RQ decomposition (K upper triangular with a
positive diagonal, R a rotation). NeuS and IDR cast the ray of pixel
(x, y) through K^-1 [x, y, 1] with x, y the pixel's integer column and row
(the top-left pixel's centre at (0, 0)), so COLMAP's principal point is
K's plus 0.5. A K with skew has no COLMAP camera model: a skew of under
0.01 px across the image is dropped (DTU's decompositions carry ~1e-3),
a larger one refused.

Points triangulated from such a scene are in the world frame;
`Normalisation` maps them into the unit-sphere frame of `scale_mat`.
"""
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..scene import Camera, Scene, quaternion_from_rotation
from .colmap import ModelError, check_camera

NAMES = ("cameras_sphere.npz", "cameras.npz")
IMAGE_FOLDERS = ("image", "images", "rgb")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


def neus_path(path):
    """The NeuS/IDR cameras npz at `path` (the file, or the folder holding
    cameras_sphere.npz or cameras.npz; the file whatever its name), or None."""
    path = Path(path)
    if path.is_file():
        return path
    if path.is_dir():
        for n in NAMES:
            if (path / n).is_file():
                return path / n
    return None


def decompose(P):
    """(K (3, 3) with K[2, 2] = 1 and a positive diagonal, R (3, 3) a
    rotation, t (3,)) with P ~ K [R | t], P (3, 4) a finite projection
    matrix of a camera in front of which the points it sees lie."""
    from scipy.linalg import rq
    P = np.asarray(P, np.float64)[:3, :4]
    if np.linalg.det(P[:, :3]) < 0:   # the projective scale's sign: points in front have depth > 0
        P = -P
    K, R = rq(P[:, :3])
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R
    t = np.linalg.solve(K, P[:, 3])
    return K / K[2, 2], R, t


class Normalisation(NamedTuple):
    """The scale_mat of a NeuS/IDR capture: world = S @ normalised."""
    scale_mat: np.ndarray

    def to_normalised(self, X):
        """(N, 3) world points in the unit-sphere frame."""
        S = self.scale_mat
        return (np.asarray(X, np.float64) - S[:3, 3]) @ np.linalg.inv(S[:3, :3]).T


def read_neus(path, images=None):
    """(Scene, [image path per row], [notes], Normalisation or None) of the
    cameras npz at `path` (or the folder holding it). images: the folder of
    the images (default the first of image/, images/, rgb/ beside it)."""
    from .nerfstudio import image_size
    npz = neus_path(path)
    if npz is None:
        raise ModelError(f"{path}: no {' or '.join(NAMES)}")
    try:
        with np.load(npz, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ModelError(f"{npz}: not a numpy npz file ({e.__class__.__name__})") from None
    idx = sorted(int(k[10:]) for k in arrays if k.startswith("world_mat_") and k[10:].isdigit())
    if not idx:
        raise ModelError(f"{npz}: holds no world_mat_0")
    n = len(idx)
    if idx != list(range(n)):
        raise ModelError(f"{npz}: world_mat_i must be numbered 0..N-1 without gaps")
    if images is None:
        folder = next((npz.parent / f for f in IMAGE_FOLDERS if (npz.parent / f).is_dir()), None)
        if folder is None:
            raise ModelError(f"{npz.parent}: no image folder ({', '.join(IMAGE_FOLDERS)}) beside {npz.name}")
    else:
        folder = Path(images)
        if not folder.is_dir():
            raise ModelError(f"{folder}: no such image folder")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix in IMAGE_SUFFIXES)
    if len(files) != n:
        raise ModelError(f"{npz}: {n} cameras (world_mat_0..{n - 1}), but {folder} holds {len(files)} images")
    R, t, cams, cam_of, notes = [], [], {}, [], []
    for k in range(n):
        where = f"{npz}: world_mat_{k}"
        P = np.asarray(arrays[f"world_mat_{k}"], np.float64)
        if P.shape not in ((4, 4), (3, 4)) or not np.isfinite(P).all():
            raise ModelError(f"{where}: must be a 4x4 (or 3x4) matrix of finite numbers")
        if abs(np.linalg.det(P[:3, :3])) < 1e-12 * max(np.abs(P[:3, :3]).max(), 1e-300) ** 3:
            raise ModelError(f"{where}: not a camera's projection (its 3x3 part is singular)")
        K, Rk, tk = decompose(P)
        iw, ih = image_size(files[k])
        skew = K[0, 1]
        if abs(skew) * ih / K[1, 1] > 0.01:
            raise ModelError(f"{where}: K has a skew of {skew:.3g} (COLMAP's cameras have none)")
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
        cam = Camera(0, "PINHOLE", iw, ih, np.array([fx, fy, cx, cy]))
        check_camera(cam, where)
        key = (iw, ih, fx, fy, cx, cy)
        if key not in cams:
            cam.camera_id = len(cams) + 1
            cams[key] = cam
        cam_of.append(cams[key].camera_id)
        R.append(Rk)
        t.append(tk)
    norm = None
    if "scale_mat_0" in arrays:
        S = np.asarray(arrays["scale_mat_0"], np.float64)
        if S.shape != (4, 4) or not np.isfinite(S).all() or abs(np.linalg.det(S[:3, :3])) < 1e-300:
            raise ModelError(f"{npz}: scale_mat_0 must be an invertible 4x4 matrix")
        if any(not np.allclose(arrays.get(f"scale_mat_{k}", S), S, rtol=1e-9, atol=0) for k in range(n)):
            notes.append("scale_mat_i differ between images: the normalisation is scale_mat_0's")
        norm = Normalisation(S)
    scene = Scene.from_poses({c.camera_id: c for c in cams.values()}, np.arange(1, n + 1),
                             [f.name for f in files], cam_of, quaternion_from_rotation(np.array(R)), np.array(t))
    return scene, files, notes, norm


def write_neus(scene: Scene, path, scale_mat=None):
    """A cameras_sphere.npz at `path` for `scene` (PINHOLE or SIMPLE_PINHOLE
    cameras; rows in the scene's order, which must be its images' sorted
    names): world_mat_i = K [R | t] padded to 4x4, scaled by an arbitrary
    positive factor per image as NeuS's files may be; scale_mat_i. For
    fixtures and tests."""
    S = np.eye(4) if scale_mat is None else np.asarray(scale_mat, np.float64)
    out = {}
    for k in range(scene.num_images):
        cam = scene.camera(k)
        p = cam.params
        fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if cam.model_name == "SIMPLE_PINHOLE" else p[:4]
        K = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])
        R, t = scene.pose(k)
        P = np.eye(4)
        P[:3] = (1.0 + 0.25 * k) * K @ np.hstack([R, t[:, None]])
        out[f"world_mat_{k}"], out[f"scale_mat_{k}"] = P, S
    np.savez(path, **out)
    return Path(path)
