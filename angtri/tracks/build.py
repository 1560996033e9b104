"""The track step: tracks from the verified matches, in rounds, extended, and their points.

    built, tr, refused = points(scene, n_keypoints, found, third, pairs, features)
    main(model="sparse/0", features="features.h5", matches="matches.h5",
         output="sparse/")                                  # files in, a model out

`build_tracks` joins pairwise matches by union-find (never two keypoints of
one image in a track); `points_in_rounds` triangulates the tracks
(`retriangulate_tracks`: pairwise hypotheses, discard rules, scoring,
refinement, pixel bound) and builds tracks again from the keypoints no kept
point took; `extended` looks for each point's keypoint in the paired images
that lack it (`extend_tracks`) and triangulates those tracks again.
"""
import dataclasses
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from numba import njit

from ..cameras import track_rays
from ..scene import csr
from . import NEARER, UNVERIFIED, concat, depth_outliers, refine_mode, retriangulate_tracks, subset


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


@njit(cache=True)
def _roots(parent):
    out = np.empty(len(parent), np.int64)
    for x in range(len(parent)):
        out[x] = _find(parent, x)
    return out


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
    pairs = np.sort(np.column_stack([a[verified], b[verified]]), axis=1)
    if not ordered:
        order = join_order(cost, verified)
        a, b = a[order], b[order]
    # the union-find over the keypoints the matches touch, relabelled 0..K-1
    # in order (int32): 12 bytes a touched keypoint, where one over every
    # keypoint took 40 (37 M keypoints in a 3,000-frame video). The labels
    # keep the ids' order, so the tracks come out as they would over all.
    touched = np.zeros(N, bool)
    touched[a] = True
    touched[b] = True
    nodes = np.flatnonzero(touched)
    del touched
    label = np.empty(N, np.int32)
    label[nodes] = np.arange(len(nodes), dtype=np.int32)
    la, lb = label[a], label[b]
    del label
    image_of = (np.searchsorted(off, nodes, side="right") - 1).astype(np.int32)
    parent = np.arange(len(nodes), dtype=np.int32)
    first, nxt = parent.copy(), np.full(len(nodes), -1, np.int32)
    refused = _union_consistent(parent, image_of, first, nxt, la, lb)
    del first, nxt, la, lb
    roots = _roots(parent)
    del parent
    size = np.bincount(roots, minlength=len(nodes))
    keep = np.flatnonzero(size[roots] >= 2)
    del size
    keep = keep[np.lexsort((image_of[keep], roots[keep]))]
    r = roots[keep]
    starts = np.flatnonzero(np.r_[True, r[1:] != r[:-1]]) if len(r) else np.empty(0, np.int64)
    ptr = np.append(starts, len(keep)).astype(np.int64)
    img = image_of[keep].astype(np.int64)
    return ptr, img, nodes[keep] - off[img], int(refused), pairs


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
    from ..cameras import group, project, to_cam
    from ..control import checkpoint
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


ROUNDS = 3   # tracks built again from the matches of the keypoints no point took
# Tracks built from matches may hold another point's keypoint (a wrong match
# within the epipolar band): an observation more than this many times its
# track's median error is dropped (`retriangulate_tracks`' outlier_ratio).
# And once the tracks are final (`extended`), one more than this many times
# its image's median error, but for its track's two best (noise_ratio): each
# image's weakest keypoints leave the model, their points stay.
OUTLIER_RATIO = 3.0


def points_in_rounds(scene, n_kp, matches, progress, cancelled, timing, **options):
    """Tracks from the matches, retriangulated (`retriangulate_tracks`), in
    rounds: a wrong match that joined two points' tracks leaves one of them
    as outliers, and their keypoints' matches make tracks again in the next
    round. matches: the list [a, b, cost, verified] of flat matches
    (`flat_matches`) in `join_order` (sorted once; each
    round's subset stays in order), emptied here: each round keeps only the
    matches whose keypoints are both still free (13 bytes a match, 38 M of
    them for a 300-frame 1080p video), and lets go of the rest. Returns what
    `extended` takes: {parts: each round's scene of tracks, results: their
    TrackResults, refused: joins refused, verified_pairs,
    unverified_points (`_two_views_verified`), used: the keypoints (global
    ids) the kept points took}."""
    a, b, cost, ver = matches
    matches.clear()
    used = np.zeros(int(np.sum(n_kp)), bool)
    parts, results, refused, verified_pairs, unverified_points = [], [], 0, [], []
    for rnd in range(ROUNDS):
        free = ~used[a] & ~used[b]
        if not free.any():
            break
        if not free.all():   # a keypoint once used stays used: the others' matches are gone for good
            a, b, cost, ver = a[free], b[free], cost[free], ver[free]
        del free
        t0 = time.perf_counter()
        ptr, img, kp, r, verified = build_tracks(n_kp, (a, b, cost, ver), ordered=True)
        refused += r
        verified_pairs.append(verified)
        T = len(ptr) - 1
        if T == 0:
            break
        built = _with_tracks(scene, ptr, img, kp)
        timing["tracks"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        last = rnd == ROUNDS - 1
        with _set_aside([a, b, cost, ver], back=not last) as held:   # on disk while the tracks are triangulated
            del a, b, cost, ver
            tr = retriangulate_tracks(built, _rays(built, options), progress=progress, cancelled=cancelled,
                                      **options)
        if not last:
            a, b, cost, ver = held
        tr, X = _two_views_verified(built, tr, np.concatenate(verified_pairs))
        unverified_points.append(X)
        timing["triangulate"] = timing.get("triangulate", 0.0) + time.perf_counter() - t0
        used[(built.kp_ptr[built.track_image] + built.track_kp)[tr.inlier]] = True
        parts.append(built)
        results.append(tr)
        if not tr.kept.any():
            break
    return dict(parts=parts, results=results, refused=refused, verified_pairs=verified_pairs,
                unverified_points=unverified_points, used=used)


@contextmanager
def _set_aside(arrays, back=True):
    """Hold `arrays` (a list, emptied) in an anonymous temporary file for the
    duration of the block, not in memory (the tracks' joins, 13 bytes a
    match, while the tracks are triangulated); with `back`, the list is
    filled again, read back, on leaving it (else they are just let go). The
    file is gone once closed, even if the process dies."""
    n = len(arrays)
    if not back:
        arrays.clear()
        yield arrays
        return
    with tempfile.TemporaryFile(prefix="angtri-") as f:
        for x in arrays:
            np.save(f, x, allow_pickle=False)
        arrays.clear()
        yield arrays
        f.seek(0)
        arrays.extend(np.load(f, allow_pickle=False) for _ in range(n))


def extended(scene, rounds, pairs, features, progress, cancelled, timing, radius_px, **options):
    """Each point of `points_in_rounds` (and each two-view point that
    lacked a verified match) looks for its keypoint in the images paired
    with its own (`extend_tracks`), and those tracks are
    retriangulated again. Returns (the scene with every track, their
    TrackResult)."""
    verified_pairs, used = rounds["verified_pairs"], rounds["used"]
    built, tr = _joined(scene, rounds.pop("parts")), concat(rounds.pop("results"))   # one copy held, not two
    unverified_points = rounds.pop("unverified_points")
    X = np.where(np.isnan(tr.points), np.concatenate(unverified_points), tr.points)
    del unverified_points
    # the kept points, and the two-view ones without a verified match whose
    # keypoints no kept point (nor an earlier such one) has taken
    targets = np.isfinite(X).all(1)
    rows = targets[built.track_of] & (tr.inlier | ~tr.kept[built.track_of])   # their inliers
    gid = built.kp_ptr[built.track_image] + built.track_kp
    taken = np.zeros(len(used), bool)
    taken[gid[tr.inlier]] = True
    for k in np.flatnonzero(targets & ~tr.kept):
        g = gid[built.track_ptr[k]:built.track_ptr[k + 1]]
        if taken[g].any():
            targets[k] = False
        else:
            taken[g] = True
    del taken
    rows &= targets[built.track_of]
    if targets.any():
        t0 = time.perf_counter()
        used[gid[rows]] = True
        base = built.subset_tracks(targets, rows)
        rest = ~targets   # the other tracks as they are; the whole rounds' copies go before the extension
        tr_rest, built_rest = subset(tr, built, rest), built.subset_tracks(rest)
        del tr, built, gid, rows
        add_t, add_i, add_k = extend_tracks(base, X[targets], np.arange(base.num_points), pairs, features, used,
                                            radius_px, cancelled)
        track = np.concatenate([base.track_of, add_t])
        order = np.lexsort((np.concatenate([base.track_image, add_i]), track))
        ext = _with_tracks(scene, csr(np.bincount(track, minlength=base.num_points)),
                           np.concatenate([base.track_image, add_i])[order], np.concatenate([base.track_kp, add_k])[order])
        del base, track, order, add_t, add_i, add_k
        timing["extend"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        tr_ext = retriangulate_tracks(ext, _rays(ext, options), progress=progress, cancelled=cancelled,
                                      noise_ratio=options["outlier_ratio"], **options)
        tr_ext, _ = _two_views_verified(ext, tr_ext, np.concatenate(verified_pairs))
        timing["triangulate"] += time.perf_counter() - t0
        tr, built = concat([tr_ext, tr_rest]), _joined(scene, [ext, built_rest])
        del tr_ext, tr_rest, ext, built_rest
    timing.update({f"triangulate.{k}": v for k, v in tr.timing_s.items()})
    return built, tr


def _rays(scene, options):
    """`cameras.track_rays` of `scene`'s tracks, less the camera-frame rays
    that only refine="reprojection" reads (24 bytes an observation)."""
    rays = track_rays(scene)
    if refine_mode(options.get("refine", "angular")) != "reprojection":
        rays.rays = None
    return rays


def _with_tracks(scene, ptr, img, kp):
    T = len(ptr) - 1
    return scene.with_points(np.arange(1, T + 1, dtype=np.uint64), np.full((T, 3), np.nan), np.zeros((T, 3), np.uint8),
                             np.zeros(T), ptr, img, kp)


def _joined(scene, parts):
    """One scene of the tracks of several (all of `scene`'s cameras and images)."""
    ptrs = [p.track_ptr for p in parts]
    off = np.cumsum([0] + [p[-1] for p in ptrs[:-1]])
    ptr = np.concatenate([[0]] + [p[1:] + o for p, o in zip(ptrs, off)]).astype(np.int64)
    return _with_tracks(scene, ptr, np.concatenate([p.track_image for p in parts]),
                        np.concatenate([p.track_kp for p in parts]))


def _two_views_verified(built, tr, verified):
    """A point seen in two views only must rest on a match that passed every
    stage of the matcher; one seen in three or more is confirmed by its
    geometry across the views (every inlier within the discard rules and
    the pixel bound). Returns (`tr` less the kept two-view points whose
    match was a candidate only (`dropped`), their points (NaN for every
    other track))."""
    two = tr.kept & (tr.n_confirmed == 2)   # (a third view the image's noise pruned still confirms)
    rows = np.flatnonzero(tr.inlier & two[built.track_of])   # two rows per such track, in track order
    g = np.sort((built.kp_ptr[built.track_image[rows]] + built.track_kp[rows]).reshape(-1, 2), axis=1)
    n = np.int64(len(built.kp_xy))
    ok = np.isin(g[:, 0] * n + g[:, 1], verified[:, 0] * n + verified[:, 1])
    drop = np.flatnonzero(two)[~ok]
    X = np.full_like(tr.points, np.nan)
    X[drop] = tr.points[drop]
    return dropped(tr, built, drop, UNVERIFIED), X


def dropped(tr, built, drop, reason):
    """The TrackResult `tr` of the tracks of `built` with its kept tracks
    `drop` (indices or a bool mask) dropped for `reason`: a new one, `tr`
    as it was."""
    drop = np.flatnonzero(drop) if np.asarray(drop).dtype == bool else np.asarray(drop, np.int64)
    kept, reasons, points = tr.kept.copy(), tr.reasons.copy(), tr.points.copy()
    n_inliers, n_confirmed = tr.n_inliers.copy(), tr.n_confirmed.copy()
    kept[drop] = False
    reasons[drop] = reason
    points[drop] = np.nan
    n_inliers[drop] = 0
    n_confirmed[drop] = 0
    return dataclasses.replace(tr, kept=kept, reasons=reasons, inlier=tr.inlier & kept[built.track_of],
                               points=points, n_inliers=n_inliers, n_confirmed=n_confirmed)


def joins(n_keypoints, found, third):
    """The matches of `found` (as `matches.match_pairs` gives them) that may
    join tracks, as `points` takes them: those that passed every stage of
    the matcher and those a third view confirms (`third`, bool per match
    of found in order), flat (`flat_matches`: 13 bytes a match) in
    `join_order`. One array at a time is made, and the unsorted ones let go."""
    out = list(flat_matches(n_keypoints, found))
    keep = out[3] | third
    for k in range(4):
        out[k] = out[k][keep]
    del keep
    order = join_order(out[2], out[3])   # sorted once for every round: 8 bytes a match
    for k in range(4):
        out[k] = out[k][order]
    return out


def points(scene, joined, pairs, features, *, method="l1", max_error=np.radians(2.0),
           min_parallax=np.radians(1.5), min_track_length=2, max_pairs=10, refine="angular", max_reproj_error=4.0,
           epipolar_px=2.0, progress=None, cancelled=None, timing=None):
    """Tracks and their points from the matches `joined` (`joins`; a list,
    emptied: the rounds keep only what is free) between the images of
    `scene` (its points ignored), whose keypoints `features` holds (an
    `io.h5.FeatureStore` or hloc's): `points_in_rounds`, then `extended`
    over the image row pairs `pairs` (none: no extension), then the depth
    check of every kept point (`depth_outliers`: the floaters of two-view
    points go, for NEARER). Angles in radians; the options as
    `retriangulate_tracks` takes them. Returns (the scene with every track
    and the keypoints, their TrackResult, joins refused); `timing` (a dict)
    gets the stages' seconds."""
    timing = {} if timing is None else timing
    timing.setdefault("tracks", 0.0)
    t0 = time.perf_counter()
    n_kp = [features.count(name) for name in scene.names]
    with_kp = scene.with_keypoints([features.get(name).xy for name in scene.names])
    timing["tracks"] += time.perf_counter() - t0
    options = dict(method=method, max_error=max_error, min_parallax=min_parallax, max_pairs=max_pairs,
                   refine=refine_mode(refine), max_reproj_error=max_reproj_error,
                   min_track_length=min_track_length,
                   outlier_ratio=OUTLIER_RATIO if max_reproj_error is not None else None)
    rounds = points_in_rounds(with_kp, n_kp, joined, progress, cancelled, timing, **options)
    built, tr = extended(with_kp, rounds, pairs, features, progress, cancelled, timing, radius_px=epipolar_px,
                         **options)
    refused = rounds["refused"]
    del rounds
    t0 = time.perf_counter()
    tr = dropped(tr, built, depth_outliers(built, tr), NEARER)   # the floaters of two-view points
    timing["depth_check"] = time.perf_counter() - t0
    return built, tr, refused


def kept_model(built, tr, paths=None):
    """The model of the kept points of `tr` (a TrackResult of the tracks of
    `built`): a Scene with `built`'s cameras, images and keypoints, the
    points (ids 1..K) with their inlier observations, each coloured by the
    mean of its pixels in the images `paths` ({image row: path}; grey
    without) and `error` its inliers' mean reprojection error (px).
    Returns (that Scene, each built observation's reprojection error (M,)
    px, each kept point's mean angular error (K,) radians)."""
    from ..cameras import reprojection_errors
    from ..images import track_colours
    from . import per_track_mean
    T = built.num_points
    reproj = tr.reproj if tr.reproj is not None else reprojection_errors(built, np.nan_to_num(tr.points))
    kept, inlier = tr.kept, tr.inlier
    grey = np.full((T, 3), 128, np.uint8)
    colours = track_colours(built, inlier, paths, grey)[0] if paths else grey
    mean_px = per_track_mean(built.track_of, reproj, inlier, T)
    mean_ang = per_track_mean(built.track_of, tr.errors, inlier, T)
    n = np.bincount(built.track_of[inlier], minlength=T)[kept]
    K = int(kept.sum())
    out = built.with_points(np.arange(1, K + 1, dtype=np.uint64), tr.points[kept], colours[kept], mean_px[kept],
                            csr(n), built.track_image[inlier], built.track_kp[inlier])
    return out, reproj, mean_ang[kept]


def main(*, model, features, matches, output, images=None, pairs=None, overwrite=False, method="l1",
         max_error=np.radians(2.0), min_parallax=np.radians(1.5), min_track_length=2, max_pairs=10,
         refine="angular", max_reproj_error=4.0, epipolar_px=2.0, progress=None, cancelled=None):
    """The track step over files: the points of the posed images of
    `model` (any format `io.posed` reads) from the keypoints of
    `features` (a features.h5 of `features.main`) and the verified matches
    of `matches` (a matches.h5 of `matches.main`) over the image pairs of
    `pairs` (an hloc-style pairs file; default `pairs.select` of the poses,
    as `matches.main` takes them), written as a binary COLMAP model into
    the new folder `output` (whole or not at all; with `overwrite` one
    angtri wrote is replaced). images: the images' folder, for the points'
    colours (grey without). Returns the model written (a Scene)."""
    from .. import export, matches as _matches, pairs as _pairs
    from ..images import posed_images
    from ..io import colmap
    from ..io.colmap import ModelError
    from ..io.h5 import FeatureStore, MatchStore
    export.check_target(output, overwrite, (model, images, features, matches, pairs))
    scene, paths = posed_images(model, images, needed=False)   # without images: the points grey
    pair_rows = _pairs.rows(scene, pairs)
    for f in (features, matches):
        if not Path(f).is_file():
            raise ModelError(f"{f}: no such file")
    with FeatureStore.reader(features) as fs, MatchStore.reader(matches) as ms:
        missing = [n for n in scene.names if n not in fs]
        if missing:
            raise ModelError(f"{features}: no keypoints of {len(missing)} posed images ({missing[0]}, ...)")
        n_kp = [fs.count(name) for name in scene.names]
        found = _matches.stored(scene, pair_rows, ms)
        joined = joins(n_kp, found, _matches.third_view_confirmed(n_kp, found))
        del found
        built, tr, _ = points(scene, joined, pair_rows, fs, method=method, max_error=max_error,
                              min_parallax=min_parallax, min_track_length=min_track_length, max_pairs=max_pairs,
                              refine=refine, max_reproj_error=max_reproj_error, epipolar_px=epipolar_px,
                              progress=progress, cancelled=cancelled)
    out = kept_model(built, tr, paths)[0]
    with export.atomic_dir(output, overwrite, (model, images, features, matches, pairs), cancelled) as tmp:
        colmap.write_model(out, tmp)
    return out
