"""Report statistics and the per-image table against numpy and brute force."""
import numpy as np
import pytest

import angtri  # noqa: F401  (system zlib before pycolmap)
from angtri import report, synthetic


@pytest.mark.parametrize("case", ["uniform", "lognormal", "constant", "signed", "one", "ties",
                                  "non_finite", "zeros"])
def test_stats_equal_numpy(case):
    rng = np.random.default_rng(5)
    v = {"uniform": rng.random(200_001), "lognormal": rng.lognormal(0, 4, 100_000),
         "constant": np.full(1000, 3.5), "signed": rng.normal(size=12_345) * 1e-3,
         "one": np.array([2.0]), "ties": rng.integers(0, 5, 100_001).astype(float),
         "non_finite": np.concatenate([rng.random(999), [np.nan] * 10, [-np.inf, np.inf]]),
         "zeros": np.array([-0.0, 0.0, 0.0, -0.0, 1.0])}[case]
    f = v[np.isfinite(v)]
    s = report.stats(v, 2.0)
    assert s["n"] == f.size
    # the ranks are selected exactly, as numpy's median and percentile compute them
    assert s["median"] == 2.0 * np.median(f) and s["p90"] == 2.0 * np.percentile(f, 90)
    assert s["max"] == 2.0 * f.max()
    assert s["mean"] == pytest.approx(2.0 * f.mean(), rel=1e-12)
    for q in (0.0, 0.005, 0.5, 0.995, 1.0):   # the histograms' clipping bound
        assert report.quantile(v, q) == pytest.approx(np.quantile(f, q), rel=1e-14, abs=1e-300)


def test_stats_of_nothing():
    assert report.stats(np.array([np.nan, np.inf]))["n"] == 0
    assert report.stats([])["median"] is None
    assert report.quantile(np.array([np.nan]), 0.5) is None


def test_per_image_table_against_a_loop():
    scene, _ = synthetic.synthetic_model("pinhole", n_points=150, n_images=6, seed=2)
    rng = np.random.default_rng(0)
    m = scene.num_observations
    inlier = rng.random(m) < 0.8
    rep, ang = rng.random(m), rng.random(m) * 1e-3
    rep[::17] = np.nan
    _, _, rows = report.per_image_table(scene, inlier, rep, ang)
    assert len(rows) == len(set(scene.track_image))
    for name, n, k, d, e, a in rows:
        r = scene.track_image == scene.names.index(name)
        assert (n, k, d) == (r.sum(), (r & inlier).sum(), (r & ~inlier).sum())
        assert e == f"{np.nanmean(rep[r & inlier]):.3f}"
        assert a == f"{np.degrees(ang[r & inlier].mean()):.4f}"
    means = [float(e) for *_, e, _ in rows]
    assert means == sorted(means, reverse=True)


def test_scatter_draws_the_points_it_is_given():
    """Each circle of a log-scale scatter maps back (through the plot's own
    tick positions) to one of the finite, positive data points, each at most
    once; points with y <= 0 or NaN are left out and counted so."""
    import re
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=400), np.exp(rng.normal(size=400))
    y[::4] = 0.0
    y[1::10] = np.nan
    svg = report.scatter_svg(x, y, "t", "x", "y", colour=x, colour_label="x", logy=True)
    good = np.isfinite(y) & (y > 0)
    circles = np.array(re.findall(r'<circle cx="([-\d.]+)" cy="([-\d.]+)"', svg), float)
    t = np.array(re.findall(   # every tick: its line's start and its label
        r'<line x1="([-\d.]+)" y1="([-\d.]+)" x2="[-\d.]+" y2="[-\d.]+" stroke="#666"/><text[^>]*>([^<]+)</text>', svg),
        float)
    xt = t[t[:, 1] == t[0, 1]]                      # x ticks share their y1
    yt = t[t[:, 0] == report._L - 4]                # y ticks start at the left margin
    fx = np.polyfit(xt[:, 0], xt[:, 2], 1)          # pixel -> data, from the ticks
    fy = np.polyfit(yt[:, 1], yt[:, 2], 1)
    px, py = np.polyval(fx, circles[:, 0]), 10 ** np.polyval(fy, circles[:, 1])
    assert len(circles) > 0.9 * good.sum()
    d = np.abs(px[:, None] - x[None, good]) + np.abs(np.log10(py)[:, None] - np.log10(y[None, good]))
    assert d.min(1).max() < 0.05                    # every circle is one of the good points
    assert len(set(d.argmin(1))) == len(circles)    # and each at most once
    assert f"of {good.sum()} points" not in svg     # all of them fit under the subsample cap
    few = report.scatter_svg(x, y, "t", "x", "y", logy=True, max_points=50)
    assert f"50 of {good.sum()} points shown" in few and few.count("<circle") <= 50
