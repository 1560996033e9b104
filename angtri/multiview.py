"""Many posed images: which pairs to match, features and matches over a scene, tracks from matches.

`select_pairs` chooses pairs from the poses alone (any camera model);
`extract` and `match_pairs` run `matching` over a scene with features and
matches kept on disk (`io.h5`, hloc's layout) and images loaded per pair
through a small cache; `build_tracks` joins the matches into tracks (never
two keypoints of one image in a track).
"""
import itertools
from collections import OrderedDict
from pathlib import Path

import numpy as np
from numba import njit, prange

from . import matching
from .cameras import _closed_form, _closed_pixel, cam_rays, project
from .control import Stage
from .io.colmap import ModelError

from .pairs import ALL_PAIRS_UP_TO, PAIRS_PER_IMAGE  # noqa: E402  (the pair step's rule, defined there)


# --- which pairs to match ------------------------------------------------------------

def view_overlap(cams, poses, grid=(16, 12), depths=(1, 2, 4, 8, 16, 32, 64)):
    """(n, n) share of each camera's sample points that the other sees, made
    symmetric: the sample points lie along a grid of pixel rays (any camera
    model) at depths of multiples of the median distance between a camera
    and its nearest neighbour."""
    n = len(cams)
    C = np.array([-R.T @ t for R, t in poses])
    dist = np.linalg.norm(C[:, None] - C[None], axis=2) + np.diag(np.full(n, np.inf))
    scale = float(np.median(dist.min(1))) if n > 1 else 1.0
    scale = scale if scale > 0 and np.isfinite(scale) else 1.0
    samples = []
    for cam, (R, t), c in zip(cams, poses, C):
        u, v = np.meshgrid((np.arange(grid[0]) + 0.5) / grid[0] * cam.width,
                           (np.arange(grid[1]) + 0.5) / grid[1] * cam.height)
        d = cam_rays(cam, np.column_stack([u.ravel(), v.ravel()])) @ R   # world directions
        samples.append((c + scale * np.asarray(depths, float)[:, None, None] * d).reshape(-1, 3))
    samples = np.concatenate(samples)
    seen = np.zeros((n, n))
    for j, (cam, (R, t)) in enumerate(zip(cams, poses)):   # every camera's samples at once
        seen[:, j] = _seen_by(cam, R, t, samples, n)
        seen[j, j] = 0.0
    return (seen + seen.T) / 2


def _seen_by(cam, R, t, samples, n):
    """(n,) share of each of n equal runs of world points `samples` that the
    camera (cam_from_world R, t) sees inside its image."""
    closed = _closed_form(cam)
    if closed is not None:   # fused: 1,000 frames' samples are 1.3 M points for each camera
        out = np.empty(n)
        _seen_closed(closed[0], closed[1], float(cam.width), float(cam.height), np.asarray(R, np.float64),
                     np.asarray(t, np.float64), samples, len(samples) // n, out)
        return out
    u, v = project(cam, samples @ R.T + t).T   # NaN (not in view) fails every test below
    return ((u >= 0) & (u <= cam.width) & (v >= 0) & (v <= cam.height)).reshape(n, -1).mean(1)


@njit(parallel=True, cache=True, error_model="numpy")
def _seen_closed(distorted, p, width, height, R, t, samples, per, out):
    """`_seen_by` for a closed-form camera model (`cameras._closed_pixel`)."""
    for i in prange(len(out)):
        c = 0
        for m in range(i * per, (i + 1) * per):
            X0, X1, X2 = samples[m, 0], samples[m, 1], samples[m, 2]
            x = R[0, 0] * X0 + R[0, 1] * X1 + R[0, 2] * X2 + t[0]
            y = R[1, 0] * X0 + R[1, 1] * X1 + R[1, 2] * X2 + t[1]
            z = R[2, 0] * X0 + R[2, 1] * X1 + R[2, 2] * X2 + t[2]
            u, v = _closed_pixel(distorted, p, x, y, z, True)
            if u >= 0 and u <= width and v >= 0 and v <= height:
                c += 1
        out[i] = c / per


def select_pairs(scene):
    """Image row pairs (a < b) to match, chosen from the poses, and how
    (`angtri.pairs.select`)."""
    from .pairs import select
    return select(scene)


def dense_pairs(scene):
    """The dense rule `pairs.select` stands for: `view_overlap` over all n x n
    pairs, each image's PAIRS_PER_IMAGE best (the reference of the tests
    and benchmarks; n^2 time and memory)."""
    cams = [scene.camera(k) for k in range(scene.num_images)]
    poses = [scene.pose(k) for k in range(scene.num_images)]
    n = len(cams)
    if n <= ALL_PAIRS_UP_TO:
        return list(itertools.combinations(range(n), 2))
    ov = view_overlap(cams, poses)
    keep = set()
    for i in range(n):
        for j in np.argsort(-ov[i], kind="stable")[:PAIRS_PER_IMAGE]:
            if ov[i, j] > 0 and i != j:
                keep.add((min(i, j), int(max(i, j))))
    return sorted(keep)


def read_pairs(path, names):
    """(name0, name1) pairs of an hloc-style file (`name0 name1` per line),
    each name one of `names`."""
    index = {nm: i for i, nm in enumerate(names)}
    out = set()
    try:
        lines = Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ModelError(f"{path}: cannot read the pairs file ({e.__class__.__name__})") from None
    for ln, line in enumerate(lines, 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        if len(tok) < 2:
            raise ModelError(f"{path}: line {ln}: a pair needs two image names")
        for name in tok[:2]:
            if name not in index:
                raise ModelError(f"{path}: line {ln}: {name!r} is not a posed image of the model")
        a, b = index[tok[0]], index[tok[1]]
        if a != b:
            out.add((min(a, b), max(a, b)))
    if not out:
        raise ModelError(f"{path}: no pairs")
    return [(names[a], names[b]) for a, b in sorted(out)]


# --- tracks from pairwise matches -----------------------------------------------------

@njit(cache=True)
def _find(parent, x):
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@njit(cache=True)
def _union_consistent(parent, image_of, first, nxt, a, b):
    """Union of the matches (a[k], b[k]) in order, refused where the two
    sets would hold two keypoints of one image. Each set keeps the list of
    its nodes (first / nxt) to test that. Returns how many were refused."""
    refused = 0
    for k in range(len(a)):
        ra, rb = _find(parent, a[k]), _find(parent, b[k])
        if ra == rb:
            continue
        clash = False
        x = first[ra]
        while x >= 0 and not clash:
            y = first[rb]
            while y >= 0:
                if image_of[x] == image_of[y]:
                    clash = True
                    break
                y = nxt[y]
            x = nxt[x]
        if clash:
            refused += 1
            continue
        parent[rb] = ra
        # splice rb's node list after ra's head
        y = first[rb]
        while nxt[y] >= 0:
            y = nxt[y]
        nxt[y] = nxt[first[ra]]
        nxt[first[ra]] = first[rb]
    return refused


def flat_matches(n_keypoints, matches):
    """(a, b, cost, verified) of `matches` (as `build_tracks` takes them) as
    flat arrays, keypoints as global ids (int32: the offset of the image's
    keypoints plus the keypoint), costs as float32: 13 bytes a match (a
    300-frame 1080p video has 38 M)."""
    off = np.concatenate([[0], np.cumsum(n_keypoints)]).astype(np.int64)
    if off[-1] >= 2**31:
        raise ValueError(f"{off[-1]} keypoints: more than int32 ids hold")
    if not matches:
        return np.empty(0, np.int32), np.empty(0, np.int32), np.empty(0, np.float32), np.empty(0, bool)
    return (np.concatenate([(off[m[0]] + np.asarray(m[1], np.int64)).astype(np.int32) for m in matches]),
            np.concatenate([(off[m[2]] + np.asarray(m[3], np.int64)).astype(np.int32) for m in matches]),
            np.concatenate([np.asarray(m[4], np.float32) for m in matches]),
            np.concatenate([np.asarray(m[5], bool) if len(m) > 5 else np.ones(len(m[1]), bool) for m in matches]))


def join_order(cost, verified):
    """The order `build_tracks` joins matches in: verified first, then by
    cost, ties as they come (a stable sort)."""
    return np.lexsort((cost, ~np.asarray(verified, bool)))


def build_tracks(n_keypoints, matches, ordered=False):
    """Tracks from pairwise matches.

    n_keypoints: keypoints per image; matches: list of (image a, keypoints
    (K,), image b, keypoints (K,), cost (K,)[, verified (K,)]) with images
    as indices, or their `flat_matches`. Matches are joined verified first,
    then lowest cost first (ordered: the flat matches come in that order
    already, `join_order`); a join that would put two keypoints of one
    image into a track is refused, so tracks split there. Returns (ptr
    (T+1,), image (M,), keypoint (M,), refused, verified pairs (V, 2) of
    global keypoint ids, each row sorted): CSR tracks of two or more
    observations, each sorted by image."""
    off = np.concatenate([[0], np.cumsum(n_keypoints)]).astype(np.int64)
    N = int(off[-1])
    a, b, cost, verified = matches if isinstance(matches, tuple) else flat_matches(n_keypoints, matches)
    order = slice(None) if ordered else join_order(cost, verified)
    image_of = np.repeat(np.arange(len(n_keypoints)), n_keypoints).astype(np.int64)
    parent = np.arange(N, dtype=np.int64)
    first = np.arange(N, dtype=np.int64)
    nxt = np.full(N, -1, np.int64)
    refused = _union_consistent(parent, image_of, first, nxt, a[order], b[order])
    roots = _roots(parent)
    size = np.bincount(roots, minlength=N)
    nodes = np.flatnonzero(size[roots] >= 2)
    nodes = nodes[np.lexsort((image_of[nodes], roots[nodes]))]
    r = roots[nodes]
    starts = np.flatnonzero(np.r_[True, r[1:] != r[:-1]]) if len(r) else np.empty(0, np.int64)
    ptr = np.append(starts, len(nodes)).astype(np.int64)
    img = image_of[nodes]
    pairs = np.sort(np.column_stack([a[verified], b[verified]]), axis=1)
    return ptr, img, nodes - off[img], int(refused), pairs


def third_view_confirmed(n_keypoints, matches):
    """(E,) bool per match of `matches` (as `flat_matches` takes them, in its
    order): whether a third image's keypoint is matched to both of its
    keypoints (the three form a triangle of matches, each pair within its
    own epipolar band, so one 3D point explains all three). Made pair by
    pair, without flat arrays of the matches: the neighbour lists, 4 bytes
    an entry, are all it holds (`_adjacency_*`)."""
    off = np.concatenate([[0], np.cumsum(n_keypoints)]).astype(np.int64)
    N = int(off[-1])
    if N >= 2**31:
        raise ValueError(f"{N} keypoints: more than int32 ids hold")
    ptr = np.zeros(N + 1, np.int64)
    for m in matches:
        _adjacency_count(ptr, np.asarray(m[1]), np.asarray(m[3]), off[m[0]], off[m[2]])
    np.cumsum(ptr, out=ptr)
    fill = ptr[:-1].copy()
    nb = np.empty(ptr[N], np.int32)
    for m in matches:
        _adjacency_fill(fill, nb, np.asarray(m[1]), np.asarray(m[3]), off[m[0]], off[m[2]])
    del fill
    _adjacency_sort(ptr, nb)
    out = np.zeros(sum(len(m[1]) for m in matches), np.bool_)
    k = 0
    for m in matches:
        _triangles(np.asarray(m[1]), np.asarray(m[3]), off[m[0]], off[m[2]], ptr, nb, out[k:k + len(m[1])])
        k += len(m[1])
    return out


@njit(cache=True)
def _adjacency_count(ptr, i0, i1, oa, ob):
    """Degrees (at ptr[x + 1]) of the undirected edges (oa + i0[e], ob + i1[e])."""
    for e in range(len(i0)):
        ptr[oa + i0[e] + 1] += 1
        ptr[ob + i1[e] + 1] += 1


@njit(cache=True)
def _adjacency_fill(fill, nb, i0, i1, oa, ob):
    """Both directions of the edges into the CSR neighbour lists nb (int32),
    fill[x] the next free entry of node x's (a counting sort: 4 bytes an
    entry, where a sort of both directions' int64 pairs took 40)."""
    for e in range(len(i0)):
        x, y = oa + i0[e], ob + i1[e]
        nb[fill[x]] = y
        fill[x] += 1
        nb[fill[y]] = x
        fill[y] += 1


@njit(cache=True)
def _adjacency_sort(ptr, nb):
    for x in range(len(ptr) - 1):
        nb[ptr[x]:ptr[x + 1]].sort()


def extend_tracks(scene, X, tracks, pairs, features, used, radius_px, cancelled=None):
    """Observations to add to the tracks `tracks` (indices) of `scene`, whose
    points are X (T, 3): each track's point projected into the images paired
    with one of its own (`pairs`, image row pairs) that it lacks, and the
    nearest free keypoint there (`used` (N,) bool over global keypoint ids)
    within `radius_px` taken where its descriptor is as close to the
    track's mean descriptor as the track's own observations are (within the
    95th percentile of their distances to their tracks' means, over all the
    tracks given). features: an `io.h5.FeatureStore`. Returns (track (E,),
    image row (E,), keypoint (E,)), at most one per track and image."""
    from scipy.spatial import cKDTree
    from .cameras import group, project, to_cam
    from .control import checkpoint
    I = scene.num_images
    partners = [set() for _ in range(I)]
    for a, b in pairs:
        partners[a].add(b)
        partners[b].add(a)
    tracks = np.asarray(tracks, np.int64)
    sel = np.zeros(scene.num_points, bool)
    sel[tracks] = True
    rows = np.flatnonzero(sel[scene.track_of])
    t_of, im_of, kp_of = scene.track_of[rows], scene.track_image[rows], scene.track_kp[rows]
    # each track's mean descriptor, and how far its own observations lie from it
    # (two passes over the images: their descriptors as float32 would take
    # 512 bytes an observation, 630 MB for a 302-frame video's 1.2 million)
    mean = np.zeros((scene.num_points, 128), np.float32)
    by_image = group(im_of)
    for j, r in by_image:   # (a track is seen once in an image: t_of[r] holds no repeats)
        mean[t_of[r]] += features.get(scene.names[j]).desc[kp_of[r]]
    mean /= np.maximum(np.bincount(t_of, minlength=scene.num_points), 1)[:, None]
    spread = np.empty(len(rows), np.float32)
    for j, r in by_image:
        spread[r] = np.linalg.norm(features.get(scene.names[j]).desc[kp_of[r]].astype(np.float32) - mean[t_of[r]],
                                   axis=1)
    if not len(spread):
        return np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.int64)
    tau = float(np.percentile(spread, 95))
    out_t, out_i, out_k = [], [], []
    off = scene.kp_ptr
    in_image = {j: t_of[r] for j, r in by_image}   # the tracks seen in each image
    near = np.zeros(scene.num_points, bool)
    for j in range(I):
        checkpoint(cancelled)
        near[:] = False   # the tracks seen in a partner of j, not in j
        for p in partners[j]:
            if p in in_image:
                near[in_image[p]] = True
        if j in in_image:
            near[in_image[j]] = False
        cand = np.flatnonzero(near)
        if not len(cand) or scene.kp_ptr[j + 1] == scene.kp_ptr[j]:
            continue
        cam = scene.camera(j)
        uv = project(cam, to_cam(scene, X[cand], np.full(len(cand), j)))
        ok = np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= cam.width) & \
            (uv[:, 1] <= cam.height)
        cand, uv = cand[ok], uv[ok]
        if not len(cand):
            continue
        f = features.get(scene.names[j])
        dist, k = cKDTree(f.xy).query(uv, distance_upper_bound=radius_px)
        found = np.flatnonzero(np.isfinite(dist))
        found = found[np.argsort(dist[found], kind="stable")]   # the closest first, for a keypoint two want
        cand, k = cand[found], k[found]
        free = ~used[off[j] + k]
        cand, k = cand[free], k[free]
        close = np.linalg.norm(f.desc[k].astype(np.float32) - mean[cand], axis=1) <= tau
        cand, k = cand[close], k[close]
        _, first = np.unique(k, return_index=True)   # a keypoint to one track
        cand, k = cand[first], k[first]
        used[off[j] + k] = True
        out_t.append(cand)
        out_i.append(np.full(len(cand), j, np.int64))
        out_k.append(k.astype(np.int64))
    if not out_t:
        return np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.int64)
    return np.concatenate(out_t), np.concatenate(out_i), np.concatenate(out_k)


@njit(cache=True, parallel=True)
def _triangles(i0, i1, oa, ob, ptr, nb, out):
    """out[e]: the sorted neighbour lists nb[ptr[x]:ptr[x+1]] of x = oa + i0[e]
    and y = ob + i1[e] share a node."""
    for e in prange(len(i0)):
        x, y = oa + i0[e], ob + i1[e]
        i, j = ptr[x], ptr[y]
        ie, je = ptr[x + 1], ptr[y + 1]
        while i < ie and j < je:
            if nb[i] == nb[j]:
                out[e] = True
                break
            if nb[i] < nb[j]:
                i += 1
            else:
                j += 1


@njit(cache=True)
def _roots(parent):
    out = np.empty(len(parent), np.int64)
    for x in range(len(parent)):
        out[x] = _find(parent, x)
    return out


# --- features and matches over a scene -----------------------------------------------------

class ImageCache:
    """What matching an image's pairs needs, per image row, made on demand
    and kept, the most recently used first, up to `budget` bytes and (if
    given) the items of `rows` rows: its gray pixels for the dense check
    (`matching.dense_image`), and with a feature store its features and
    their rays. Safe to use from several threads."""

    def __init__(self, scene, paths, features=None, budget=512 * 2**20, rows=None):
        import threading
        self.scene, self.paths, self.store, self.budget, self.max_rows = scene, paths, features, budget, rows
        self.items, self.lock, self.bytes = OrderedDict(), threading.RLock(), 0   # rays() takes features() inside
        self.rows = {}   # row: its items held

    def bgr(self, row):
        from .images import load
        return load(self.paths[row], self.scene.camera(row))

    def _get(self, key, make):
        with self.lock:
            if key in self.items:
                self.items.move_to_end(key)
                return self.items[key][0]
            value = make()
            size = sum(a.nbytes for a in (value.xy, value.desc, value.angle, value.scale)) \
                if isinstance(value, matching.Features) else value.nbytes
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
        return self._get(("dense", row, upsample),
                         lambda: matching.dense_image(matching.gray(self.bgr(row)), upsample))

    def features(self, row):
        return self._get(("features", row), lambda: self.store.get(self.scene.names[row]))

    def rays(self, row):
        return self._get(("rays", row), lambda: cam_rays(self.scene.camera(row), self.features(row).xy))


FEATURE_MEMORY = 3 * 2**30   # bytes the detectors may take at once (`extract`'s threads or processes)
FEATURE_PROCESSES_FROM = 8   # images to detect from which `extract` starts processes (else threads)
# SIFT's input enlarged by at most this much here (`matching.upsample_factor`
# allows x2, as `pair` takes it): SIFT's cost grows with the enlarged area,
# twice from x1.41 to x2, while on the shared scenes resized to 480 px wide
# the points grew by 0.96-1.27x (Lund door, the phone video, Fountain-P11);
# in a sequence the time is paid per image, and tracks across the views add
# what the finer keypoints add to one pair. Frames from 1130 px (longer
# side) up are not affected.
UPSAMPLE_MAX = 2 ** 0.5


def _detect(context, row, *, features, max_features):
    """(matching.features of image row `row`, its (width, height))."""
    img = context[1].bgr(row)
    h, w = img.shape[:2]
    n = max_features if max_features is not None or features != "sift" else matching.keypoint_budget(w, h)
    up = min(matching.upsample_factor(w, h), UPSAMPLE_MAX) if features == "sift" else 1.0
    return matching.features(img, features, n, upsample=up), (w, h)


def _detect_rows(context, rows, *, threads, features, max_features):
    """`_detect` of each of `rows` on `threads` threads (OpenCV's detectors
    release the GIL)."""
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(threads, thread_name_prefix="angtri-features") as pool:
        return list(pool.map(lambda r: _detect(context, r, features=features, max_features=max_features), rows))


def extract(scene, images: ImageCache, store, *, features="sift", max_features=None, progress=None,
            cancelled=None, workers=1, client=None):
    """Features of every image row of `scene` into `store` (an
    `io.h5.FeatureStore`), those it already holds skipped, on max(workers,
    2) threads (OpenCV's detectors release the GIL; two SIFT processes on
    this 2-core VM ran at 1.2x one, two threads at 2x), as many at a time as
    FEATURE_MEMORY holds (`matching.sift_bytes`). With workers > 1 and
    FEATURE_PROCESSES_FROM images or more, the threads run in a worker
    process of their own that ends with this stage: the memory SIFT took
    (glibc keeps a thread's heap for reuse, 450 MB after the phone video's
    71 frames) goes back to the system before the pair stages.
    max_features: keypoints per image (default: SIFT's
    `matching.keypoint_budget` of its size, the others' 8192). Returns the
    number of keypoints per row. client: a `distributed.Client`: one task
    an image on its cluster instead (`_dask.DaskWorkers`)."""
    from functools import partial
    from . import _pool
    if client is not None:
        from ._dask import DaskWorkers
        stage = Stage(progress, cancelled, "features", scene.num_images)
        todo = [row for row, name in enumerate(scene.names) if name not in store]
        stage.done = scene.num_images - len(todo)
        fn = partial(_detect, features=features, max_features=max_features)
        with DaskWorkers(images, None, features=False, client=client) as pool:
            for row, (f, size) in zip(todo, pool.map(fn, todo, None, chunksize=1)):
                store.put(scene.names[row], f, size)
                stage.step()
        store.flush()
        return [store.count(name) for name in scene.names]
    largest = max(matching.sift_bytes(c.width, c.height, UPSAMPLE_MAX) for c in scene.cameras.values())
    threads = int(max(1, min(max(workers, 2), FEATURE_MEMORY // largest)))
    fn = partial(_detect_rows, threads=threads, features=features, max_features=max_features)
    stage = Stage(progress, cancelled, "features", scene.num_images)
    todo = [row for row, name in enumerate(scene.names) if name not in store]
    chunks = [todo[k:k + 8 * threads] for k in range(0, len(todo), 8 * threads)]
    away = workers > 1 and len(todo) >= FEATURE_PROCESSES_FROM
    with _pool.Workers(images, 1, features=False, min_items=1, here=not away) as pool:
        for rows, outs in zip(chunks, pool.map(fn, chunks, None, chunksize=1)):   # steps per image, here
            for row, (f, size) in zip(rows, outs):
                store.put(scene.names[row], f, size)
                stage.step()
    store.flush()
    return [store.count(name) for name in scene.names]


def _match_pair(context, pair, *, method, max_error, min_parallax, epipolar_px, ratio, matcher, candidates):
    """`matching.match` of the image row pair `pair` with its relative pose,
    its dense check deferred, as `MatchStore.put` takes it."""
    scene, images = context
    a, b = pair
    fa, fb = images.features(a), images.features(b)
    if not np.linalg.norm(scene.centres[a] - scene.centres[b]) > 0:   # one centre: nothing to triangulate
        return len(fa), np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0), np.empty(0, bool), {}, None
    (Ra, ta), (Rb, tb) = scene.pose(a), scene.pose(b)
    R = Rb @ Ra.T
    m = matching.match(fa, fb, scene.camera(a), scene.camera(b), R, tb - R @ ta,
                       rays=(images.rays(a), images.rays(b)), method=method, max_error=max_error,
                       min_parallax=min_parallax, epipolar_px=epipolar_px, ratio=ratio, matcher=matcher,
                       candidates=candidates, defer_dense=True)
    return (len(fa), m.i0, m.i1, m.result.errors.sum(1), m.verified,
            {k: int(v) for k, v in m.stages.items() if k != "keypoints"}, m.pending)


def match_pairs(scene, pairs, workers, store, *, method, max_error, min_parallax, epipolar_px, ratio,
                matcher, candidates=True, progress=None, cancelled=None):
    """Match the image row pairs `pairs` with their known relative poses
    (`matching.match`, with its unverified candidates, its last stages
    deferred: `verify_pairs`) into `store` (an `io.h5.MatchStore`), those it
    already holds skipped; workers: a `_pool.Workers` (over an ImageCache of
    the scene with its feature store). Returns [(a, i0, b, i1, error,
    verified)] per pair with matches."""
    from functools import partial
    fn = partial(_match_pair, method=method, max_error=max_error, min_parallax=min_parallax,
                 epipolar_px=epipolar_px, ratio=ratio, matcher=matcher, candidates=candidates)
    todo = [p for p in pairs if (scene.names[p[0]], scene.names[p[1]]) not in store]
    stage = Stage(progress, cancelled, "matching", len(pairs))
    stage.done = len(pairs) - len(todo)
    for pair, out in zip(todo, workers.map(fn, todo, stage)):
        store.put((scene.names[pair[0]], scene.names[pair[1]]), *out)
    store.flush()
    found = []
    for a, b in pairs:   # as the store holds them (by keypoint of image 0), one copy
        i0, i1, err, verified = store.get((scene.names[a], scene.names[b]))[:4]
        if len(i0):
            found.append((a, i0, b, i1, err, verified))
    return found


def stage_counts(scene, pairs, store):
    """{stage: matches left after it} summed over the pairs in `store`."""
    stages = {}
    for a, b in pairs:
        for k, v in store.stages((scene.names[a], scene.names[b])).items():
            stages[k] = stages.get(k, 0) + v
    return stages


def _verify_pair(context, item, *, method, max_error, min_parallax):
    """`matching.verify_dense` of the matches `need` of one pair's `found`
    entry; (verified (K,), the stage counts)."""
    from .twoview import triangulate
    scene, images = context
    (a, i0, b, i1, err, verified), need, confirmed = item
    fa, fb = images.features(a), images.features(b)
    (Ra, ta), (Rb, tb) = scene.pose(a), scene.pose(b)
    R = Rb @ Ra.T
    t = tb - R @ ta
    res = triangulate(images.rays(a)[i0], images.rays(b)[i1], R, t, method, max_error=max_error,
                      min_parallax=min_parallax)
    pm = matching.PairMatches(i0, i1, (res.points - t) @ R, res)
    up = matching.dense_factor(fa, fb, scene.camera(a), scene.camera(b))
    ok = matching.verify_dense(pm, fa, fb, scene.camera(a), scene.camera(b), R, t,
                               (images.dense(a, up), images.dense(b, up)), need, confirmed)
    out = np.asarray(verified, bool).copy()
    out[need] = ok
    return out, {"pending_unconfirmed": len(need), "dense_and_depth_support": int(ok.sum())}


def verify_pairs(scene, found, confirmed, workers, store, *, method, max_error, min_parallax,
                 progress=None, cancelled=None):
    """The matcher's deferred last stages (`matching.verify_dense`: the dense
    check, the depth support) for the pending matches of `found` (as
    `match_pairs` returns them) that no third view confirms (`confirmed`,
    bool per match of `found` in order): only a point seen in two views
    needs them; workers: a `_pool.Workers`. Updates `store` and the
    verified flags in `found`."""
    from functools import partial
    offsets = np.cumsum([0] + [len(m[1]) for m in found])
    todo, items = [], []
    for n, (a, i0, b, i1, err, verified) in enumerate(found):
        pending = store.pending((scene.names[a], scene.names[b]))
        if pending.any():
            conf = confirmed[offsets[n]:offsets[n + 1]]
            todo.append(n)
            items.append((found[n], np.flatnonzero(pending & ~conf), conf))
    fn = partial(_verify_pair, method=method, max_error=max_error, min_parallax=min_parallax)
    stage = Stage(progress, cancelled, "verifying", len(todo))
    for n, out in zip(todo, workers.map(fn, items, stage)):
        a, i0, b, i1, err, _ = found[n]
        store.set_verified((scene.names[a], scene.names[b]), *out)
        found[n] = (a, i0, b, i1, err, out[0])
    store.flush()
