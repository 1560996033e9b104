"""`angtri evaluate`: the baselines against their own definitions, and the
paper's optimality claim on the full synthetic protocol (quick size)."""
import json

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from angtri import evaluate as ev
from angtri import synthetic
from tests.helpers import cli


def _problems(config, n, d, sigma, seed=0):
    p = synthetic.paper_problem(config, n, d, sigma, np.random.default_rng(seed))
    return ev.Problems(p["u0"], p["u1"], synthetic.K, *p["poses"], X=p["X"])


def _epipolar_residual(P, a, b):
    F = P.fundamental()
    h0, h1 = np.column_stack([a, np.ones(len(a))]), np.column_stack([b, np.ones(len(b))])
    # |u1^T F u0| over the product of the line normals' lengths: a distance in pixels
    return np.abs(np.einsum("ni,ij,nj->n", h1, F, h0)) / np.linalg.norm((h0 @ F.T)[:, :2], axis=1)


def brute_force_pixel_l2(P, i):
    """min over the pencil of epipolar planes of d0^2 + d1^2 (pixels)."""
    (R0, t0), (R1, t1) = P.poses
    c0, c1 = -R0.T @ t0, -R1.T @ t1
    base = (c1 - c0) / np.linalg.norm(c1 - c0)
    a = np.cross(base, [0.3, 0.5, 0.8])
    a /= np.linalg.norm(a)
    b = np.cross(base, a)
    u = [np.append(P.u0[i], 1), np.append(P.u1[i], 1)]

    def cost(phi):
        n = np.cos(phi) * a + np.sin(phi) * b       # plane through both centres
        s = 0.0
        for (R, _), K, uk in zip(P.poses, P.Ks, u):
            line = np.linalg.inv(K).T @ (R @ n)
            s += (line @ uk) ** 2 / (line[0] ** 2 + line[1] ** 2)
        return s
    grid = np.linspace(0, np.pi, 2001)
    vals = np.array([cost(p) for p in grid])
    best = np.inf
    for k in np.argsort(vals)[:4]:
        r = minimize_scalar(cost, bounds=(grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]),
                            method="bounded", options={"xatol": 1e-13})
        best = min(best, r.fun, vals[k])
    return best


@pytest.mark.parametrize("method", ["hs_l2", "lindstrom"])
@pytest.mark.parametrize("config", synthetic.CONFIGS)
def test_pixel_l2_baselines_are_optimal_and_epipolar(method, config):
    P = _problems(config, 25, 4.0, 4.0, seed=1)
    F = P.fundamental()
    a, b = ev.hartley_sturm(P.u0, P.u1, F) if method == "hs_l2" else ev.niter2(P.u0, P.u1, F)
    ok = np.isfinite(a).all(1)
    assert ok.mean() >= 0.9
    assert _epipolar_residual(P, a[ok], b[ok]).max() < 1e-9
    cost = ((a - P.u0) ** 2).sum(1) + ((b - P.u1) ** 2).sum(1)
    # niter2 reaches the optimum to ~1e-12. cv2.correctMatches solves a
    # degree-6 polynomial that is ill-conditioned when the epipoles lie in
    # the images (forward motion): there we measured up to 3.4e-4 relative
    # excess cost (and failures on ~4% of problems, isolated as NaN).
    tol = 1e-9 if method == "lindstrom" else (1e-3 if config == "forward" else 1e-6)
    for i in np.flatnonzero(ok):
        best = brute_force_pixel_l2(P, i)
        assert best * (1 - 1e-9) - 1e-12 <= cost[i] <= best * (1 + tol) + 1e-12, (i, cost[i], best)
    # the 3D point reprojects onto the corrected pixels
    X = ev.points(P, method)
    _, px = ev.errors(P, X)
    np.testing.assert_allclose(px[ok, 0], np.linalg.norm(a - P.u0, axis=1)[ok], atol=1e-6)


def test_dlt_is_exact_without_noise_and_matches_a_numpy_dlt():
    P = _problems("orbital", 200, 2.0, 1e-9)
    P0 = _problems("orbital", 200, 2.0, 1.0)
    X = ev.points(P, "dlt")
    np.testing.assert_allclose(X, P.X, rtol=1e-6, atol=1e-6)
    Y = ev.points(P0, "dlt")
    M = [K @ np.column_stack(pose) for K, pose in zip(P0.Ks, P0.poses)]
    for i in range(0, 200, 17):
        A = np.stack([u[0] * m[2] - m[0] for u, m in ((P0.u0[i], M[0]), (P0.u1[i], M[1]))]
                     + [u[1] * m[2] - m[1] for u, m in ((P0.u0[i], M[0]), (P0.u1[i], M[1]))])
        h = np.linalg.svd(A)[2][-1]
        np.testing.assert_allclose(Y[i], h[:3] / h[3], rtol=1e-6)


def test_errors_are_measured_on_the_returned_point():
    import cv2
    P = _problems("lateral", 100, 8.0, 2.0)
    X = ev.points(P, "l1")
    th, px = ev.errors(P, X)
    assert np.all(th.min(1) < 1e-9)  # L1 moves one ray only
    for k, ((R, t), K, u, f) in enumerate(zip(P.poses, P.Ks, (P.u0, P.u1), (P.f0, P.f1))):
        uv = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, None)[0].reshape(-1, 2)
        np.testing.assert_allclose(px[:, k], np.linalg.norm(uv - u, axis=1), rtol=1e-7, atol=1e-9)
        v = X @ R.T + t
        cos = np.abs((v * f).sum(1)) / np.linalg.norm(v, axis=1) / np.linalg.norm(f, axis=1)
        np.testing.assert_allclose(th[:, k], np.arccos(np.minimum(cos, 1)), atol=1e-7)


def test_lowest_counts_ties_for_every_method():
    w = ev.lowest({"a": np.array([1.0, 2.0, np.nan]), "b": np.array([1.0 + 1e-13, 1.0, 3.0])})
    assert list(w["a"]) == [True, False, False]
    assert list(w["b"]) == [True, True, True]


def test_evaluate_quick_reproduces_the_paper(tmp_path, monkeypatch):
    out = tmp_path / "ev"
    monkeypatch.setenv("ANGTRI_REALDATA", str(tmp_path / "none"))
    p = cli("evaluate", "--quick", "-o", out, "-q")
    assert p.returncode == 0, p.stderr
    r = json.loads((out / "evaluation.json").read_text())
    assert r["problems"] >= 100_000
    assert set(r["optimality"]) == set(ev.CRITERIA)
    for m, c in ev.OWN_CRITERION.items():
        pct = r["optimality"][c][m]
        assert pct >= 99.99, f"{m} lowest in {c} on {pct}% only; cases: {r['not_lowest_in_own_criterion'][m][:5]}"
    # no baseline beats an angular method in its own criterion
    for c in ("theta_l1", "theta_linf"):
        assert all(r["optimality"][c][m] < 0.1 for m in ("midpoint", "dlt", "hs_l2", "lindstrom"))
    assert set(r["speed"]) == set(ev.METHODS) and r["relative_speed"]["midpoint"] == 1.0
    # angtri's kernels are far faster than the image-space optimal baselines
    assert r["speed"]["l1"] > 10 * r["speed"]["hs_l2"]
    svg = (out / "fig5.svg").read_text()
    assert svg.startswith("<svg") and svg.count("<polyline") == 2 * len(ev.METHODS)
    t2, t3 = (out / "table2.md").read_text(), (out / "table3.md").read_text()
    assert "| θ0 + θ1 |" in t2 and "| l1 |" in t3
    acc = r["accuracy"]
    for m in ev.METHODS:  # discarding low parallax never makes the median worse
        assert acc[m]["median_rel_3d_error_after_discarding_5pct_lowest_parallax"] <= acc[m]["median_rel_3d_error"]


@pytest.mark.realdata
def test_real_data_problems(realdata):
    sets = ev.merton_problems(realdata / "oxford_merton_college_I")
    assert [n for n, _ in sets] == ["merton_12", "merton_23", "merton_13"]
    for name, P in sets:
        tally = ev.Tally()
        ev.evaluate_problems(P, tally, name)
        assert tally.n > 300
        for m, c in ev.OWN_CRITERION.items():
            assert tally.percent()[c][m] == 100.0, (name, m, tally.misses[m][:3])
        # the provided cameras explain the corners: sub-pixel reprojection
        _, px = ev.errors(P, ev.points(P, "l2"))
        assert np.median(px) < 0.5


@pytest.mark.realdata
def test_fountain_matches_as_problems(realdata):
    [(name, P)] = ev.fountain_problems(realdata / "strecha_fountain-P11")
    assert name == "fountain_0405" and len(P) >= 2000
    tally = ev.Tally()
    ev.evaluate_problems(P, tally, name)
    for m, c in ev.OWN_CRITERION.items():
        assert tally.percent()[c][m] >= 99.99, (m, tally.misses[m][:3])
    _, px = ev.errors(P, ev.points(P, "l1"))
    assert np.median(px.max(1)) < 1.0   # matches agree with the ground-truth cameras
