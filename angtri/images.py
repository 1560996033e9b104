"""Images in: found by a scene's names under a folder, read by OpenCV, checked against their cameras;
`ImageCache`, what the pair stages need of each image, made on demand."""
import os
import threading
from collections import OrderedDict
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


def posed_paths(scene, images):
    """{image row: path} of every posed image of `scene`: `images` a folder
    holding them by name, or one path per image row; ModelError (one line)
    where any is missing or not an image OpenCV reads."""
    import cv2
    if isinstance(images, (str, os.PathLike)):
        paths, missing = find(images, scene.names)
    else:
        paths = {k: Path(p) for k, p in enumerate(images)}
        if len(paths) != scene.num_images:
            raise ValueError(f"{len(paths)} image paths for {scene.num_images} images")
        missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        where = images if isinstance(images, (str, os.PathLike)) else folder_of(paths)
        raise ModelError(f"{where}: {len(missing)} of the {scene.num_images} posed images not found "
                         f"({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''})")
    for p in paths.values():
        if not cv2.haveImageReader(str(p)):
            raise ModelError(f"{p}: not a readable image")
    return paths


def posed_images(model, images=None, needed=True):
    """(Scene, {image row: path}) of the posed images of `model` (any format
    `io.posed` reads) under `images` (required for a COLMAP model; for the
    others it replaces the folder the format names). With needed=False a
    COLMAP model without `images` gives (Scene, None)."""
    from .io.colmap import read_model
    from .io.posed import detect, read_posed
    if not needed and images is None:
        fmt, file = detect(model)
        if fmt == "colmap":
            return read_model(file, points=False), None
    posed = read_posed(model, images)
    return posed.scene, posed_paths(posed.scene, posed.paths if posed.paths is not None else images)


def folder_of(paths):
    """The deepest folder holding all of `paths` ({row: path})."""
    return os.path.commonpath([os.path.abspath(p.parent) for p in paths.values()])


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


WORKER_CACHE = 256 * 2**20  # bytes of each worker's ImageCache, and its images (rows): those of the pairs
WORKER_ROWS = 48            # in flight (an image and its partners: 21 in a video) and their neighbours'


class ImageCache:
    """What matching an image's pairs needs, per image row, made on demand
    and kept, the most recently used first, up to `budget` bytes and (if
    given) the items of `rows` rows: its gray pixels for the dense check
    (`matching.dense_image`), and with a feature store its features and
    their rays. Safe to use from several threads."""

    def __init__(self, scene, paths, features=None, budget=512 * 2**20, rows=None):
        self.scene, self.paths, self.store, self.budget, self.max_rows = scene, paths, features, budget, rows
        self.items, self.lock, self.bytes = OrderedDict(), threading.RLock(), 0   # rays() takes features() inside
        self.rows = {}   # row: its items held

    @classmethod
    def worker(cls, scene, paths, features=None):
        """The cache of a worker process (`_pool`, `_dask`): WORKER_CACHE
        bytes, WORKER_ROWS rows."""
        return cls(scene, paths, features, WORKER_CACHE, WORKER_ROWS)

    def bgr(self, row):
        return load(self.paths[row], self.scene.camera(row))

    def _get(self, key, make):
        with self.lock:
            if key in self.items:
                self.items.move_to_end(key)
                return self.items[key][0]
            value = make()
            size = value.nbytes if isinstance(value, np.ndarray) else \
                sum(a.nbytes for a in (value.xy, value.desc, value.angle, value.scale))   # features.Features
            self.items[key] = (value, size)
            self.bytes += size
            self.rows[key[1]] = self.rows.get(key[1], 0) + 1
            while len(self.items) > 1 and (self.bytes > self.budget or
                                           (self.max_rows is not None and len(self.rows) > self.max_rows)):
                (_, row, *_), (_, size) = self.items.popitem(last=False)
                self.bytes -= size
                self.rows[row] -= 1
                if not self.rows[row]:
                    del self.rows[row]
            return value

    def dense(self, row, upsample):
        from . import matching
        return self._get(("dense", row, upsample),
                         lambda: matching.dense_image(matching.gray(self.bgr(row)), upsample))

    def features(self, row):
        return self._get(("features", row), lambda: self.store.get(self.scene.names[row]))

    def rays(self, row):
        from .cameras import cam_rays
        return self._get(("rays", row), lambda: cam_rays(self.scene.camera(row), self.features(row).xy))
