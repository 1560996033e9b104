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
from .cameras import cam_rays, project
from .control import Stage
from .io.colmap import ModelError

ALL_PAIRS_UP_TO = 20      # images: every pair is matched up to this many
PAIRS_PER_IMAGE = 20      # beyond it, each image's best-overlapping partners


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
    seen = np.zeros((n, n))
    for j, (cam, (R, t)) in enumerate(zip(cams, poses)):
        for i in range(n):
            if i != j:
                uv = project(cam, samples[i] @ R.T + t)
                ok = np.isfinite(uv).all(1)
                ok[ok] &= (uv[ok, 0] >= 0) & (uv[ok, 0] <= cam.width) & (uv[ok, 1] >= 0) & \
                    (uv[ok, 1] <= cam.height)
                seen[i, j] = ok.mean()
    return (seen + seen.T) / 2


def select_pairs(scene):
    """Image row pairs (a < b) to match, chosen from the poses, and how."""
    cams = [scene.camera(k) for k in range(scene.num_images)]
    poses = [scene.pose(k) for k in range(scene.num_images)]
    n = len(cams)
    if n <= ALL_PAIRS_UP_TO:
        return list(itertools.combinations(range(n), 2)), f"all {n * (n - 1) // 2} pairs"
    ov = view_overlap(cams, poses)
    keep = set()
    for i in range(n):
        for j in np.argsort(-ov[i])[:PAIRS_PER_IMAGE]:
            if ov[i, j] > 0 and i != j:
                keep.add((min(i, j), int(max(i, j))))
    return sorted(keep), f"{len(keep)} pairs by view overlap (up to {PAIRS_PER_IMAGE} per image)"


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
    flat arrays, keypoints as global ids: the offset of the image's
    keypoints plus the keypoint."""
    off = np.concatenate([[0], np.cumsum(n_keypoints)]).astype(np.int64)
    if not matches:
        return np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0), np.empty(0, bool)
    return (np.concatenate([off[m[0]] + np.asarray(m[1], np.int64) for m in matches]),
            np.concatenate([off[m[2]] + np.asarray(m[3], np.int64) for m in matches]),
            np.concatenate([np.asarray(m[4], float) for m in matches]),
            np.concatenate([np.asarray(m[5], bool) if len(m) > 5 else np.ones(len(m[1]), bool) for m in matches]))


def build_tracks(n_keypoints, matches):
    """Tracks from pairwise matches.

    n_keypoints: keypoints per image; matches: list of (image a, keypoints
    (K,), image b, keypoints (K,), cost (K,)[, verified (K,)]) with images
    as indices, or their `flat_matches`. Matches are joined verified first,
    then lowest cost first; a join that would put two keypoints of one
    image into a track is refused, so tracks split there. Returns (ptr
    (T+1,), image (M,), keypoint (M,), refused, verified pairs (V, 2) of
    global keypoint ids, each row sorted): CSR tracks of two or more
    observations, each sorted by image."""
    off = np.concatenate([[0], np.cumsum(n_keypoints)]).astype(np.int64)
    N = int(off[-1])
    a, b, cost, verified = matches if isinstance(matches, tuple) else flat_matches(n_keypoints, matches)
    order = np.lexsort((cost, ~verified))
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


def third_view_confirmed(n_keypoints, a, b):
    """(E,) bool per match (a[e], b[e]) (global keypoint ids, as
    `flat_matches` gives them): whether a third image's keypoint is matched
    to both of its keypoints (the three form a triangle of matches, each
    pair within its own epipolar band, so one 3D point explains all three)."""
    N = int(np.sum(n_keypoints))
    u, v = np.concatenate([a, b]), np.concatenate([b, a])   # both directions
    order = np.lexsort((v, u))
    u, v = u[order], v[order]
    ptr = np.searchsorted(u, np.arange(N + 1))
    out = np.zeros(len(a), np.bool_)
    _triangles(a, b, ptr, v, out)
    return out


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
    from .cameras import project, to_cam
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
    mean = np.zeros((scene.num_points, 128), np.float32)
    descs = {}
    for j in range(I):
        r = np.flatnonzero(im_of == j)
        if len(r):
            d = features.get(scene.names[j]).desc[kp_of[r]].astype(np.float32)
            descs[j] = (r, d)
            np.add.at(mean, t_of[r], d)
    mean /= np.maximum(np.bincount(t_of, minlength=scene.num_points), 1)[:, None]
    spread = np.empty(len(rows), np.float32)
    for j, (r, d) in descs.items():
        spread[r] = np.linalg.norm(d - mean[t_of[r]], axis=1)
    if not len(spread):
        return np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.int64)
    tau = float(np.percentile(spread, 95))
    out_t, out_i, out_k = [], [], []
    off = scene.kp_ptr
    for j in range(I):
        checkpoint(cancelled)
        near = np.zeros(I, bool)
        near[list(partners[j])] = True
        cand = np.unique(t_of[near[im_of]])
        has = np.unique(t_of[im_of == j])
        cand = np.setdiff1d(cand, has, assume_unique=True)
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
def _triangles(a, b, ptr, nb, out):
    """out[e]: the sorted neighbour lists nb[ptr[x]:ptr[x+1]] of a[e] and b[e] share a node."""
    for e in prange(len(a)):
        i, j = ptr[a[e]], ptr[b[e]]
        ie, je = ptr[a[e] + 1], ptr[b[e] + 1]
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
    and kept, the most recently used first, up to `budget` bytes: its gray
    pixels for the dense check (`matching.dense_image`), and with a feature
    store its features and their rays. Safe to use from several threads."""

    def __init__(self, scene, paths, features=None, budget=512 * 2**20):
        import threading
        self.scene, self.paths, self.store, self.budget = scene, paths, features, budget
        self.items, self.lock, self.bytes = OrderedDict(), threading.RLock(), 0   # rays() takes features() inside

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
            while self.bytes > self.budget and len(self.items) > 1:
                self.bytes -= self.items.popitem(last=False)[1][1]
            return value

    def dense(self, row, upsample):
        return self._get(("dense", row, upsample),
                         lambda: matching.dense_image(matching.gray(self.bgr(row)), upsample))

    def features(self, row):
        return self._get(("features", row), lambda: self.store.get(self.scene.names[row]))

    def rays(self, row):
        return self._get(("rays", row), lambda: cam_rays(self.scene.camera(row), self.features(row).xy))


FEATURE_MEMORY = 3 * 2**30   # bytes the detectors may take at once (`extract`'s threads)


def extract(scene, images: ImageCache, store, *, features="sift", max_features=None, progress=None,
            cancelled=None, threads=2):
    """Features of every image row of `scene` into `store` (an
    `io.h5.FeatureStore`), those it already holds skipped; up to `threads`
    images at a time (OpenCV's detectors release the GIL and run on one
    core each), as many as FEATURE_MEMORY holds (`matching.sift_bytes`).
    max_features: keypoints per image (default: SIFT's
    `matching.keypoint_budget` of its size, the others' 8192).
    Returns the number of keypoints per row."""
    from concurrent.futures import ThreadPoolExecutor
    largest = max(matching.sift_bytes(c.width, c.height) for c in scene.cameras.values())
    threads = int(max(1, min(threads, FEATURE_MEMORY // largest)))

    def work(row):
        img = images.bgr(row)
        h, w = img.shape[:2]
        n = max_features if max_features is not None or features != "sift" else matching.keypoint_budget(w, h)
        return matching.features(img, features, n), (w, h)
    stage = Stage(progress, cancelled, "features", scene.num_images)
    todo = [row for row, name in enumerate(scene.names) if name not in store]
    with ThreadPoolExecutor(threads, thread_name_prefix="angtri-features") as pool:
        try:
            for row, (f, size) in zip(todo, pool.map(work, todo)):
                store.put(scene.names[row], f, size)
                stage.step()
        finally:
            pool.shutdown(cancel_futures=True)
    store.flush()
    return [store.count(name) for name in scene.names]


def match_pairs(scene, pairs, images: ImageCache, store, *, method, max_error, min_parallax, epipolar_px, ratio,
                matcher, candidates=True, progress=None, cancelled=None, threads=2):
    """Match the image row pairs `pairs` with their known relative poses
    (`matching.match`, with its unverified candidates, its last stages
    deferred: `verify_pairs`) into `store` (an `io.h5.MatchStore`), those it
    already holds skipped; `threads` pairs at a time (the kernels release
    the GIL). images: an ImageCache with the feature store. Returns
    ([(a, i0, b, i1, error, verified)] per pair with matches, {stage:
    matches summed over the pairs})."""
    from concurrent.futures import ThreadPoolExecutor

    def work(pair):
        a, b = pair
        fa, fb = images.features(a), images.features(b)
        if not np.linalg.norm(scene.centres[a] - scene.centres[b]) > 0:   # one centre: nothing to triangulate
            return len(fa), np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0), np.empty(0, bool), {}, None
        (Ra, ta), (Rb, tb) = scene.pose(a), scene.pose(b)
        R = Rb @ Ra.T
        up = matching.dense_factor(fa, fb, scene.camera(a), scene.camera(b))
        m = matching.match(fa, fb, scene.camera(a), scene.camera(b), R, tb - R @ ta,
                           rays=(images.rays(a), images.rays(b)), method=method, max_error=max_error,
                           min_parallax=min_parallax, epipolar_px=epipolar_px, ratio=ratio, matcher=matcher,
                           candidates=candidates, defer_dense=True)
        return (len(fa), m.i0, m.i1, m.result.errors.sum(1), m.verified,
                {k: int(v) for k, v in m.stages.items() if k != "keypoints"}, m.pending)

    stage = Stage(progress, cancelled, "matching", len(pairs))
    todo = [p for p in pairs if (scene.names[p[0]], scene.names[p[1]]) not in store]
    with ThreadPoolExecutor(threads, thread_name_prefix="angtri-match") as pool:
        try:
            for pair, out in zip(todo, pool.map(work, todo)):
                store.put((scene.names[pair[0]], scene.names[pair[1]]), *out)
                stage.step()
        finally:
            pool.shutdown(cancel_futures=True)
    found, stages = [], {}
    for a, b in pairs:
        i0, i1, err, verified, st = store.get((scene.names[a], scene.names[b]))
        for k, v in st.items():
            stages[k] = stages.get(k, 0) + v
        if len(i0):
            found.append((a, i0, b, i1, err, verified))
    stage.done = len(pairs) - 1
    stage.step()
    store.flush()
    return found, stages


def stage_counts(scene, pairs, store):
    """{stage: matches left after it} summed over the pairs in `store`."""
    stages = {}
    for a, b in pairs:
        for k, v in store.get((scene.names[a], scene.names[b]))[4].items():
            stages[k] = stages.get(k, 0) + v
    return stages


def verify_pairs(scene, found, confirmed, images: ImageCache, store, *, method, max_error, min_parallax,
                 progress=None, cancelled=None, threads=2):
    """The matcher's deferred last stages (`matching.verify_dense`: the dense
    check, the depth support) for the pending matches of `found` (as
    `match_pairs` returns them) that no third view confirms (`confirmed`,
    bool per match of `found` in order): only a point seen in two views
    needs them. Updates `store` and the verified flags in `found`."""
    from concurrent.futures import ThreadPoolExecutor
    from .twoview import triangulate
    offsets = np.cumsum([0] + [len(m[1]) for m in found])

    def work(n):
        a, i0, b, i1, err, verified = found[n]
        key = (scene.names[a], scene.names[b])
        pending = store.pending(key)
        need = np.flatnonzero(pending & ~confirmed[offsets[n]:offsets[n + 1]])
        if not pending.any():
            return None
        fa, fb = images.features(a), images.features(b)
        (Ra, ta), (Rb, tb) = scene.pose(a), scene.pose(b)
        R = Rb @ Ra.T
        t = tb - R @ ta
        res = triangulate(images.rays(a)[i0], images.rays(b)[i1], R, t, method, max_error=max_error,
                          min_parallax=min_parallax)
        pm = matching.PairMatches(i0, i1, (res.points - t) @ R, res)
        up = matching.dense_factor(fa, fb, scene.camera(a), scene.camera(b))
        ok = matching.verify_dense(pm, fa, fb, scene.camera(a), scene.camera(b), R, t,
                                   (images.dense(a, up), images.dense(b, up)), need,
                                   confirmed[offsets[n]:offsets[n + 1]])
        out = verified.copy()
        out[need] = ok
        return out, {"pending_unconfirmed": len(need), "dense_and_depth_support": int(ok.sum())}

    todo = [n for n, m in enumerate(found) if store.pending((scene.names[m[0]], scene.names[m[2]])).any()]
    stage = Stage(progress, cancelled, "verifying", len(todo))
    with ThreadPoolExecutor(threads, thread_name_prefix="angtri-verify") as pool:
        try:
            for n, out in zip(todo, pool.map(work, todo)):
                if out is not None:
                    a, i0, b, i1, err, _ = found[n]
                    store.set_verified((scene.names[a], scene.names[b]), *out)
                    found[n] = (a, i0, b, i1, err, out[0])
                stage.step()
        finally:
            pool.shutdown(cancel_futures=True)
    store.flush()
