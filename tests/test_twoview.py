"""Two-view kernels against an independent brute-force optimum and exact data."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.optimize import minimize_scalar

import angtri
from angtri import Status, synthetic

OPTIMAL = ("l1", "l2", "linf")
CRITERIA = {
    "l1": lambda s0, s1: np.arcsin(s0) + np.arcsin(s1),
    "l2": lambda s0, s1: s0 ** 2 + s1 ** 2,
    "linf": lambda s0, s1: np.maximum(np.arcsin(s0), np.arcsin(s1)),
}


def angle(a, b):
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def brute_force_min(m0, m1, t, criterion):
    """Min of a criterion over all planes through the baseline.

    Every epipolar plane has a unit normal n(phi) = cos(phi) a + sin(phi) b
    with (a, b) orthonormal and normal to t; the smallest angle between a ray
    and that plane is asin|n . m^| (the paper's Lemma 1). A dense grid over
    phi in [0, pi) followed by a bounded scalar search around its best cell.
    """
    th = t / np.linalg.norm(t)
    a = np.cross(th, [1.0, 0, 0] if abs(th[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(th, a)
    m0, m1 = m0 / np.linalg.norm(m0), m1 / np.linalg.norm(m1)

    def f(phi):
        n = np.cos(phi)[..., None] * a + np.sin(phi)[..., None] * b
        return criterion(np.abs(n @ m0).clip(0, 1), np.abs(n @ m1).clip(0, 1))

    grid = np.linspace(0, np.pi, 4001)
    k = int(np.argmin(f(grid)))
    h = grid[1] - grid[0]
    res = minimize_scalar(lambda p: float(f(np.array(p))), bounds=(grid[k] - h, grid[k] + h),
                          method="bounded", options={"xatol": 1e-13})
    return min(float(res.fun), float(f(grid[k])))


def own_criterion(method, res, i):
    s0, s1 = np.sin(res.errors[i])
    return float(CRITERIA[method](s0, s1))


def paper_cases(rng, n=30):
    for config in synthetic.CONFIGS:
        for d in (0.5, 4.0, 32.0):
            p = synthetic.paper_problem(config, n, d, 2.0, rng)
            R, t = angtri.relative_pose(*p["poses"][0], *p["poses"][1])
            yield f"{config}-d{d}", p["f0"], p["f1"], R, t


def wide_cases(rng, n=60):
    """Random rays all around the sphere (fisheye > 180 deg, 360 deg cameras),
    back-facing rays included, and rays within a degree of the epipole."""
    X = synthetic.random_directions(n, rng) * rng.uniform(0.5, 5, (n, 1))
    R = synthetic.random_rotation(rng)
    t = rng.normal(size=3)
    X1 = X @ R.T + t
    f0 = synthetic.perturb(X / np.linalg.norm(X, axis=1, keepdims=True), 0.01, rng)
    f1 = synthetic.perturb(X1 / np.linalg.norm(X1, axis=1, keepdims=True), 0.01, rng)
    yield "sphere", f0, f1, R, t
    # near the epipole: camera 1 sees points almost along the baseline
    e = -t / np.linalg.norm(t)
    near = synthetic.perturb(np.tile(e, (n, 1)), 0.01, rng)
    X1 = near * rng.uniform(1, 5, (n, 1))
    X0 = (X1 - t) @ R
    yield "epipole", synthetic.perturb(X0 / np.linalg.norm(X0, axis=1, keepdims=True), 1e-3, rng), \
        synthetic.perturb(near, 1e-3, rng), R, t


@pytest.mark.parametrize("method", OPTIMAL)
def test_globally_optimal_against_brute_force(method):
    rng = np.random.default_rng(1)
    checked = 0
    for name, f0, f1, R, t in list(paper_cases(rng)) + list(wide_cases(rng)):
        res = angtri.triangulate(f0, f1, R, t, method)
        m0 = f0 @ R.T
        for i in np.flatnonzero(res.status != Status.DEGENERATE):
            ours = own_criterion(method, res, i)
            best = brute_force_min(m0[i], f1[i], t, CRITERIA[method])
            assert ours <= best + 1e-12 + 1e-9 * best, (name, i, ours, best)
            checked += 1
    assert checked > 350


@pytest.mark.parametrize("method", angtri.METHODS)
def test_errors_and_parallax_match_returned_point(method):
    """.errors and .parallax are the angles an independent check computes
    from the returned point and the camera centres (c1 = 0, c0 = t)."""
    rng = np.random.default_rng(2)
    for name, f0, f1, R, t in list(paper_cases(rng)) + list(wide_cases(rng)):
        res = angtri.triangulate(f0, f1, R, t, method)
        ok = res.valid
        X = res.points[ok]
        np.testing.assert_allclose(res.errors[ok, 0], angle(f0[ok] @ R.T, X - t), atol=1e-9)
        np.testing.assert_allclose(res.errors[ok, 1], angle(f1[ok], X), atol=1e-9)
        np.testing.assert_allclose(res.parallax[ok], angle(X - t, X), atol=1e-9)


@pytest.mark.parametrize("method", angtri.METHODS)
def test_exact_on_noise_free_data(method):
    rng = np.random.default_rng(3)
    for config in synthetic.CONFIGS:
        p = synthetic.paper_problem(config, 500, 4.0, 0.0, rng)
        (R0, t0), (R1, t1) = p["poses"]
        res = angtri.triangulate_world(p["f0"], p["f1"], (R0, t0), (R1, t1), method)
        assert res.valid.all()
        rel = np.linalg.norm(res.points - p["X"], axis=1) / np.linalg.norm(p["X"] - (0, 0, 0), axis=1)
        assert rel.max() < 1e-8, (config, rel.max())
        assert res.errors.max() < 1e-8


def test_l2_exact_where_the_residual_is_zero():
    """Rays that intersect exactly: the paper's SVD has a repeated singular
    value there; the eigen-solution still returns the exact point."""
    X1 = np.array([[0.3, -0.2, 3.0], [0.0, 0.0, 2.0], [1.0, 1.0, 1.0]])
    t = np.array([1.0, 0.0, 0.0])
    R = np.eye(3)
    f0, f1 = X1 - t, X1
    res = angtri.triangulate(f0 * 7.0, f1 * 0.1, R, t, "l2")
    np.testing.assert_allclose(res.points, X1, rtol=1e-12, atol=1e-12)
    assert res.errors.max() < 1e-12


def test_back_facing_rays_of_a_360_camera():
    """Points behind both optical axes (z < 0) are ordinary for a 360 camera."""
    rng = np.random.default_rng(4)
    X = rng.normal(size=(200, 3)) * 3
    X[:, 2] = -np.abs(X[:, 2]) - 1
    t = np.array([0.5, 0.1, 0.0])
    for method in angtri.METHODS:
        res = angtri.triangulate(X, X + t, np.eye(3), t, method)
        assert res.valid.all()
        np.testing.assert_allclose(res.points, X + t, rtol=1e-9, atol=1e-9)


def test_status_rules_and_precedence():
    t = np.array([1.0, 0.0, 0.0])
    R = np.eye(3)
    X1 = np.array([0.5, 0.0, 10.0])
    cases = {
        "ok": (X1 - t, X1),
        "behind": (-(X1 - t), -X1),                        # both rays reversed
        "large": (X1 - t + (0, 0.3, 0), X1),             # 0.03 rad off the plane
        "parallel": (np.array([0.0, 0, 1]), np.array([0.0, 0, 1])),
        "nan": (np.array([np.nan, 0, 1]), X1),
        "inf": (X1, np.array([np.inf, 0, 1])),
        "zero": (np.zeros(3), X1),
    }
    f0 = np.array([c[0] for c in cases.values()])
    f1 = np.array([c[1] for c in cases.values()])
    for method in angtri.METHODS:
        res = angtri.triangulate(f0, f1, R, t, method, max_error=0.01)
        got = dict(zip(cases, res.status))
        assert got["ok"] == Status.OK
        assert got["behind"] == Status.BEHIND
        assert got["large"] == Status.LARGE_ERROR, method
        for k in ("parallel", "nan", "inf", "zero"):
            assert got[k] == Status.DEGENERATE, (method, k)
        assert np.isnan(res.points[res.status == Status.DEGENERATE]).all()
        # parallax: the ok point has ~0.1 rad
        par = angtri.triangulate(f0[:1], f1[:1], R, t, method, min_parallax=0.2)
        assert par.status[0] == Status.LOW_PARALLAX
        both = angtri.triangulate(f0[2:3], f1[2:3], R, t, method, max_error=0.01,
                                  min_parallax=0.5)
        assert both.status[0] == Status.LARGE_ERROR  # error outranks parallax


def test_thresholds_are_radians_and_inclusive_as_documented():
    t = np.array([1.0, 0.0, 0.0])
    X1 = np.array([[0.5, 0.0, 10.0]])
    res = angtri.triangulate(X1 - t + (0, 0.3, 0), X1, np.eye(3), t, "linf")
    e = res.errors.max()
    assert angtri.triangulate(X1 - t + (0, 0.3, 0), X1, np.eye(3), t, "linf",
                              max_error=e * 1.001).valid[0]
    assert not angtri.triangulate(X1 - t + (0, 0.3, 0), X1, np.eye(3), t, "linf",
                                  max_error=e * 0.999).valid[0]
    p = res.parallax[0]
    assert angtri.triangulate(X1 - t, X1, np.eye(3), t, min_parallax=p * 0.999).valid[0]
    assert not angtri.triangulate(X1 - t, X1, np.eye(3), t, min_parallax=p * 1.001).valid[0]


def test_bad_arguments_raise():
    f = np.ones((2, 3))
    with pytest.raises(ValueError, match="t"):
        angtri.triangulate(f, f, np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="t"):
        angtri.triangulate(f, f, np.eye(3), np.array([[1.0, 0, 0], [0, 0, 0]]))
    with pytest.raises(ValueError, match="method"):
        angtri.triangulate(f, f, np.eye(3), np.ones(3), "l3")
    with pytest.raises(ValueError, match="shape"):
        angtri.triangulate(np.ones((2, 2)), f, np.eye(3), np.ones(3))
    with pytest.raises(ValueError, match="length"):
        angtri.triangulate(np.ones((3, 3)), f, np.eye(3), np.ones(3))
    empty = angtri.triangulate(np.empty((0, 3)), np.empty((0, 3)), np.eye(3), np.ones(3))
    assert len(empty) == 0
    with pytest.raises(ValueError, match="rotation"):     # not orthonormal
        angtri.triangulate(f, f, np.diag([1.0, 1.0, 1.001]), np.ones(3))
    with pytest.raises(ValueError, match="rotation"):     # a reflection
        angtri.triangulate(f, f, np.diag([1.0, 1.0, -1.0]), np.ones(3))
    with pytest.raises(ValueError, match="rotation"):     # one bad matrix among per-point poses
        angtri.triangulate(f, f, np.stack([np.eye(3), 2 * np.eye(3)]), np.ones(3))
    for kw in ({"max_error": 2.0}, {"min_parallax": 1.6}, {"max_error": float("nan")}):
        with pytest.raises(ValueError, match="radians"):   # degrees passed by mistake
            angtri.triangulate(f, f, np.eye(3), np.ones(3), **kw)


def test_per_point_poses_equal_one_call_per_pose():
    rng = np.random.default_rng(5)
    n = 16384 + 1003  # two internal chunks; the second ends off the kernels' 4-point stride
    Rs = np.array([synthetic.random_rotation(rng) for _ in range(n)])
    ts = rng.normal(size=(n, 3))
    X0 = rng.normal(size=(n, 3)) + (0, 0, 4)
    X1 = np.einsum("nij,nj->ni", Rs, X0) + ts
    f0 = synthetic.perturb(X0 / np.linalg.norm(X0, axis=1, keepdims=True), 1e-3, rng)
    f1 = synthetic.perturb(X1 / np.linalg.norm(X1, axis=1, keepdims=True), 1e-3, rng)
    for method in angtri.METHODS:
        batch = angtri.triangulate(f0, f1, Rs, ts, method)
        for i in np.r_[rng.choice(n, 20, replace=False), 0, 16383, 16384, n - 4, n - 3, n - 2, n - 1]:
            one = angtri.triangulate(f0[i:i + 1], f1[i:i + 1], Rs[i], ts[i], method)
            np.testing.assert_allclose(batch.points[i], one.points[0], rtol=1e-12)
            assert batch.status[i] == one.status[0]


def test_one_pose_kernels_equal_the_per_point_kernels():
    """One pose for all points runs the structure-of-arrays kernels, per-point
    poses the others: same statuses, points and angles (to rounding), also
    across their chunk boundaries (1024 and 16384 points) and near every
    threshold; the angles are computed only when read."""
    rng = np.random.default_rng(11)
    n = 2 * 16384 + 1027
    R, t = synthetic.random_rotation(rng), rng.normal(size=3)
    X0 = rng.normal(size=(n, 3)) * 2 + (0, 0, 3)
    X0[::97] *= -1                          # some behind the cameras
    X1 = X0 @ R.T + t
    f0 = synthetic.perturb(X0 / np.linalg.norm(X0, axis=1, keepdims=True), 0.03, rng)
    f1 = synthetic.perturb(X1 / np.linalg.norm(X1, axis=1, keepdims=True), 0.03, rng)
    f1[::101] = f0[::101] @ R.T               # parallel rays: degenerate
    Rs, ts = np.broadcast_to(R, (n, 3, 3)).copy(), np.broadcast_to(t, (n, 3)).copy()
    th = dict(max_error=0.03, min_parallax=0.05)
    for method in angtri.METHODS:
        one = angtri.triangulate(f0, f1, R, t, method, **th)
        assert one._errors is None             # nothing spent on angles yet
        per = angtri.triangulate(f0, f1, Rs, ts, method, **th)
        np.testing.assert_array_equal(one.status, per.status)
        assert len(set(one.status)) == 5      # every status occurs
        ok = np.isfinite(per.points).all(1)
        assert np.array_equal(ok, np.isfinite(one.points).all(1))
        np.testing.assert_allclose(one.points[ok], per.points[ok], rtol=1e-9, atol=1e-9)
        fin = per.status != Status.DEGENERATE   # (no meaningful angles there)
        np.testing.assert_allclose(one.errors[fin], per.errors[fin], rtol=0, atol=1e-9)
        np.testing.assert_allclose(one.parallax[fin], per.parallax[fin], rtol=0, atol=1e-9)


def test_lazy_angles_from_points_equal_the_kernels_angle_pairs():
    """With one pose the angles read come from the returned points in one
    vectorised pass; they equal the kernel's own angle pairs (observed against
    corrected rays, numpy's arctan2) to rounding, and exactly on the rows that
    take the kernel again (behind a camera, degenerate)."""
    from angtri import _kernels, twoview
    rng = np.random.default_rng(12)
    n = 5000
    R, t = synthetic.random_rotation(rng), rng.normal(size=3)
    X0 = rng.normal(size=(n, 3)) * 2 + (0, 0, 3)
    X0[::37] *= -1                          # behind the cameras
    X1 = X0 @ R.T + t
    f0 = synthetic.perturb(X0 / np.linalg.norm(X0, axis=1, keepdims=True), 0.05, rng)
    f1 = synthetic.perturb(X1 / np.linalg.norm(X1, axis=1, keepdims=True), 0.05, rng)
    f1[::53] = f0[::53] @ R.T               # degenerate
    f0[::211] *= -1                         # back-facing observations
    th = (0.04, 0.02)
    ths = np.array(twoview._cos_sin(th[0], np.pi) + twoview._cos_sin(th[1], 0.0))
    for method in angtri.METHODS:
        res = angtri.triangulate(f0, f1, R, t, method, max_error=th[0], min_parallax=th[1])
        errors, parallax = twoview._pair_angles(_kernels.SOA_KERNELS[method], f0, f1, R, t, ths)
        redo = (res.status == Status.BEHIND) | (res.status == Status.DEGENERATE)
        assert redo.sum() > 100 and (~redo).sum() > 3000
        np.testing.assert_array_equal(res.errors[redo], errors[redo])
        np.testing.assert_array_equal(res.parallax[redo], parallax[redo])
        tol = 1e-10 if method == "midpoint" else 1e-13   # (the midpoint's pairs: its own point)
        np.testing.assert_allclose(res.errors[~redo], errors[~redo], rtol=0, atol=tol)
        np.testing.assert_allclose(res.parallax[~redo], parallax[~redo], rtol=0, atol=tol)
        # large angles too: the rows kept include errors and parallax near pi/2 and beyond
        assert res.parallax[~redo].max() > 2.0


def test_vectorised_arctangent_against_extended_precision():
    """_geometry.atan2_pos (y >= 0) within 3 ulp of atan2 in extended
    precision over every octant and 24 decades, special values as numpy's."""
    from numba import njit
    from angtri._geometry import atan2_pos

    @njit
    def many(y, x):
        out = np.empty(len(y))
        for i in range(len(y)):
            out[i] = atan2_pos(y[i], x[i])
        return out

    rng = np.random.default_rng(0)
    n = 400_000
    ang = np.concatenate([rng.uniform(0, np.pi, n), 10.0 ** rng.uniform(-12, 0, n // 2),
                          np.pi - 10.0 ** rng.uniform(-12, 0, n // 2),
                          np.pi / 2 + rng.uniform(-1e-6, 1e-6, n // 4),
                          np.arctan(np.tan(np.pi / 8)) + rng.uniform(-1e-6, 1e-6, n // 4)])
    rad = 10.0 ** rng.uniform(-12, 12, len(ang))
    y, x = np.abs(np.sin(ang) * rad), np.cos(ang) * rad
    got = many(y, x)
    ref = np.arctan2(y.astype(np.longdouble), x.astype(np.longdouble))
    ulp = np.abs(got - ref) / np.spacing(np.abs(got))
    assert float(ulp.max()) <= 3.0
    special = np.array([[0, 0], [0, 1], [0, -1], [1, 0], [1, 1], [1, -1], [np.inf, 1],
                        [1, np.inf], [1, -np.inf], [0, np.nan], [np.nan, 1], [5e-324, 1]], float)
    np.testing.assert_array_equal(many(special[:, 0].copy(), special[:, 1].copy()),
                                  np.arctan2(special[:, 0], special[:, 1]))


# --- properties ---------------------------------------------------------------

def _problem(seed, n=50):
    rng = np.random.default_rng(seed)
    R = synthetic.random_rotation(rng)
    t = rng.normal(size=3)
    X0 = rng.normal(size=(n, 3)) * 2 + (0, 0, 3)
    X1 = X0 @ R.T + t
    f0 = synthetic.perturb(X0 / np.linalg.norm(X0, axis=1, keepdims=True), 5e-3, rng)
    f1 = synthetic.perturb(X1 / np.linalg.norm(X1, axis=1, keepdims=True), 5e-3, rng)
    return rng, f0, f1, R, t


def _same(a, b, Q=np.eye(3), scale=1.0):
    np.testing.assert_array_equal(a.status, b.status)
    ok = a.status != Status.DEGENERATE
    np.testing.assert_allclose(a.points[ok] @ Q.T * scale, b.points[ok], rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(a.errors[ok], b.errors[ok], atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), method=st.sampled_from(angtri.METHODS))
def test_common_rotation_of_both_cameras(seed, method):
    rng, f0, f1, R, t = _problem(seed)
    Q = synthetic.random_rotation(rng)
    a = angtri.triangulate(f0, f1, R, t, method, max_error=0.02)
    b = angtri.triangulate(f0 @ Q.T, f1 @ Q.T, Q @ R @ Q.T, Q @ t, method, max_error=0.02)
    _same(a, b, Q)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), method=st.sampled_from(("midpoint", "l2", "linf")))
def test_swapping_the_views(seed, method):
    _, f0, f1, R, t = _problem(seed)
    a = angtri.triangulate(f0, f1, R, t, method)
    b = angtri.triangulate(f1, f0, R.T, -R.T @ t, method)  # points in camera 0
    np.testing.assert_array_equal(a.status, b.status)
    ok = a.status != Status.DEGENERATE
    np.testing.assert_allclose((a.points[ok] - t) @ R, b.points[ok], rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(a.errors[ok], b.errors[ok][:, ::-1], atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), method=st.sampled_from(angtri.METHODS),
       s=st.floats(1e-3, 1e3))
def test_scaling_rays_and_baseline(seed, method, s):
    rng, f0, f1, R, t = _problem(seed)
    a = angtri.triangulate(f0, f1, R, t, method)
    b = angtri.triangulate(f0 * rng.uniform(0.1, 10, (len(f0), 1)),
                           f1 * rng.uniform(0.1, 10, (len(f1), 1)), R, t * s, method)
    _same(a, b, scale=s)


def test_l1_swap_agrees_in_cost():
    """L1 may pick either ray on ties, so compare its cost, not its point."""
    _, f0, f1, R, t = _problem(7, 500)
    a = angtri.triangulate(f0, f1, R, t, "l1")
    b = angtri.triangulate(f1, f0, R.T, -R.T @ t, "l1")
    np.testing.assert_allclose(a.errors.sum(1), b.errors.sum(1), atol=1e-12)
