"""The feature step: keypoints and descriptors of every image, into features.h5 (hloc's layout).

    n_keypoints = extract(scene, image_cache, store)        # in Python, a store open
    main(model="sparse/0", images="images/", output="features.h5")   # files in, a file out

`detect(img)` is one image's OpenCV features (SIFT by default, its input
enlarged or shrunk by `upsample_factor`, as many keypoints as
`keypoint_budget` says); `extract` runs it over a scene's images on threads,
in a process of their own, or on a Dask cluster (`_dask.DaskWorkers`), those
the store already holds skipped.
"""
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import _pool
from .control import Stage


FEATURES = ("sift", "orb", "akaze", "brisk")
UPSAMPLE_TO = 1600      # SIFT's input enlarged to this longer side, at most x2 (`upsample_factor`)
SHRINK_TO = 3200        # and shrunk to this one where longer (COLMAP's max_image_size)
CONTRAST = 0.0025       # SIFT DoG contrast threshold, OpenCV's scale (its default 0.04; COLMAP 0.02 on its own)


@dataclass
class Features:
    """Keypoints of one image. xy (N, 2) pixels, COLMAP convention (the
    centre of the top-left pixel is (0.5, 0.5)); desc (N, D) uint8 (RootSIFT
    scaled to 0..255 as COLMAP stores it, or the bits of a binary
    descriptor); angle (N,) radians (image axes, y down; NaN when the
    detector has none); scale (N,) keypoint diameter in pixels; binary:
    Hamming-type descriptor; upsample: the factor the image was enlarged by
    for the detector (1: not at all)."""
    xy: np.ndarray
    desc: np.ndarray
    angle: np.ndarray
    scale: np.ndarray
    binary: bool = False
    upsample: float = 1.0

    def __len__(self):
        return len(self.xy)


def upsample_factor(width, height):
    """How much SIFT's input is enlarged: to a longer side of UPSAMPLE_TO
    pixels, by at most x2 (SIFT's own first octave doubles it again); an
    image longer than SHRINK_TO is shrunk to that, as COLMAP shrinks it.
    Small images have their finest repeatable keypoints below the scale
    SIFT resolves at their own size (the Middlebury pairs at x2, a 720x1280
    phone frame at x1.25); a photograph between the two has enough."""
    longer = max(width, height)
    if longer > SHRINK_TO:
        return SHRINK_TO / longer
    return float(min(2.0, max(1.0, UPSAMPLE_TO / longer)))


def sift_bytes(width, height, at_most=2.0):
    """About the memory OpenCV's SIFT takes for an image, enlarged or
    shrunk by `upsample_factor` (enlarged by `at_most` at most): 56 bytes
    per pixel of its doubled first octave (float32 Gaussian and difference
    levels, gradients; 1.37 GB measured for a 3072x2048 image)."""
    f = min(upsample_factor(width, height), at_most)
    return 56 * (2 * f * width) * (2 * f * height)


def keypoint_budget(width, height):
    """Keypoints worth detecting in a `width` x `height` image for matching
    along epipolar lines: as many as leave each keypoint about
    CANDIDATES_PER_KEYPOINT others, on average, within +-BUDGET_BAND_PX of
    its epipolar line (a line about the image diagonal long), in the
    strongest first. Matching a pair costs keypoints x candidates, so this
    grows as the square root of the area (7,530 at 480x270, 20,000 at
    720x1280, 32,768 from 1600x1200 up) and caps the textured small frames
    of a video, where SIFT on the enlarged image finds 12-30 thousand: on
    Lund door at 480x717, 12,800 of them give 2.5x fewer points than
    30,000 in 2.5x less time, at 0.184 px against 0.222."""
    diag = math.hypot(width, height)
    band = 2 * BUDGET_BAND_PX * diag
    return int(min(32768, max(1024, CANDIDATES_PER_KEYPOINT * width * height / band)))


CANDIDATES_PER_KEYPOINT = 128
BUDGET_BAND_PX = 2.0


def enlarged_size(width, height, factor):
    """(width, height) of an image enlarged (or shrunk) by `factor`, as the detector and the dense check resize it."""
    return max(1, int(round(factor * width))), max(1, int(round(factor * height)))


def detect(img, kind="sift", max_features=None, upsample=None) -> Features:
    """Detect and describe keypoints of a BGR (or gray) uint8 image.

    SIFT (default): contrast threshold CONTRAST, the image enlarged by
    `upsample` first (default: `upsample_factor`), keypoints mapped back to
    the original pixels. max_features: default 32768 for SIFT, 8192 for
    the others (the strongest kept).
    """
    import cv2
    gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    h, w = gray.shape
    if upsample is None:
        upsample = upsample_factor(w, h) if kind == "sift" else 1.0
    upsample = float(upsample)
    if max_features is None:
        max_features = 32768 if kind == "sift" else 8192
    size = enlarged_size(w, h, upsample)
    src = gray if upsample == 1.0 else cv2.resize(gray, size, interpolation=cv2.INTER_LINEAR if upsample > 1
                                                  else cv2.INTER_AREA)
    if kind == "sift":
        det = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=CONTRAST)
    elif kind == "orb":
        det = cv2.ORB_create(nfeatures=max_features)
    elif kind in ("akaze", "brisk"):  # in xfeatures2d since OpenCV 5
        name = {"akaze": "AKAZE_create", "brisk": "BRISK_create"}[kind]
        det = (getattr(cv2, name, None) or getattr(cv2.xfeatures2d, name))()
    else:
        raise ValueError(f"unknown features {kind!r}; choose from {', '.join(FEATURES)}")
    kps, desc = det.detectAndCompute(src, None)
    binary = kind != "sift"
    if desc is None or not kps:
        return Features(np.empty((0, 2)), np.empty((0, 256 if binary else 128), np.uint8),
                        np.empty(0), np.empty(0), binary, upsample)
    if len(kps) > max_features:  # detectors without a feature budget
        keep = np.argsort([-k.response for k in kps], kind="stable")[:max_features]
        kps, desc = [kps[i] for i in keep], desc[keep]
    # OpenCV puts pixel centres at integers, COLMAP at +0.5; resize maps
    # (x_big + 0.5) = (x + 0.5) * size / (w, h)
    f = np.array([size[0] / w, size[1] / h])
    xy = (np.array([k.pt for k in kps], dtype=np.float64) + 0.5) / f
    angle = np.radians([k.angle if k.angle >= 0 else np.nan for k in kps])
    scale = np.array([k.size for k in kps], dtype=np.float64) / np.sqrt(f[0] * f[1])
    if binary:
        desc = np.unpackbits(desc, axis=1)
    else:  # RootSIFT (Arandjelovic & Zisserman 2012), stored as COLMAP does
        d = desc.astype(np.float32)
        d = np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-12))
        desc = np.minimum(np.round(512 * d), 255).astype(np.uint8)
    return Features(xy, np.ascontiguousarray(desc), angle, scale, binary, upsample)


FEATURE_MEMORY = 3 * 2**30   # bytes the detectors may take at once (`extract`'s threads or processes)
FEATURE_PROCESSES_FROM = 8   # images to detect from which `extract` starts processes (else threads)

# SIFT's input enlarged by at most this much here (`upsample_factor`
# allows x2, as `pair` takes it): SIFT's cost grows with the enlarged area,
# twice from x1.41 to x2, while on the shared scenes resized to 480 px wide
# the points grew by 0.96-1.27x (Lund door, the phone video, Fountain-P11);
# in a sequence the time is paid per image, and tracks across the views add
# what the finer keypoints add to one pair. Frames from 1130 px (longer
# side) up are not affected.
UPSAMPLE_MAX = 2 ** 0.5


def _detect(context, row, *, features, max_features):
    """(`detect` of image row `row`, its (width, height))."""
    img = context[1].bgr(row)
    h, w = img.shape[:2]
    n = max_features if max_features is not None or features != "sift" else keypoint_budget(w, h)
    up = min(upsample_factor(w, h), UPSAMPLE_MAX) if features == "sift" else 1.0
    return detect(img, features, n, upsample=up), (w, h)


def _detect_rows(context, rows, *, threads, features, max_features):
    """`_detect` of each of `rows` on `threads` threads (OpenCV's detectors
    release the GIL)."""
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(threads, thread_name_prefix="angtri-features") as pool:
        return list(pool.map(lambda r: _detect(context, r, features=features, max_features=max_features), rows))


def extract(scene, images, store, *, features="sift", max_features=None, progress=None,
            cancelled=None, workers=1, client=None):
    """Features of every image row of `scene` into `store` (an
    `io.h5.FeatureStore`), those it already holds skipped; images: an
    `images.ImageCache` of the scene. Here: on max(workers, 2) threads
    (OpenCV's detectors release the GIL; two SIFT processes on this 2-core
    VM ran at 1.2x one, two threads at 2x), as many at a time as
    FEATURE_MEMORY holds (`sift_bytes`); with workers > 1 and
    FEATURE_PROCESSES_FROM images or more, the threads run in a worker
    process of their own that ends with this stage: the memory SIFT took
    (glibc keeps a thread's heap for reuse, 450 MB after the phone video's
    71 frames) goes back to the system before the pair stages. client: a
    `distributed.Client`: one task an image on its cluster instead. Both
    through `_pool.executor`. max_features: keypoints per image (default:
    SIFT's `keypoint_budget` of its size, the others' 8192). Returns the
    number of keypoints per row."""
    from functools import partial
    todo = [row for row, name in enumerate(scene.names) if name not in store]
    if client is None:
        largest = max(sift_bytes(c.width, c.height, UPSAMPLE_MAX) for c in scene.cameras.values())
        threads = int(max(1, min(max(workers, 2), FEATURE_MEMORY // largest)))
        chunks = [todo[k:k + 8 * threads] for k in range(0, len(todo), 8 * threads)]
        away = workers > 1 and len(todo) >= FEATURE_PROCESSES_FROM
    else:   # a task an image: the cluster's workers are the parallelism
        threads, chunks, away = 1, [[row] for row in todo], True
    fn = partial(_detect_rows, threads=threads, features=features, max_features=max_features)
    stage = Stage(progress, cancelled, "features", scene.num_images)
    stage.done = scene.num_images - len(todo)
    with _pool.executor(images, 1, client=client, features=False, min_items=1, here=not away) as pool:
        for rows, outs in zip(chunks, pool.map(fn, chunks, None, chunksize=1)):   # steps per image, here
            for row, (f, size) in zip(rows, outs):
                store.put(scene.names[row], f, size)
                stage.step()
    store.flush()
    return [store.count(name) for name in scene.names]


def settings(features="sift", max_features=None):
    """What a features.h5 made earlier must agree on to be reused
    (`io.h5.FeatureStore`): the options and the detector's constants."""
    return dict(features=str(features), max_features=max_features, upsample_max=UPSAMPLE_MAX,
                contrast=CONTRAST, upsample_to=UPSAMPLE_TO, shrink_to=SHRINK_TO,
                candidates_per_keypoint=CANDIDATES_PER_KEYPOINT, budget_band_px=BUDGET_BAND_PX)


def main(*, model, output, images=None, features="sift", max_features=None, workers=1, scheduler=None,
         progress=None, cancelled=None):
    """The feature step over files: features.h5 at `output` (hloc's layout,
    `io.h5.FeatureStore`) for the posed images of `model` (any format
    `io.posed` reads; `images` the folder holding them, required for a
    COLMAP model). A file made earlier with the same settings is added to
    (the images it holds are skipped); one made with other settings is
    made again. scheduler: a Dask scheduler's address (one task an image on its
    workers, which must see the images and `output` at these paths).
    Returns the keypoints per image row."""
    from . import _dask
    from .images import ImageCache, posed_images
    from .io.h5 import FeatureStore
    scene, paths = posed_images(model, images)
    Path(output).parent.mkdir(parents=True, exist_ok=True)
    with FeatureStore(output, settings(features, max_features)) as store, _dask.client(scheduler) as client:
        return extract(scene, ImageCache(scene, paths, store), store, features=features,
                       max_features=max_features, progress=progress, cancelled=cancelled, workers=workers,
                       client=client)
