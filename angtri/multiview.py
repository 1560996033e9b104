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
from numba import njit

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


def build_tracks(n_keypoints, matches):
    """Tracks from pairwise matches.

    n_keypoints: keypoints per image; matches: list of (image a, keypoints
    (K,), image b, keypoints (K,), cost (K,)) with images as indices.
    Matches are joined best (lowest cost) first; a join that would put two
    keypoints of one image into a track is refused, so tracks split there.
    Returns (ptr (T+1,), image (M,), keypoint (M,), refused): CSR tracks of
    two or more observations, each sorted by image."""
    off = np.concatenate([[0], np.cumsum(n_keypoints)]).astype(np.int64)
    N = int(off[-1])
    if matches:
        a = np.concatenate([off[i] + np.asarray(k0, np.int64) for i, k0, _, _, _ in matches])
        b = np.concatenate([off[j] + np.asarray(k1, np.int64) for _, _, j, k1, _ in matches])
        cost = np.concatenate([np.asarray(c, float) for *_, c in matches])
    else:
        a = b = np.empty(0, np.int64)
        cost = np.empty(0)
    order = np.argsort(cost, kind="stable")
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
    return ptr, img, nodes - off[img], int(refused)


@njit(cache=True)
def _roots(parent):
    out = np.empty(len(parent), np.int64)
    for x in range(len(parent)):
        out[x] = _find(parent, x)
    return out


# --- features and matches over a scene -----------------------------------------------------

class ImageCache:
    """The gray images of a scene's rows, loaded on demand (`images.load`:
    checked against each camera), the `size` most recent kept."""

    def __init__(self, scene, paths, size=8):
        self.scene, self.paths, self.size, self.items = scene, paths, size, OrderedDict()

    def bgr(self, row):
        from .images import load
        return load(self.paths[row], self.scene.camera(row))

    def gray(self, row):
        if row in self.items:
            self.items.move_to_end(row)
            return self.items[row]
        g = matching.gray(self.bgr(row))
        self.items[row] = g
        if len(self.items) > self.size:
            self.items.popitem(last=False)
        return g


def extract(scene, images: ImageCache, store, *, features="sift", max_features=None, progress=None,
            cancelled=None):
    """Features of every image row of `scene` into `store` (an
    `io.h5.FeatureStore`), those it already holds skipped. Returns the
    number of keypoints per row."""
    stage = Stage(progress, cancelled, "features", scene.num_images)
    n = []
    for row, name in enumerate(scene.names):
        if name not in store:
            img = images.bgr(row)
            store.put(name, matching.features(img, features, max_features), (img.shape[1], img.shape[0]))
        n.append(store.count(name))
        stage.step()
    store.flush()
    return n


def match_pairs(scene, pairs, images: ImageCache, features, store, *, method, max_error, min_parallax,
                epipolar_px, ratio, matcher, progress=None, cancelled=None, cache_size=16):
    """Match the image row pairs `pairs` with their known relative poses
    (`matching.match`) into `store` (an `io.h5.MatchStore`), those it
    already holds skipped. features: an `io.h5.FeatureStore`. Returns
    ([(a, i0, b, i1, error)] per pair with matches, {stage: matches summed
    over the pairs})."""
    stage = Stage(progress, cancelled, "matching", len(pairs))
    feats = OrderedDict()

    def feature(row):
        if row in feats:
            feats.move_to_end(row)
            return feats[row]
        f = feats[row] = features.get(scene.names[row])
        if len(feats) > cache_size:
            feats.popitem(last=False)
        return f

    found, stages = [], {}
    for a, b in pairs:
        key = (scene.names[a], scene.names[b])
        if key not in store:
            (Ra, ta), (Rb, tb) = scene.pose(a), scene.pose(b)
            if np.linalg.norm(scene.centres[a] - scene.centres[b]) > 0:   # one centre: nothing to triangulate
                R = Rb @ Ra.T
                m = matching.match(feature(a), feature(b), scene.camera(a), scene.camera(b), R, tb - R @ ta,
                                   gray0=images.gray(a) if matcher == "verified" else None,
                                   gray1=images.gray(b) if matcher == "verified" else None,
                                   method=method, max_error=max_error, min_parallax=min_parallax,
                                   epipolar_px=epipolar_px, ratio=ratio, matcher=matcher)
                store.put(key, len(feature(a)), m.i0, m.i1, m.result.errors.sum(1),
                          {k: int(v) for k, v in m.stages.items() if k != "keypoints"})
            else:
                store.put(key, features.count(scene.names[a]), np.empty(0, np.int64), np.empty(0, np.int64),
                          np.empty(0))
        i0, i1, err, st = store.get(key)
        for k, v in st.items():
            stages[k] = stages.get(k, 0) + v
        if len(i0):
            found.append((a, i0, b, i1, err))
        stage.step()
    store.flush()
    return found, stages
