"""`angtri triangulate`: a sparse model from posed images, any camera model, as compute -> result -> outputs.

    scene = io.colmap.read_model("model", points=False)
    result = compute(scene, "images/")     # a Triangulated
    with export.atomic_dir("out") as tmp:
        write(result, tmp)                 # sparse/, points.ply, report.json, report.html
or, from any pose format angtri reads (`io.posed`: transforms.json,
poses_bounds.npy, cameras_sphere.npz, ...),
    posed = io.posed.read_posed("data/transforms.json")
    result = compute(posed.scene, posed.paths)
    ... write(result, tmp, transforms=posed.transforms)  # and sparse_pc.ply, transforms.json
or `main(model=..., images=..., output=...)` for all of it.

Features once per image (`matching.features`), pose-guided matching per pair
(`matching.match`), both kept on disk (`io.h5`); tracks by union of the
matches (`multiview.build_tracks`), then the track machinery of
`retriangulate` (pairwise hypotheses, discard rules, scoring, refinement,
pixel bound).
"""
import dataclasses
import math
import os
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import _dask, _pool, export, images as _images, matching, multiview, report, view3d
from ..cameras import track_rays
from ..control import Stage, checkpoint
from ..io import colmap, h5, hloc, nerfstudio
from ..io.posed import read_posed
from ..io.colmap import ModelError
from ..scene import Scene, csr
from ..tracks import (NEARER, UNVERIFIED, TrackResult, concat, depth_outliers, per_track_mean, refine_mode,
                      retriangulate_tracks, subset)

DEG = 180.0 / math.pi


@dataclass(frozen=True)
class Triangulated:
    """What `compute` found; no file paths, no HTML.

    input     the Scene of posed images given
    built     the input's cameras and images with every image's keypoints
              and the tracks built from the matches (T)
    scene     the output: the same with the kept points (K, ids 1..K), their
              inlier observations, colours from the images, `error` the mean
              reprojection error (px) of each point's inliers
    tracks    `tracks.TrackResult` over the T built tracks
    reproj    (M,) pixels, each built observation against its track's point
    mean_error, parallax (K,) radians
    pairs     the image row pairs matched; pairs_how: how they were chosen
    stages    matches left after each matcher stage, summed over the pairs
    refused   track joins refused (they would put two keypoints of one image
              into a track)
    options   as given (angles in radians); timing_s seconds per stage
    """
    input: Scene
    built: Scene
    scene: Scene
    tracks: TrackResult
    reproj: np.ndarray
    mean_error: np.ndarray
    parallax: np.ndarray
    pairs: list
    pairs_how: str
    stages: dict
    refused: int
    options: dict
    timing_s: dict
    notes: tuple = ()

    def to_pycolmap(self):
        """The output model as a `pycolmap.Reconstruction` (what sparse/ holds)."""
        return colmap.to_reconstruction(self.scene)


def compute(scene: Scene, images, *, pairs=None, cache=None, method="l1", max_error=math.radians(2.0),
            min_parallax=math.radians(1.5), min_track_length=2, max_pairs=10, refine="angular",
            max_reproj_error=4.0, features="sift", matches=None, max_features=None, epipolar_px=2.0,
            ratio=None, matcher="verified", workers=1, scheduler=None, progress=None,
            cancelled=None) -> Triangulated:
    """Match and triangulate the posed images of `scene` (its points are
    ignored): `images` a folder holding them by name, or one path per image
    row.

    pairs: None (chosen from the poses: `multiview.select_pairs`), or
    (name0, name1) pairs; cache: a folder for features.h5 and matches.h5
    (hloc's layout): a run with the same folder and settings reuses what is
    there (default: a temporary folder, the matches in memory). workers:
    processes for the pair stages (matching, the deferred dense check) and
    threads for the features, these in a process of their own
    (`multiview.extract`, `_pool.Workers`); 1: all here, features on two
    threads. With more than one, a script that calls this needs the
    `if __name__ == "__main__":` guard that Python's multiprocessing asks
    for (the workers are spawned and import the main module). Angles in
    radians; the other options as `retriangulate.compute` and
    `matching.match` take them. scene: a Scene, a `pycolmap.Reconstruction`
    or a COLMAP model folder's path (its points ignored).

    features: an OpenCV detector (sift, orb, akaze, brisk), or the path of
    hloc's features.h5, with `matches` the path of its matches.h5 and
    `pairs` given: hloc's keypoints and matches (`io.hloc`) instead of
    angtri's own, verified against the poses (`_hloc_verified`), then
    tracks and points as for angtri's own matches.

    scheduler: the address of a Dask scheduler (`dask scheduler`): the
    features (one task an image) and the pair stages (matching, the
    deferred checks) run on its workers (`_dask.DaskWorkers`), which read
    the images and `cache` (required: a folder they share) at the paths
    given here; the tracks and points are built here. The same model as
    without it."""
    scene = colmap.as_scene(scene, points=False)
    refine = refine_mode(refine)
    if scene.num_images < 2:
        raise ModelError(f"{scene.num_images} posed image(s); triangulation needs at least two")
    timing = {}
    if isinstance(images, (str, os.PathLike)):
        paths, missing = _images.find(images, scene.names)
    else:
        paths = {k: Path(p) for k, p in enumerate(images)}
        if len(paths) != scene.num_images:
            raise ValueError(f"{len(paths)} image paths for {scene.num_images} images")
        missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        where = images if isinstance(images, (str, os.PathLike)) else _folder_of(paths)
        raise ModelError(f"{where}: {len(missing)} of the {scene.num_images} posed images not found "
                         f"({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''})")
    import cv2
    for p in paths.values():
        if not cv2.haveImageReader(str(p)):
            raise ModelError(f"{p}: not a readable image")
    if pairs is None:
        pair_rows, how = multiview.select_pairs(scene)
    else:
        pos = {n: k for k, n in enumerate(scene.names)}
        unknown = [n for pr in pairs for n in pr if n not in pos]
        if unknown:
            raise ModelError(f"{unknown[0]!r} is not a posed image")
        pair_rows = sorted({(min(pos[a], pos[b]), max(pos[a], pos[b])) for a, b in pairs if a != b})
        how = f"{len(pair_rows)} pairs given"
    from_hloc = hloc.is_h5(features)
    if from_hloc != (matches is not None) or (from_hloc and pairs is None):
        raise ModelError("hloc's files go together: --features FEATURES.h5 --matches MATCHES.h5 --pairs PAIRS.txt")
    own_features, own_matches = matching.cache_settings()
    settings = dict(features=str(features), max_features=max_features, upsample_max=multiview.UPSAMPLE_MAX,
                    **own_features)
    match_settings = dict(settings, method=method, max_error=max_error, min_parallax=min_parallax,
                          epipolar_px=epipolar_px, ratio=ratio, matcher=matcher, **own_matches)
    if scheduler is not None and cache is None and not from_hloc:
        raise ModelError("a Dask cluster (--scheduler) needs --cache DIR: a folder its workers share, for "
                         "features.h5")
    stores = _hloc_stores(features, matches) if from_hloc else _stores(cache, settings, match_settings)
    with stores as (fs, ms), _client(scheduler) as client:
        if from_hloc:
            t0 = time.perf_counter()
            n_kp, found, stages = _hloc_verified(scene, pair_rows, fs, ms, method=method, max_error=max_error,
                                                 min_parallax=min_parallax, epipolar_px=epipolar_px,
                                                 progress=progress, cancelled=cancelled)
            timing["match"] = time.perf_counter() - t0
            third = multiview.third_view_confirmed(n_kp, found)
        else:
            image_cache = multiview.ImageCache(scene, paths, fs)
            t0 = time.perf_counter()
            n_kp = multiview.extract(scene, image_cache, fs, features=features, max_features=max_features,
                                     progress=progress, cancelled=cancelled, workers=workers, client=client)
            timing["features"] = time.perf_counter() - t0
            fs.read_only()   # for the pair stages' worker processes
            with (_pool.Workers(image_cache, workers) if client is None else
                  _dask.DaskWorkers(image_cache, None, client=client)) as pool:
                t0 = time.perf_counter()
                found = multiview.match_pairs(
                    scene, pair_rows, pool, ms, method=method, max_error=max_error, min_parallax=min_parallax,
                    epipolar_px=epipolar_px, ratio=ratio, matcher=matcher, progress=progress, cancelled=cancelled)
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
                if graph > _pool.WORKER_CACHE:
                    pool.close()   # idle, they would hold their caches while it is built; verify starts them again
                third = multiview.third_view_confirmed(n_kp, found)
                multiview.verify_pairs(scene, found, third, pool, ms, method=method, max_error=max_error,
                                       min_parallax=min_parallax, progress=progress, cancelled=cancelled)
                timing["verify"] = time.perf_counter() - t0
            stages = multiview.stage_counts(scene, pair_rows, ms)   # with the deferred checks' counts
        t0 = time.perf_counter()
        with_kp = scene.with_keypoints([fs.get(name).xy for name in scene.names])
        # the verified flags as verify_pairs left them (the matches are as they were)
        joins = list(multiview.flat_matches(n_kp, found))
        del found   # the pairs' matches, not needed from here on
        ms.close()
        stages["third_view_confirmed"] = int(third.sum())
        keep = joins[3] | third
        del third
        for k in range(4):   # one array at a time: 13 bytes a match
            joins[k] = joins[k][keep]
        del keep
        order = multiview.join_order(joins[2], joins[3])   # sorted once for every round: 8 bytes a match
        for k in range(4):
            joins[k] = joins[k][order]
        del order   # `joins` is emptied by the rounds, which keep only what is free
        timing["tracks"] = time.perf_counter() - t0
        track_options = dict(method=method, max_error=max_error, min_parallax=min_parallax, max_pairs=max_pairs,
                             refine=refine, max_reproj_error=max_reproj_error, min_track_length=min_track_length,
                             outlier_ratio=OUTLIER_RATIO if max_reproj_error is not None else None)
        rounds = _points_in_rounds(with_kp, n_kp, joins, progress, cancelled, timing, **track_options)
        # hloc's features without descriptors (dense matchers): no look for a track's keypoint elsewhere
        extend = pair_rows if not from_hloc or fs.has_descriptors(scene.names) else []
        built, tr = _extended(with_kp, rounds, extend, fs, progress, cancelled, timing,
                              radius_px=epipolar_px, **track_options)
        refused = rounds["refused"]
        del rounds
    t0 = time.perf_counter()
    _drop(tr, built, depth_outliers(built, tr), NEARER)   # the floaters of two-view points
    timing["depth_check"] = time.perf_counter() - t0
    T = built.num_points
    if not tr.kept.any():
        raise ModelError(f"no point survived: {sum(n_kp)} keypoints, {stages.get('depth_support', stages.get('mutual', 0))} "
                         f"matches over {len(pair_rows)} pairs (wrong poses or cameras?)")

    checkpoint(cancelled)
    t0 = time.perf_counter()
    from ..cameras import reprojection_errors
    reproj = tr.reproj if tr.reproj is not None else reprojection_errors(built, np.nan_to_num(tr.points))
    kept, inlier = tr.kept, tr.inlier
    colours, _ = _images.track_colours(built, inlier, paths, np.full((T, 3), 128, np.uint8))
    mean_px = per_track_mean(built.track_of, reproj, inlier, T)
    mean_ang = per_track_mean(built.track_of, tr.errors, inlier, T)
    rows = inlier
    n = np.bincount(built.track_of[rows], minlength=T)[kept]
    K = int(kept.sum())
    out = built.with_points(np.arange(1, K + 1, dtype=np.uint64), tr.points[kept], colours[kept], mean_px[kept],
                            csr(n), built.track_image[rows], built.track_kp[rows])
    timing["result"] = time.perf_counter() - t0
    options = dict(method=method, max_error=max_error, min_parallax=min_parallax,
                   min_track_length=min_track_length, max_pairs=max_pairs, refine=refine,
                   max_reproj_error=max_reproj_error, features=features, max_features=max_features,
                   epipolar_px=epipolar_px, ratio=ratio, matcher=matcher, workers=workers, scheduler=scheduler,
                   images=str(images) if isinstance(images, (str, os.PathLike)) else _folder_of(paths),
                   cache=None if cache is None else str(cache))
    return Triangulated(scene, built, out, tr, reproj, mean_ang[kept], tr.parallax[kept], pair_rows, how,
                        stages, refused, options, timing)


def _folder_of(paths):
    """The deepest folder holding all of `paths` ({row: path})."""
    return os.path.commonpath([os.path.abspath(p.parent) for p in paths.values()])


ROUNDS = 3   # tracks built again from the matches of the keypoints no point took
# Tracks built from matches may hold another point's keypoint (a wrong match
# within the epipolar band): an observation more than this many times its
# track's median error is dropped (`retriangulate_tracks`' outlier_ratio).
# And once the tracks are final (`_extended`), one more than this many times
# its image's median error, but for its track's two best (noise_ratio): each
# image's weakest keypoints leave the model, their points stay.
OUTLIER_RATIO = 3.0


@contextmanager
def _client(scheduler):
    """A `distributed.Client` of the Dask scheduler at `scheduler` for the
    run (None without one); a one-line error where it cannot be reached."""
    if scheduler is None:
        yield None
        return
    try:
        from distributed import Client
    except ImportError:
        raise ModelError("--scheduler needs Dask's distributed (make install installs it; or pip install "
                         "'angtri[dask]')") from None
    try:
        client = Client(scheduler, set_as_default=False, timeout="20s")
    except (OSError, TimeoutError, ValueError) as e:
        raise ModelError(f"{scheduler}: no Dask scheduler there ({e.__class__.__name__}: {e})") from None
    try:
        yield client
    finally:
        client.close()


@contextmanager
def _hloc_stores(features, matches):
    """hloc's (features.h5, matches.h5), open read-only for the run."""
    with hloc.HlocFeatures(features) as fs, hloc.HlocMatches(matches) as ms:
        yield fs, ms


def _hloc_verified(scene, pairs, features, matches, *, method, max_error, min_parallax, epipolar_px,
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
    `multiview.match_pairs` gives it, stage counts)."""
    from ..cameras import cam_rays, project
    from ..twoview import Status, triangulate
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


@contextmanager
def _stores(cache, feature_settings, match_settings):
    """(features.h5, matches.h5) stores in the folder `cache`; without one,
    features.h5 in a temporary folder removed afterwards and the matches in
    memory (`io.h5.MatchMemory`: the tracks need them all at once anyway)."""
    tmp = tempfile.TemporaryDirectory(prefix="angtri-cache-") if cache is None else None
    folder = Path(tmp.name if tmp is not None else cache)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with h5.FeatureStore(folder / "features.h5", feature_settings) as fs, \
                (h5.MatchStore(folder / "matches.h5", match_settings) if tmp is None else h5.MatchMemory()) as ms:
            yield fs, ms
    finally:
        if tmp is not None:
            tmp.cleanup()


def _points_in_rounds(scene, n_kp, matches, progress, cancelled, timing, **options):
    """Tracks from the matches, retriangulated (`retriangulate_tracks`), in
    rounds: a wrong match that joined two points' tracks leaves one of them
    as outliers, and their keypoints' matches make tracks again in the next
    round. matches: the list [a, b, cost, verified] of flat matches
    (`multiview.flat_matches`) in `multiview.join_order` (sorted once; each
    round's subset stays in order), emptied here: each round keeps only the
    matches whose keypoints are both still free (13 bytes a match, 38 M of
    them for a 300-frame 1080p video), and lets go of the rest. Returns what
    `_extended` takes: {parts: each round's scene of tracks, results: their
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
        ptr, img, kp, r, verified = multiview.build_tracks(n_kp, (a, b, cost, ver), ordered=True)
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
        unverified_points.append(_two_views_verified(built, tr, np.concatenate(verified_pairs)))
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


def _extended(scene, rounds, pairs, features, progress, cancelled, timing, radius_px, **options):
    """Each point of `_points_in_rounds` (and each two-view point that
    lacked a verified match) looks for its keypoint in the images paired
    with its own (`multiview.extend_tracks`), and those tracks are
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
        add_t, add_i, add_k = multiview.extend_tracks(base, X[targets], np.arange(base.num_points), pairs,
                                                      features, used, radius_px, cancelled)
        track = np.concatenate([base.track_of, add_t])
        order = np.lexsort((np.concatenate([base.track_image, add_i]), track))
        ext = _with_tracks(scene, csr(np.bincount(track, minlength=base.num_points)),
                           np.concatenate([base.track_image, add_i])[order], np.concatenate([base.track_kp, add_k])[order])
        del base, track, order, add_t, add_i, add_k
        timing["extend"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        tr_ext = retriangulate_tracks(ext, _rays(ext, options), progress=progress, cancelled=cancelled,
                                      noise_ratio=options["outlier_ratio"], **options)
        _two_views_verified(ext, tr_ext, np.concatenate(verified_pairs))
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
    the pixel bound). Drops, in place, the kept two-view points whose match
    was a candidate only; returns their points (NaN for every other track)."""
    two = tr.kept & (tr.n_confirmed == 2)   # (a third view the image's noise pruned still confirms)
    rows = np.flatnonzero(tr.inlier & two[built.track_of])   # two rows per such track, in track order
    g = np.sort((built.kp_ptr[built.track_image[rows]] + built.track_kp[rows]).reshape(-1, 2), axis=1)
    n = np.int64(len(built.kp_xy))
    ok = np.isin(g[:, 0] * n + g[:, 1], verified[:, 0] * n + verified[:, 1])
    drop = np.flatnonzero(two)[~ok]
    X = np.full_like(tr.points, np.nan)
    X[drop] = tr.points[drop]
    _drop(tr, built, drop, UNVERIFIED)
    return X


def _drop(tr, built, drop, reason):
    """Drop the kept tracks `drop` (indices or a bool mask) of the
    TrackResult `tr`, in place, for `reason`."""
    drop = np.flatnonzero(drop) if np.asarray(drop).dtype == bool else np.asarray(drop, np.int64)
    tr.kept[drop] = False
    tr.reasons[drop] = reason
    tr.inlier &= tr.kept[built.track_of]
    tr.points[drop] = np.nan
    tr.n_inliers[drop] = 0
    tr.n_confirmed[drop] = 0


# --- outputs ------------------------------------------------------------------------------------

def write(result: Triangulated, folder, *, transforms=None, normalisation=None, cancelled=None):
    """sparse/ (binary COLMAP model: cameras and poses as given, every
    image's keypoints as its points2D, the new points3D), points.ply,
    report.json and report.html into the existing folder `folder`; with
    `transforms` (the `io.nerfstudio.Transforms` the scene came from) also
    sparse_pc.ply (float x, y, z and uchar colours, as ns-process-data
    writes it) and a copy of the json for that folder, its ply_file_path
    set: a dataset folder `ns-train splatfacto --data` takes as it is;
    with `normalisation` (an `io.neus.Normalisation`) points_normalised.ply,
    the points in its unit-sphere frame. Returns the result with the
    write's and the report's timings added (a copy)."""
    folder = Path(folder)
    s = result.scene
    timing = dict(result.timing_s)   # the result given stays as it is: a copy with these timings is returned
    result = dataclasses.replace(result, timing_s=timing)
    t0 = time.perf_counter()
    (folder / "sparse").mkdir()
    colmap.write_model(s, folder / "sparse")
    checkpoint(cancelled)
    export.write_ply(folder / "points.ply", s.xyz, s.rgb, error=result.mean_error * DEG,
                     parallax=result.parallax * DEG, n_inliers=s.track_lengths, **export.split_id(s.point_ids))
    if transforms is not None:
        export.write_ply(folder / "sparse_pc.ply", s.xyz, s.rgb, xyz_type="<f4")
        nerfstudio.write_transforms(transforms, folder / "transforms.json", ply_file_path="sparse_pc.ply")
    if normalisation is not None:
        export.write_ply(folder / "points_normalised.ply", normalisation.to_normalised(s.xyz), s.rgb)
    timing["write"] = time.perf_counter() - t0
    checkpoint(cancelled)
    t0 = time.perf_counter()
    rep = report_dict(result)
    _report_page(result, rep, folder / "report.html")
    timing["report"] = time.perf_counter() - t0   # report.json's timings hold it (the same dict)
    report.write_json(folder / "report.json", rep)
    return result


def report_dict(result: Triangulated):
    s, tr, b = result.scene, result.tracks, result.built
    opts = report.options_in_degrees(result.options)
    lengths, built_lengths = s.track_lengths, b.track_lengths
    return {
        "method": opts["method"],
        "run": report.run_info(opts),
        "options": opts,
        "model": {"images": result.input.num_images, "cameras": len(result.input.cameras),
                  "camera_models": sorted({c.model_name for c in result.input.cameras.values()})},
        "keypoints_per_image": {n: int(b.kp_ptr[k + 1] - b.kp_ptr[k]) for k, n in enumerate(b.names)},
        "notes": list(result.notes),
        "pairs": {"matched": len(result.pairs), "chosen": result.pairs_how},
        "matches_by_stage": result.stages,
        "tracks": {"built": b.num_points, "refused_joins": result.refused,
                   "by_length_built": {int(v): int(c) for v, c in zip(*np.unique(built_lengths, return_counts=True))},
                   "by_length_kept": {int(v): int(c) for v, c in zip(*np.unique(lengths, return_counts=True))}},
        "counts": {"tracks": b.num_points, "kept": s.num_points, "discarded": report.discarded(tr.reasons),
                   "observations": s.num_observations,
                   "observations_over_max_reproj_error": tr.dropped_reproj,
                   "observations_over_image_noise": tr.dropped_noise},
        "angular_error_deg": report.stats(tr.errors[tr.inlier], DEG),
        "reprojection_error_px": report.stats(result.reproj[tr.inlier]),
        "points_with_mean_error_over_2px": float(np.mean(s.error > 2)),
        "timing_s": result.timing_s,
    }


def summary(result: Triangulated):
    rep = report_dict(result)
    c, r = rep["counts"], rep["reprojection_error_px"]
    lines = [f"note: {n}" for n in result.notes]
    lines += [f"method {rep['method']}, refine {result.options['refine']}: {result.input.num_images} images, "
             f"{result.pairs_how}; {c['tracks']} tracks, kept {c['kept']} points ({c['observations']} observations)",
             "matches (all pairs): " + _stage_text(rep["matches_by_stage"])]
    if r["mean"] is not None:
        lines.append(f"reprojection error mean {r['mean']:.3f} px, median {r['median']:.3f} px; "
                     f"{100 * rep['points_with_mean_error_over_2px']:.2f}% of points over 2 px")
    return lines


_CHAIN = ("candidates", "mutual", "triangulated", "orientation_scale", "distinct")


def _stage_text(stages):
    """The matcher's chain of stages, then the counts beside it: candidate
    matches kept unverified, those a third view confirmed, and the two-view
    ones that went through the deferred checks."""
    chain = " -> ".join(f"{k} {stages[k]}" for k in _CHAIN if k in stages)
    rest = ", ".join(f"{k} {v}" for k, v in stages.items() if k not in _CHAIN)
    return chain + (f"; {rest}" if rest else "")


def _report_page(result, rep, path):
    s, tr, b = result.scene, result.tracks, result.built
    c = rep["counts"]
    rows = [("method", rep["method"]), ("images", f"{result.input.num_images} posed, from {result.options['images']}"),
            ("pairs", result.pairs_how),
            ("matches (all pairs)", _stage_text(result.stages)),
            ("tracks", f"{c['tracks']} built ({result.refused} joins refused: two keypoints of one image), "
                       f"{c['kept']} kept"),
            ("discarded", ", ".join(f"{k}: {v}" for k, v in c["discarded"].items()) or "none"),
            ("total time", f"{sum(v for k, v in result.timing_s.items() if '.' not in k):.1f} s")]
    stat_rows = [("angular error (inliers)", rep["angular_error_deg"], "°"),
                 ("reprojection error (inliers)", rep["reprojection_error_px"], "px")]
    figs = [
        report.hist_svg([("built", b.track_lengths), ("kept (inliers)", s.track_lengths)], "Track length",
                        "observations", integer=True),
        report.hist_svg([("inliers", result.reproj[tr.inlier])], "Reprojection error", "pixels"),
        report.scatter_svg(result.parallax * DEG, s.error, "Error against parallax",
                           "parallax of the winning pair (degrees)", "mean reprojection error (px)", logy=True),
        report.bars_svg(c["discarded"], "Discarded tracks", "nothing discarded")]
    table = report.per_image_table(b, tr.inlier, result.reproj, tr.errors)
    report.write_html(path, f"angtri triangulate — {rep['method']}", rows, stat_rows, figs, [table], run=rep["run"],
                      view=view3d.cloud_view(s.xyz, s.rgb, s.error, s))


def main(*, model, images=None, output, pairs=None, overwrite=False, normalised=False, undistort=False,
         progress=None, cancelled=None, **options) -> Triangulated:
    """Read the posed images of `model` (a COLMAP model folder, a
    transforms.json of nerfstudio, instant-ngp or NeRF-synthetic, LLFF's
    poses_bounds.npy, NeuS/IDR's cameras npz, or a folder holding one:
    `io.posed`), match the images (under `images`: required for a COLMAP
    model; for the others it replaces the folder the format names),
    triangulate (`compute`'s options) and write the outputs into `output`,
    whole or not at all. pairs: an hloc-style pairs file; normalised: also
    points_normalised.ply, the points in a NeuS/IDR capture's unit-sphere
    frame (its scale_mat); undistort: also undistorted/ (images/ and
    sparse/0/ with PINHOLE cameras, `export.write_undistorted`)."""
    Stage(progress, cancelled, "reading model", 1)
    t0 = time.perf_counter()
    inputs = (model, images, pairs, options.get("cache"), options.get("matches"),
              options.get("features") if hloc.is_h5(options.get("features")) else None)
    export.check_target(output, overwrite, inputs)
    posed = read_posed(model, images)
    if normalised and posed.normalisation is None:
        raise ModelError(f"{model}: --normalised needs a NeuS/IDR cameras npz with scale_mat_0")
    if undistort:
        export.check_undistortable(posed.scene)
    if posed.paths is not None:
        inputs += tuple({p.parent for p in posed.paths})
        export.check_target(output, overwrite, inputs)
    scene = posed.scene
    pair_names = None if pairs is None else multiview.read_pairs(pairs, scene.names)
    t_read = time.perf_counter() - t0
    result = compute(scene, posed.paths if posed.paths is not None else images, pairs=pair_names,
                     progress=progress, cancelled=cancelled, **options)
    notes = list(posed.notes)
    if posed.paths is not None:
        notes.append(f"sparse/ names each image by its path relative to {posed.image_root}")
    result = dataclasses.replace(result, notes=tuple(notes), timing_s={**result.timing_s, "read": t_read},
                                 options={**result.options, "model": str(model), "poses": posed.format,
                                          "pairs": None if pairs is None else str(pairs)})
    Stage(progress, cancelled, "writing outputs", 1)
    with export.atomic_dir(output, overwrite, inputs, cancelled) as tmp:
        result = write(result, tmp, transforms=posed.transforms,
                       normalisation=posed.normalisation if normalised else None, cancelled=cancelled)
        if undistort:
            Stage(progress, cancelled, "undistorting images", 1)
            export.write_undistorted(tmp / "sparse", posed.image_root, tmp / export.UNDISTORTED)
    return result
