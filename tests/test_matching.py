"""Features and the pose-aware matcher, against the paper's L1 correction and rendered ground truth."""
import math

import numpy as np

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
