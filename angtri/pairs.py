"""The pair step: which image pairs to match, from the poses alone (`angtri pairs`).

    pairs, how = select(scene)              # image row pairs (a < b)
    main(model="sparse/0", output="pairs.txt")   # hloc's pairs file, for
                                             # `triangulate --pairs`, hloc or
                                             # COLMAP's matches_importer

Up to ALL_PAIRS_UP_TO images every pair; beyond, each image's
PAIRS_PER_IMAGE partners whose views overlap its own most, in time and
memory that grow with the number of images, not its square:

1. candidates (`candidates`): each camera's CANDIDATES nearest camera
   centres (a k-d tree), the cameras nearest to what it looks at (points
   along its central ray at 1 to 64 times the spacing below, a factor of
   sqrt(2) apart: a forward walk's frames ahead), and, where the names are a numbered sequence (a video),
   the frames within SEQUENCE of it in that order;
2. the overlap of each candidate pair (`overlap`): the share of each
   camera's sample points that the other sees inside its image, made
   symmetric. The sample points lie along a 16 x 12 grid of pixel rays
   (any camera model, 360 included) at 1, 2, 4 ... 64 times the median
   distance between a camera and its nearest neighbour;
3. each image keeps its PAIRS_PER_IMAGE best partners (overlap > 0).

Where every candidate set holds an image's best partners, this is the
dense rule (`dense_pairs`: `view_overlap` over all n x n pairs) exactly.
`read_pairs` and `write_pairs` read and write hloc's pairs files.
"""
import itertools
import re
from pathlib import Path

import numpy as np
from numba import njit, prange

from .cameras import _closed_form, _closed_pixel, cam_rays, project
from .io.colmap import ModelError

ALL_PAIRS_UP_TO = 20      # images: every pair is matched up to this many
PAIRS_PER_IMAGE = 20      # beyond it, each image's best-overlapping partners
CANDIDATES = 30           # nearest cameras tested per image
SEQUENCE = 10             # and, in a numbered sequence, the frames this near it in that order
GRID = (16, 12)
DEPTHS = (1, 2, 4, 8, 16, 32, 64)
AHEAD = tuple(2 ** (k / 2) for k in range(13))   # depths (x the spacing) at which a camera looks for others
AHEAD_NEAREST = 12                                # cameras nearest each such point taken as candidates


def _scale(C):
    """The median distance between a camera centre and its nearest other."""
    from scipy.spatial import cKDTree
    if len(C) < 2:
        return 1.0
    d = cKDTree(C).query(C, 2)[0][:, 1]
    s = float(np.median(d))
    return s if s > 0 and np.isfinite(s) else 1.0


def _directions(scene, grid=GRID):
    """(n, G, 3) float32 world directions of each camera's grid of pixel rays."""
    out = np.empty((scene.num_images, grid[0] * grid[1], 3), np.float32)
    cids = np.asarray(scene.camera_ids)
    for cid, cam in scene.cameras.items():   # one camera's rays, turned by each of its images' rotations
        rows = np.flatnonzero(cids == cid)
        u, v = np.meshgrid((np.arange(grid[0]) + 0.5) / grid[0] * cam.width,
                           (np.arange(grid[1]) + 0.5) / grid[1] * cam.height)
        rays = cam_rays(cam, np.column_stack([u.ravel(), v.ravel()]))
        out[rows] = np.einsum("gi,nij->ngj", rays, scene.rotations[rows])   # rays @ R: world directions
    return out


def sequence_order(names):
    """The order of `names` as a numbered sequence (the last number in each
    name, then the name), or None where the names are not one (fewer than
    half carry a number, or two share one)."""
    nums = []
    for n in names:
        m = re.findall(r"\d+", Path(n).stem)
        nums.append(int(m[-1]) if m else None)
    have = [x for x in nums if x is not None]
    if len(have) < max(2, len(names) / 2) or len(set(have)) < len(have):
        return None
    return sorted(range(len(names)), key=lambda k: (nums[k] is None, nums[k] or 0, names[k]))


def candidates(scene, k=CANDIDATES, directions=None, scale=None):
    """(P, 2) int64 image row pairs (a < b) worth testing: see the module
    docstring."""
    from scipy.spatial import cKDTree
    n = scene.num_images
    C = np.asarray(scene.centres, np.float64)
    tree = cKDTree(C)
    kk = min(k + 1, n)
    nn = tree.query(C, kk, workers=-1)[1].reshape(n, kk)
    parts = [np.column_stack([np.repeat(np.arange(n), kk), nn.ravel()])]
    # the cameras nearest to what each one looks at: along its central ray
    d = _directions(scene, (1, 1)) if directions is None else directions
    s = _scale(C) if scale is None else scale
    for depth in AHEAD:
        P = (C[:, None, :] + s * depth * d.astype(np.float64)).reshape(-1, 3)
        near = tree.query(P, min(AHEAD_NEAREST, n), workers=-1)[1].reshape(n, -1)
        parts.append(np.column_stack([np.repeat(np.arange(n), near.shape[1]), near.ravel()]))
    order = sequence_order(scene.names)
    if order is not None:
        rank = np.empty(n, np.int64)
        rank[order] = np.arange(n)
        order = np.asarray(order)
        for step in range(1, min(SEQUENCE, n - 1) + 1):
            parts.append(np.column_stack([order[:-step], order[step:]]))
    p = np.concatenate(parts)
    a, b = np.minimum(p[:, 0], p[:, 1]), np.maximum(p[:, 0], p[:, 1])
    key = np.unique((a * n + b)[a != b])   # one int64 a pair: a 1-D unique, sorted by (a, b)
    return np.column_stack([key // n, key % n])


@njit(parallel=True, cache=True, error_model="numpy")
def _seen_pairs(viewer, owner, C, D, depths, R, T, distorted, P, W, H, out):
    """out[e]: the share of camera owner[e]'s sample points (its rays D at
    `depths` from its centre) that camera viewer[e] sees inside its image
    (a closed-form camera model: `cameras._closed_pixel`)."""
    G = D.shape[1]
    for e in prange(len(viewer)):
        j, i = viewer[e], owner[e]
        c = 0
        for m in range(len(depths)):
            for g in range(G):
                X0 = C[i, 0] + depths[m] * D[i, g, 0]
                X1 = C[i, 1] + depths[m] * D[i, g, 1]
                X2 = C[i, 2] + depths[m] * D[i, g, 2]
                x = R[j, 0, 0] * X0 + R[j, 0, 1] * X1 + R[j, 0, 2] * X2 + T[j, 0]
                y = R[j, 1, 0] * X0 + R[j, 1, 1] * X1 + R[j, 1, 2] * X2 + T[j, 1]
                z = R[j, 2, 0] * X0 + R[j, 2, 1] * X1 + R[j, 2, 2] * X2 + T[j, 2]
                u, v = _closed_pixel(distorted[j], P[j], x, y, z, True)
                if u >= 0 and u <= W[j] and v >= 0 and v <= H[j]:
                    c += 1
        out[e] = c / (len(depths) * G)


def overlap(scene, pairs, directions=None, scale=None):
    """(P,) the symmetric view overlap of each image row pair: the mean of
    the share of a's sample points that b sees inside its image and the
    share of b's that a sees."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    n = scene.num_images
    D = _directions(scene) if directions is None else directions
    C = np.asarray(scene.centres, np.float64)
    s = _scale(C) if scale is None else scale
    depths = s * np.asarray(DEPTHS, np.float64)
    viewer = np.concatenate([pairs[:, 1], pairs[:, 0]])
    owner = np.concatenate([pairs[:, 0], pairs[:, 1]])
    closed = [_closed_form(c) for c in scene.cameras.values()]
    seen = np.zeros(len(viewer))
    if all(c is not None for c in closed):   # one fused kernel over every (viewer, owner)
        form = {cid: _closed_form(c) for cid, c in scene.cameras.items()}
        cids = [int(c) for c in scene.camera_ids]
        P = np.array([form[c][1] for c in cids], np.float64).reshape(n, 8)
        distorted = np.array([form[c][0] for c in cids], np.bool_)
        W = np.array([scene.cameras[c].width for c in cids], np.float64)
        H = np.array([scene.cameras[c].height for c in cids], np.float64)
        _seen_pairs(viewer, owner, C, np.ascontiguousarray(D, np.float64), depths,
                    np.ascontiguousarray(scene.rotations, np.float64), np.ascontiguousarray(scene.trans, np.float64),
                    distorted, P, W, H, seen)
    else:   # any camera model: each camera as the viewer of its partners' samples
        order = np.argsort(viewer, kind="stable")
        bounds = np.searchsorted(viewer[order], np.arange(n + 1))
        for j in range(n):
            r = order[bounds[j]:bounds[j + 1]]
            if len(r):
                own = owner[r]
                X = C[own][:, None, None, :] + depths[None, :, None, None] * D[own][:, None, :, :].astype(np.float64)
                R, t = scene.pose(j)
                seen[r] = _seen_by(scene.camera(j), R, t, X.reshape(-1, 3), len(r))
    m = len(pairs)
    return 0.5 * (seen[:m] + seen[m:])


def select(scene, per_image=PAIRS_PER_IMAGE, k=CANDIDATES):
    """(image row pairs (a < b), how they were chosen) of `scene`."""
    import itertools
    n = scene.num_images
    if n <= ALL_PAIRS_UP_TO:
        return list(itertools.combinations(range(n), 2)), f"all {n * (n - 1) // 2} pairs"
    D = _directions(scene)
    s = _scale(np.asarray(scene.centres))
    cand = candidates(scene, k, directions=D[:, [GRID[0] * GRID[1] // 2 + GRID[0] // 2]], scale=s)
    ov = overlap(scene, cand, directions=D, scale=s)
    keep = ov > 0
    cand, ov = cand[keep], ov[keep]
    # each image's best partners: both ends of every pair rank it
    ends = np.concatenate([cand[:, 0], cand[:, 1]])
    val = np.concatenate([ov, ov])
    idx = np.concatenate([np.arange(len(cand))] * 2)
    order = np.lexsort((idx, -val, ends))
    ends, idx = ends[order], idx[order]
    start = np.searchsorted(ends, np.arange(n))
    rank = np.arange(len(ends)) - start[ends]
    chosen = np.unique(idx[rank < per_image])
    out = sorted(map(tuple, cand[chosen].tolist()))
    return out, f"{len(out)} pairs by view overlap (up to {per_image} per image)"


def write_pairs(path, names, pairs):
    """hloc's pairs file (`name0 name1` a line) of the image row pairs,
    written whole (a temporary file renamed)."""
    import os
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        for a, b in pairs:
            f.write(f"{names[a]} {names[b]}\n")
    os.replace(tmp, path)
    return path


def rows(scene, path=None):
    """Image row pairs (a < b) of `scene` from the hloc-style pairs file
    `path` (`read_pairs`), or without one chosen from the poses (`select`)."""
    if path is None:
        return select(scene)[0]
    pos = {n: k for k, n in enumerate(scene.names)}
    return sorted((pos[a], pos[b]) for a, b in read_pairs(path, scene.names))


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


# --- the dense rule, n x n (the reference of the tests and benchmarks) ---------------------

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
