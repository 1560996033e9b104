"""The match step: pose-guided matches of every image pair, verified, into matches.h5 (hloc's layout).

    found, third = run(scene, pairs, image_cache, store)    # in Python, stores open
    main(model="sparse/0", images="images/", pairs="pairs.txt",
         features="features.h5", output="matches.h5")       # files in, a file out

`match_pairs` runs `matching.match` on each pair with its known relative
pose (its last stages deferred); `third_view_confirmed` finds the matches a
third image's keypoint confirms; `verify_pairs` runs the deferred stages
(the dense check, the depth support) on the others only: only a point seen
in two views needs them. The pair tasks run through one executor
(`_pool.executor`): this machine's cores or a Dask cluster.
"""
from pathlib import Path

import numpy as np
from numba import njit, prange

from . import _pool, matching
from .control import Stage, checkpoint
from .images import WORKER_CACHE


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
    return stored(scene, pairs, store)


def stored(scene, pairs, store):
    """[(a, i0, b, i1, error, verified)] of the image row pairs `pairs` that
    `store` holds matches of, as it holds them (by keypoint of image 0),
    one copy: what `match_pairs` returns."""
    found = []
    for a, b in pairs:
        key = (scene.names[a], scene.names[b])
        if key not in store:
            continue
        i0, i1, err, verified = store.get(key)[:4]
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


def run(scene, pairs, images, store, *, method="l1", max_error=np.radians(2.0), min_parallax=np.radians(1.5),
        epipolar_px=2.0, ratio=None, matcher="verified", workers=1, client=None, progress=None, cancelled=None,
        timing=None):
    """Match, confirm and verify the image row pairs `pairs` of `scene` into
    `store` (an `io.h5.MatchStore`, or `io.h5.MatchMemory`): `match_pairs`,
    `third_view_confirmed`, `verify_pairs`, on `workers` local processes or
    the Dask cluster of `client` (`_pool.executor`). images: an
    `images.ImageCache` of the scene over its feature store (read-only from
    here on: the workers read it). Returns (found as `match_pairs` gives it,
    with the verified flags `verify_pairs` left; the third-view flags per
    match of found; {stage: matches left after it}); `timing` (a dict)
    gets the seconds of "match" and "verify"."""
    import time
    timing = {} if timing is None else timing
    features = images.store
    features.read_only()   # for the pair stages' worker processes
    n_kp = [features.count(name) for name in scene.names]
    with _pool.executor(images, workers, client=client) as pool:
        t0 = time.perf_counter()
        found = match_pairs(scene, pairs, pool, store, method=method, max_error=max_error,
                            min_parallax=min_parallax, epipolar_px=epipolar_px, ratio=ratio, matcher=matcher,
                            progress=progress, cancelled=cancelled)
        timing["match"] = time.perf_counter() - t0
        checkpoint(cancelled)
        # a match joins tracks where a third image's keypoint confirms it, or
        # where it passes every stage of the matcher (the last ones needed
        # only for what is not confirmed). Where the match graph outweighs a
        # worker's cache, the idle workers go while it is built (a 300-frame
        # 1080p video: 38 M matches, 380 MB; two workers held 870 MB) and
        # start again for the verification (about a second)
        t0 = time.perf_counter()
        graph = 8 * sum(len(m[1]) for m in found) + 8 * sum(n_kp)   # third_view_confirmed's lists
        if graph > WORKER_CACHE:
            pool.close()   # idle, they would hold their caches while it is built; verify starts them again
        third = third_view_confirmed(n_kp, found)
        verify_pairs(scene, found, third, pool, store, method=method, max_error=max_error,
                     min_parallax=min_parallax, progress=progress, cancelled=cancelled)
        timing["verify"] = time.perf_counter() - t0
    return found, third, stage_counts(scene, pairs, store)   # with the deferred checks' counts


def settings(features_settings, *, method="l1", max_error=np.radians(2.0), min_parallax=np.radians(1.5),
             epipolar_px=2.0, ratio=None, matcher="verified"):
    """What a matches.h5 made earlier must agree on to be reused: the
    features' settings (`features.settings`), the options, the matcher's
    constants."""
    return dict(features_settings, method=method, max_error=max_error, min_parallax=min_parallax,
                epipolar_px=epipolar_px, ratio=ratio, matcher=matcher, **matching.cache_settings())


def main(*, model, features, output, images=None, pairs=None, method="l1", max_error=np.radians(2.0),
         min_parallax=np.radians(1.5), epipolar_px=2.0, ratio=None, matcher="verified", workers=1,
         scheduler=None, progress=None, cancelled=None):
    """The match step over files: matches.h5 at `output` (hloc's layout:
    `matches0`, `matching_scores0`, and angtri's verification) for the
    image pairs of `model` (any format `io.posed` reads; `images` the folder
    holding them, required for a COLMAP model: the dense check reads them),
    with the keypoints of `features` (a features.h5 of `features.main`).
    pairs: an hloc-style pairs file (default: `pairs.select` of the poses).
    Pairs a matches.h5 made earlier with the same settings holds are
    skipped. scheduler: a Dask scheduler's address (as `features.main`).
    Angles in radians. Returns the stage counts, summed over the pairs."""
    from . import _dask, pairs as _pairs
    from .images import ImageCache, posed_images
    from .io.colmap import ModelError
    from .io.h5 import FeatureStore, MatchStore
    scene, paths = posed_images(model, images)
    pair_rows = _pairs.rows(scene, pairs)
    if not Path(features).is_file():
        raise ModelError(f"{features}: no such features file")
    fs = FeatureStore.reader(features)
    try:
        missing = [n for n in scene.names if n not in fs]
        if missing:
            raise ModelError(f"{features}: no keypoints of {len(missing)} posed images ({missing[0]}, ...)")
        options = dict(method=method, max_error=max_error, min_parallax=min_parallax, epipolar_px=epipolar_px,
                       ratio=ratio, matcher=matcher)
        Path(output).parent.mkdir(parents=True, exist_ok=True)
        with MatchStore(output, settings(_feature_settings(fs), **options)) as ms, \
                _dask.client(scheduler) as client:
            return run(scene, pair_rows, ImageCache(scene, paths, fs), ms, workers=workers, client=client,
                       progress=progress, cancelled=cancelled, **options)[2]
    finally:
        fs.close()


def verified_hloc(scene, pairs, features, matches, *, method, max_error, min_parallax, epipolar_px,
                  max_px=1.0, progress=None, cancelled=None):
    """hloc's matches of the image row pairs `pairs` checked against the
    known poses as angtri's matcher checks its own (`matching.match`): a
    match is kept where it triangulates within the discard rules (low
    parallax allowed: a track's other views may give it) and within
    `epipolar_px` of its point in both images, and counts as verified (it
    may make a two-view point on its own) where it is also within
    `max_px` and has depth support among the pair's others
    (`matching.depth_support`). hloc's scores are not used: its matcher
    already kept what it trusts. Returns (keypoints per image, found as
    `match_pairs` gives it, stage counts)."""
    from .cameras import cam_rays, project
    from .twoview import Status, triangulate
    xy, rays, n_kp = [], [], []
    for k, name in enumerate(scene.names):
        cam = scene.camera(k)
        features.check_size(name, cam.width, cam.height)
        xy.append(features.keypoints(name))
        rays.append(cam_rays(cam, xy[-1]))
        n_kp.append(len(xy[-1]))
    stage = Stage(progress, cancelled, "checking hloc's matches", len(pairs))
    found, stages = [], {"hloc_matches": 0, "triangulated": 0, "verified": 0}
    for a, b in pairs:
        i0, i1, _ = matches.get(scene.names[a], scene.names[b], n_kp[a], n_kp[b])
        stages["hloc_matches"] += len(i0)
        if len(i0) and np.linalg.norm(scene.centres[a] - scene.centres[b]) > 0:   # one centre: no triangulation
            (Ra, ta), (Rb, tb) = scene.pose(a), scene.pose(b)
            R = Rb @ Ra.T
            t = tb - R @ ta
            res = triangulate(rays[a][i0], rays[b][i1], R, t, method, max_error=max_error, min_parallax=min_parallax)
            X0 = (res.points - t) @ R
            e = np.fmax(np.linalg.norm(project(scene.camera(a), X0) - xy[a][i0], axis=1),
                        np.linalg.norm(project(scene.camera(b), res.points) - xy[b][i1], axis=1))
            keep = (res.valid | (res.status == Status.LOW_PARALLAX)) & (e < epipolar_px)
            ver = keep & res.valid & (e < max_px)
            k = np.flatnonzero(ver)
            ver[k[~matching.depth_support(xy[a][i0[k]], np.linalg.norm(X0[k], axis=1))]] = False
            order = np.flatnonzero(keep)
            order = order[np.argsort(i0[order], kind="stable")]   # by keypoint of image 0, as the stores give them
            if len(order):
                found.append((a, i0[order], b, i1[order], res.errors[order].sum(1).astype(np.float32),
                              ver[order]))
            stages["triangulated"] += len(order)
            stages["verified"] += int(ver.sum())
        stage.step()
    return n_kp, found, stages


def _feature_settings(store):
    """The settings a features.h5 was made with (`features.settings`)."""
    import json
    s = json.loads(store.settings or "{}")
    s.pop("angtri", None)
    return s
