"""report.html's 3-D view: its size at 100,000 points, the quantised
cloud against the points given, and a real headless browser (Debian's
chromium) that loads it without a console error and draws the points and
the cameras (a screenshot that differs from an empty scene's)."""
import base64
import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from angtri import report, view3d
from angtri.io import colmap
from tests.helpers import FIXTURES

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _scene():
    return colmap.read_model(FIXTURES / "pinhole_model")


def _data(fragment):
    return json.loads(re.search(r'<script type="application/json" id="view3d-data">(.*?)</script>', fragment,
                                re.S).group(1).replace("<\\/", "</"))


def test_cloud_round_trips_within_its_quantisation():
    s = _scene()
    frag = view3d.cloud_view(s.xyz, s.rgb, s.error, s)
    d = _data(frag)
    q = np.frombuffer(base64.b64decode(d["xyz"]), "<i2").reshape(-1, 3)
    X = np.array(d["lo"]) + (q.astype(np.float64) + 32768) * np.array(d["scale"])
    # the fixture's one point far off (its outlier) is left out of the view, and said
    lo, hi = np.percentile(s.xyz, [0.5, 99.5], axis=0)
    inside = ((s.xyz >= (lo + hi) / 2 - 0.75 * (hi - lo)) & (s.xyz <= (lo + hi) / 2 + 0.75 * (hi - lo))).all(1)
    assert d["n"] == inside.sum() == len(X) == s.num_points - 1 and "1 far points left out" in frag
    assert len(d["cams"]) == s.num_images
    assert np.abs(X - s.xyz[inside]).max() <= np.max(d["scale"])
    assert np.array_equal(np.frombuffer(base64.b64decode(d["rgb"]), np.uint8).reshape(-1, 3), s.rgb[inside])
    # the cameras: centre and cam_from_world rotation as the scene has them
    np.testing.assert_allclose(np.array([c[:3] for c in d["cams"]]), s.centres, atol=1e-6)
    np.testing.assert_allclose(np.array([c[3:12] for c in d["cams"]]).reshape(-1, 3, 3), s.rotations, atol=1e-6)


def test_adds_at_most_2_mb_at_100k_points():
    s = _scene()
    rng = np.random.default_rng(0)
    X = rng.normal(size=(100_000, 3)) * [5, 2, 8]
    frag = view3d.cloud_view(X, rng.integers(0, 256, (100_000, 3)), rng.uniform(0, 2, 100_000), s)
    assert _data(frag)["n"] >= 99_000   # all but the far tails
    assert len(frag.encode()) <= 2 * 2**20


def _page(tmp_path, name, fragment):
    path = tmp_path / f"{name}.html"
    report.write_html(path, "view", [("a", 1)], [], [], view=fragment)
    return path


def _chromium(*args):
    return subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr",
                           "--v=0", "--virtual-time-budget=5000", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (make install-test installs it)")
def test_loads_in_headless_chromium_and_draws(tmp_path):
    import cv2
    s = _scene()
    frag = view3d.cloud_view(s.xyz, s.rgb, s.error, s)
    full = _page(tmp_path, "full", frag)
    empty = _page(tmp_path, "empty", view3d.cloud_view(np.empty((0, 3)), np.empty((0, 3)), np.empty(0),
                                                       s.subset_tracks(np.zeros(s.num_points, bool))))
    p = _chromium("--dump-dom", full.as_uri())
    assert f'data-state="drawn {_data(frag)["n"]} points {s.num_images} cameras"' in p.stdout, p.stdout[-2000:]
    assert "CONSOLE" not in p.stderr, [ln for ln in p.stderr.splitlines() if "CONSOLE" in ln]
    shots = {}
    for page in (full, empty):
        out = tmp_path / f"{page.stem}.png"
        p = _chromium("--window-size=1100,800", f"--screenshot={out}", page.as_uri())
        assert out.is_file() and "CONSOLE" not in p.stderr, p.stderr[-2000:]
        shots[page.stem] = cv2.imread(str(out)).astype(np.int16)
    diff = np.abs(shots["full"] - shots["empty"]).max(2) > 40
    assert diff.sum() > 2000   # the points and the frusta, where the empty scene is white
