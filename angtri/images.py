"""Images in: found by a scene's names under a folder, read by OpenCV, checked against their cameras."""
from pathlib import Path

import numpy as np

from .io.colmap import ModelError


def read_bgr(path):
    """BGR uint8 image at `path`, or None where it is missing or unreadable."""
    import cv2
    path = Path(path)
    if not path.is_file():
        return None
    try:   # (libjpeg's warnings go to the process's stderr: the command line sends them to /dev/null)
        return cv2.imread(str(path), cv2.IMREAD_COLOR)
    except cv2.error:
        return None


def load(path, camera, what="its camera"):
    """The BGR image at `path`, or ModelError where it is missing, unreadable
    or not the size of `camera`."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such image file")
    img = read_bgr(path)
    if img is None:
        raise ModelError(f"{path}: not a readable image")
    h, w = img.shape[:2]
    if (w, h) != (camera.width, camera.height):
        raise ModelError(f"{path}: image is {w}x{h} but {what} is {camera.width}x{camera.height}")
    return img


def find(folder, names):
    """({index: path} of the names found under `folder` (COLMAP names may
    hold sub-folders), [names not found]); ModelError where the folder is
    missing."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ModelError(f"{folder}: no such image folder")
    found, missing = {}, []
    for k, name in enumerate(names):
        p = folder / name
        if p.is_file():
            found[k] = p
        else:
            missing.append(name)
    return found, missing


def jpeg_base64(img, quality=85):
    """Base64 JPEG of a BGR image (for the self-contained report pages)."""
    import base64
    import cv2
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return base64.b64encode(buf.tobytes()).decode() if ok else ""


def track_colours(scene, rows, paths, fallback):
    """Mean colour of each track of `scene` over its observations `rows`
    (bool (M,)) in the images `paths` ({image row: path}), read one at a
    time; a track seen in none of the readable ones keeps its `fallback`
    colour (T, 3). Returns (rgb (T, 3) uint8, names of the images that were
    unreadable or of the wrong size)."""
    T = scene.num_points
    sums, n = np.zeros((T, 3)), np.zeros(T)
    unreadable = []
    sel = np.flatnonzero(rows)
    images = scene.track_image[sel]
    order = np.argsort(images, kind="stable")
    bounds = np.flatnonzero(np.r_[True, images[order][1:] != images[order][:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:]):
        r = sel[order[a:b]]
        row = int(images[order[a]])
        if row not in paths:
            continue
        cam = scene.camera(row)
        img = read_bgr(paths[row])
        if img is None or img.shape[:2] != (cam.height, cam.width):
            unreadable.append(scene.names[row])
            continue
        uv = np.clip(np.floor(scene.track_xy[r]).astype(np.int64), 0, [cam.width - 1, cam.height - 1])
        rgb = img[uv[:, 1], uv[:, 0], ::-1].astype(np.float64)
        track = scene.track_of[r]
        for c in range(3):
            sums[:, c] += np.bincount(track, rgb[:, c], minlength=T)
        n += np.bincount(track, minlength=T)
    out = np.array(fallback, np.uint8, copy=True).reshape(T, 3)
    seen = n > 0
    out[seen] = np.round(sums[seen] / n[seen, None]).astype(np.uint8)
    return out, unreadable
