"""Features and the pose-aware matcher, against the paper's L1 correction and rendered ground truth."""
import math

import numpy as np
import pytest

import angtri
from angtri import synthetic
from angtri.matching import epipolar_match


def test_epipolar_candidates_are_the_l1_correction():
    """A pair is a candidate exactly when angtri's L1 triangulation moves a ray
    by at most tol (and the point is in front), here with distinct descriptors
    so each keypoint's only possible match is its own."""
    rng = np.random.default_rng(4)
    n, tol = 400, math.radians(0.5)
    R, t = synthetic.rotation([0.1, -0.2, 0.05]), np.array([1.0, 0.2, -0.1])
    X = synthetic.random_directions(n, rng) * rng.uniform(2, 6, (n, 1))
    f0 = synthetic.perturb(X / np.linalg.norm(X, axis=1, keepdims=True), 0.6 * tol, rng)
    x1 = X @ R.T + t
    f1 = synthetic.perturb(x1 / np.linalg.norm(x1, axis=1, keepdims=True), 0.6 * tol, rng)
    desc = np.eye(n, dtype=np.float32)
    i0, i1, n_cand = epipolar_match(f0, f1, desc, desc, R, t, tol, ratio=1.0)
    assert np.all(i0 == i1)
    res = angtri.triangulate(f0, f1, R, t, "l1")
    moved = res.errors.max(1)
    margin = 1e-9
    expect = (moved < tol - margin) & (res.status != angtri.Status.BEHIND)
    found = np.zeros(n, bool)
    found[i0] = True
    clear = np.abs(moved - tol) > margin
    assert np.array_equal(found[clear], expect[clear])
    assert 0.2 < expect.mean() < 0.95  # both sides of the threshold are exercised


@pytest.mark.parametrize("tol_deg", [1.0, 0.1])   # 10 and 17 tiers of distance to the epipole
def test_epipolar_match_is_the_brute_force_mutual_nearest(tol_deg):
    """Random SIFT-like descriptors: the banded search returns, for each
    keypoint, the nearest (squared L2) of its brute-force candidates, and
    the mutual ones; ties aside, exactly."""
    rng = np.random.default_rng(8)
    n, tol = 600, math.radians(tol_deg)
    R, t = synthetic.rotation([0.05, 0.1, 0.0]), np.array([0.8, 0.1, 0.2])
    f0 = synthetic.random_directions(n, rng)
    f0[:, 2] = np.abs(f0[:, 2])
    X = f0 * rng.uniform(1, 5, (n, 1))
    x1 = X @ R.T + t
    f1 = synthetic.perturb(x1 / np.linalg.norm(x1, axis=1, keepdims=True), 0.5 * tol, rng)
    d0 = rng.integers(0, 256, (n, 128)).astype(np.uint8)
    d1 = np.clip(d0.astype(int) + rng.integers(-60, 60, (n, 128)), 0, 255).astype(np.uint8)
    perm = rng.permutation(n)
    f1, d1 = f1[perm], d1[perm]
    i0, i1, n_cand = epipolar_match(f0, f1, d0, d1, R, t, tol, ratio=1.01)
    # brute force: the L1 correction's candidates, all pairs
    A = np.repeat(np.arange(n), n)
    B = np.tile(np.arange(n), n)
    res = angtri.triangulate(f0[A], f1[B], R, t, "l1")
    cand = ((res.errors.max(1) < tol) & (res.status != angtri.Status.BEHIND)).reshape(n, n)
    D = ((d0[:, None, :].astype(np.int64) - d1[None, :, :]) ** 2).sum(-1).astype(float)
    D[~cand] = np.inf
    best0, best1 = D.argmin(1), D.argmin(0)
    ok0 = np.isfinite(D.min(1))
    want = {(q, int(best0[q])) for q in np.flatnonzero(ok0) if best1[best0[q]] == q}
    got = set(zip(i0.tolist(), i1.tolist()))
    assert len(want) > 100 and len(got ^ want) <= 0.01 * len(want)
    # no candidate missed; a few more near parallel rays, where cheirality is not tested
    assert (n_cand >= cand.sum(1)).all() and n_cand.sum() <= 1.05 * cand.sum()


def test_epipolar_match_does_not_depend_on_the_threads(monkeypatch):
    """One pass gives both images' best two candidates; split over the
    threads (chunks of queries, merged in order) it gives exactly what one
    chunk gives, on one thread or two."""
    import numba
    from angtri import matching
    rng = np.random.default_rng(9)
    n, tol = 3000, math.radians(1.0)
    R, t = synthetic.rotation([0.05, 0.1, 0.0]), np.array([0.8, 0.1, 0.2])
    f0 = synthetic.random_directions(n, rng)
    f0[:, 2] = np.abs(f0[:, 2])
    x1 = (f0 * rng.uniform(1, 5, (n, 1))) @ R.T + t
    f1 = synthetic.perturb(x1 / np.linalg.norm(x1, axis=1, keepdims=True), 0.5 * tol, rng)
    d0 = rng.integers(0, 256, (n, 128)).astype(np.uint8)
    d1 = np.clip(d0.astype(int) + rng.integers(-60, 60, (n, 128)), 0, 255).astype(np.uint8)
    threads = numba.get_num_threads()
    outs = []
    try:
        for chunked_from, nt in ((10 * n, 1), (1, 1), (1, min(2, numba.config.NUMBA_NUM_THREADS))):
            monkeypatch.setattr(matching, "CHUNKED_FROM", chunked_from)
            numba.set_num_threads(nt)
            outs.append(epipolar_match(f0, f1, d0, d1, R, t, tol, ratio=0.9, with_ratio=True))
    finally:
        numba.set_num_threads(threads)
    assert len(outs[0][0]) > 500
    for other in outs[1:]:
        for a, b in zip(outs[0], other):
            np.testing.assert_array_equal(a, b)


def test_keypoint_budget_grows_with_the_square_root_of_the_area():
    from angtri.features import CANDIDATES_PER_KEYPOINT, keypoint_budget
    small, big = keypoint_budget(480, 270), keypoint_budget(960, 540)
    assert abs(big / small - 2) < 0.01
    # each keypoint's +-2 px band along a diagonal-long line holds ~CANDIDATES_PER_KEYPOINT
    w, h = 720, 1280
    band = 4 * math.hypot(w, h) / (w * h)
    assert abs(keypoint_budget(w, h) * band - CANDIDATES_PER_KEYPOINT) < 0.01 * CANDIDATES_PER_KEYPOINT
    assert keypoint_budget(6000, 4000) == 32768 and keypoint_budget(20, 20) == 1024


def test_deferred_dense_check_verifies_the_same_matches():
    """match(defer_dense=True) and then verify_dense on every pending match
    (nothing confirmed otherwise) keeps exactly the matches the matcher's
    own last two stages keep."""
    import cv2
    from angtri import matching
    from angtri.features import detect
    from angtri.commands.pair import load_pose
    from tests.helpers import FIXTURES
    fx = FIXTURES / "pair_fisheye"
    cam0, cam1, R, t = load_pose(fx / "pose.json")
    g0, g1 = (cv2.imread(str(fx / f"image{k}.jpg"), cv2.IMREAD_GRAYSCALE) for k in (0, 1))
    f0, f1 = detect(g0), detect(g1)
    whole = matching.match(f0, f1, cam0, cam1, R, t, gray0=g0, gray1=g1)
    part = matching.match(f0, f1, cam0, cam1, R, t, defer_dense=True)
    assert not part.verified.any() and part.pending.sum() == whole.stages["distinct"]
    up = matching.dense_factor(f0, f1, cam0, cam1)
    which = np.flatnonzero(part.pending)
    ok = matching.verify_dense(part, f0, f1, cam0, cam1, R, t,
                               (matching.dense_image(g0, up), matching.dense_image(g1, up)), which,
                               np.zeros(len(part.i0), bool))
    got = set(zip(part.i0[which[ok]].tolist(), part.i1[which[ok]].tolist()))
    want = set(zip(whole.i0.tolist(), whole.i1.tolist()))
    assert len(want) > 500 and got == want


def test_depth_support_against_brute_force():
    """A point is supported when `need` of its k nearest others (image 0)
    lie within `rel` of its depth; asked for some points only, the same
    answer for those (their neighbours still among all)."""
    from angtri.matching import depth_support
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 100, (400, 2))
    depth = np.where(xy[:, 0] < 50, 10.0, 20.0) * (1 + rng.normal(0, 0.012, 400))
    depth[rng.choice(400, 40, replace=False)] *= 1.5            # outliers off their surface
    D = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    np.fill_diagonal(D, np.inf)
    nb = np.argsort(D, axis=1, kind="stable")[:, :16]
    want = (np.abs(depth[nb] - depth[:, None]) <= 0.02 * depth[:, None]).sum(1) >= 4
    got = depth_support(xy, depth)
    np.testing.assert_array_equal(got, want)
    assert 0.5 < want.mean() < 0.95
    some = rng.choice(400, 50, replace=False)
    np.testing.assert_array_equal(depth_support(xy, depth, query=some), want[some])
