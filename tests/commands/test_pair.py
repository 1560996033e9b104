"""`angtri pair` against ground-truth geometry: Middlebury disparity,
Fountain-P11 cameras, the Lund door model, and rendered fisheye / 360 pairs."""
import json

import numpy as np
import open3d as o3d
import pytest

from angtri import datasets, synthetic
from tests.helpers import FIXTURES, cli


def run(*args):
    return cli("pair", *args)


def points(out):
    pcd = o3d.t.io.read_point_cloud(str(out / "points.ply"))
    return {k: pcd.point[k].numpy() for k in ("positions", "colors", "error", "parallax", "u0", "v0")}


# correct points (relative depth error <= 5%) of angtri 0.1's matcher, issue 9's table
MIDDLEBURY = {"Adirondack": 819, "ArtL": 192, "Jadeplant": 404, "Piano": 826, "Pipes": 1200,
              "Playroom": 853, "Recycle": 305, "Shelves": 618, "Vintage": 1165}


def _middlebury_run(realdata, tmp_path, name, img1=None, rotate=None):
    d = realdata / "middlebury2014_Q" / name
    if not d.is_dir():
        pytest.skip(f"{d} not found")
    sc = datasets.middlebury(d)
    pose = datasets.middlebury_pose(sc, tmp_path / "pose.json")
    if rotate is not None:  # camera 1 turned by a pure rotation: x1' = Rw x1
        P = json.loads(pose.read_text())
        P["R"], P["t"] = rotate.tolist(), (rotate @ np.array(P["t"])).tolist()
        pose.write_text(json.dumps(P))
    out = tmp_path / "out"
    p = run(d / "im0.png", img1 or d / "im1.png", "--pose", pose, "-o", out, "-q")
    assert p.returncode == 0, p.stderr
    pts = points(out)
    rel = datasets.middlebury_depth_error(sc, pts["positions"], pts["u0"].ravel(), pts["v0"].ravel())
    return sc, pts, rel[np.isfinite(rel)], json.loads((out / "report.json").read_text())


@pytest.mark.realdata
@pytest.mark.slow
@pytest.mark.parametrize("name", MIDDLEBURY)
def test_middlebury_depth_against_ground_truth_disparity(realdata, tmp_path, name):
    sc, pts, rel, rep = _middlebury_run(realdata, tmp_path, name)
    assert np.mean(rel > 0.05) <= 0.01           # issue 9: gross <= 1%,
    assert np.median(rel) <= 0.003               # median <= 0.3%,
    assert (rel <= 0.05).sum() >= 2 * MIDDLEBURY[name]   # twice the correct points
    X, u = pts["positions"], pts["u0"].ravel()
    K0 = sc["K0"]  # the point lies on the keypoint's ray of camera 0
    np.testing.assert_allclose(X[:, 0] / X[:, 2] * K0[0, 0] + K0[0, 2] + 0.5, u, atol=0.5)
    c = rep["counts"]
    assert c["kept"] == len(X) == c["stages"]["depth_support"]
    stages = [v for k, v in c["stages"].items() if k not in ("keypoints", "candidates")]
    assert stages == sorted(stages, reverse=True)
    assert sum(c["removed_by_stage"].values()) == c["stages"]["mutual"] - c["kept"]


@pytest.mark.realdata
@pytest.mark.slow
def test_non_rectified_pair_keeps_the_ground_truth(realdata, tmp_path):
    """Image 1 warped by a pure rotation of its camera (a homography for a
    pinhole), the pose rotated with it: the ground truth stays exact, and the
    matcher must find as good points off the rectified geometry."""
    import cv2
    d = realdata / "middlebury2014_Q" / "Adirondack"
    if not d.is_dir():
        pytest.skip(f"{d} not found")
    sc = datasets.middlebury(d)
    Rw = synthetic.rotation(np.radians([3.0, -5.0, 4.0]))
    K1 = sc["K1"]  # Middlebury convention: pixel centres at integers, as OpenCV's warp
    img = cv2.imread(str(d / "im1.png"))
    warped = cv2.warpPerspective(img, K1 @ Rw @ np.linalg.inv(K1), (img.shape[1], img.shape[0]),
                                 flags=cv2.INTER_CUBIC)
    cv2.imwrite(str(tmp_path / "im1_rot.png"), warped)
    _, pts, rel, _ = _middlebury_run(realdata, tmp_path, "Adirondack", tmp_path / "im1_rot.png", Rw)
    assert len(rel) >= 1500
    assert np.mean(rel > 0.05) <= 0.01 and np.median(rel) <= 0.003


def _fountain_camera(d, i):
    v = np.array((d / "gt_dense_cameras" / f"{i:04d}.jpg.camera").read_text().split(), float)
    K, Rwc, C = v[:9].reshape(3, 3), v[12:21].reshape(3, 3), v[21:24]
    U, _, Vt = np.linalg.svd(Rwc)  # printed to 6 digits: back onto SO(3)
    R = (U @ Vt).T
    return K, R, -R @ C


def _fountain_pose(d, a, b, path):
    K, R0, t0 = _fountain_camera(d, a)
    _, R1, t1 = _fountain_camera(d, b)
    R = R1 @ R0.T
    cam = {"model": "PINHOLE", "width": 3072, "height": 2048,
           "params": [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]}
    path.write_text(json.dumps({"camera0": cam, "R": R.tolist(), "t": (t1 - R @ t0).tolist()}))
    return path


@pytest.mark.realdata
@pytest.mark.slow
def test_fountain_pairs_agree_with_each_other(realdata, tmp_path):
    """Two pairs sharing image 4, each with its own ground-truth pose, must put
    a keypoint of image 4 at the same 3D point."""
    d = realdata / "strecha_fountain-P11"
    res = []
    for other in (5, 6):
        out = tmp_path / f"out{other}"
        p = run(d / "images" / "0004.jpg", d / "images" / f"{other:04d}.jpg",
                "--pose", _fountain_pose(d, 4, other, tmp_path / f"p{other}.json"), "-o", out, "-q")
        assert p.returncode == 0, p.stderr
        res.append(points(out))
        assert len(res[-1]["positions"]) >= 2000
    key = [{(round(float(u), 3), round(float(v), 3)): x for u, v, x in
            zip(r["u0"].ravel(), r["v0"].ravel(), r["positions"])} for r in res]
    common = sorted(set(key[0]) & set(key[1]))
    assert len(common) >= 500
    a, b = (np.array([k[c] for c in common]) for k in key)
    rel = np.linalg.norm(a - b, axis=1) / np.linalg.norm(a, axis=1)
    assert np.median(rel) < 0.005


@pytest.mark.realdata
@pytest.mark.slow
def test_lund_model_pair_lands_on_the_model(realdata, tmp_path):
    from scipy.spatial import cKDTree
    import pycolmap
    d = realdata / "lund_door_colmap"
    model = d / "colmap_ground_truth"
    out = tmp_path / "out"
    p = run(d / "images" / "DSC_0003.JPG", d / "images" / "DSC_0005.JPG", "--model", model, "-o", out, "-q")
    assert p.returncode == 0, p.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["frame"] == "world"
    X = points(out)["positions"]
    rec = pycolmap.Reconstruction()
    rec.read_text(str(model))
    ref = np.array([q.xyz for q in rec.points3D.values()])
    dist, _ = cKDTree(ref).query(X)
    extent = np.linalg.norm(np.percentile(ref, 95, 0) - np.percentile(ref, 5, 0))
    assert len(X) >= 1000
    assert np.median(dist) < 0.005 * extent


def room_depth_error(fixture, out):
    """Points of a rendered pair (camera 0 frame) and their relative depth
    error against the room's walls along the same ray from camera 0."""
    scene = json.loads((fixture / "scene.json").read_text())
    R0, t0 = (np.array(scene["cam0_from_world"][k]) for k in ("R", "t"))
    X0 = points(out)["positions"]
    c0 = -R0.T @ t0
    v = (X0 - t0) @ R0 - c0
    dist = np.linalg.norm(v, axis=1)
    truth, _ = synthetic.room_hit(np.broadcast_to(c0, v.shape), v / dist[:, None],
                                  np.array(scene["room_half_size"]))
    return X0, np.abs(dist - truth) / truth


@pytest.mark.parametrize("kind", ["fisheye", "equirect"])
def test_rendered_wide_angle_pair(tmp_path, kind):
    d = FIXTURES / f"pair_{kind}"
    out = tmp_path / "out"
    p = run(d / "image0.jpg", d / "image1.jpg", "--pose", d / "pose.json", "-o", out, "-q")
    assert p.returncode == 0, p.stderr
    X0, rel = room_depth_error(d, out)
    off_axis = np.degrees(np.arctan2(np.linalg.norm(X0[:, :2], axis=1), X0[:, 2]))
    assert len(X0) >= 1000
    assert np.median(rel) < 0.01 and np.mean(rel > 0.05) <= 0.01   # issue 9: gross <= 1%
    back = off_axis > 90
    assert back.sum() >= 200
    assert np.median(rel[back]) < 0.01


# --- bad input -------------------------------------------------------------

def _pose(tmp_path, **changes):
    """The fisheye fixture's pose.json with some keys changed."""
    d = json.loads((FIXTURES / "pair_fisheye" / "pose.json").read_text())
    for k, v in changes.items():
        if k.startswith("camera0_"):
            d["camera0"][k[len("camera0_"):]] = v
        else:
            d[k] = v
    p = tmp_path / "pose.json"
    p.write_text(json.dumps(d))  # NaN is written as NaN, which json reads back
    return p


def _file(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


BAD = {  # case: tmp_path -> (image0 or None, pose or None)
    "missing image": lambda tp: (tp / "nope.jpg", None),
    "not an image": lambda tp: (_file(tp, "x.jpg", "hello"), None),
    "malformed json": lambda tp: (None, _file(tp, "pose.json", "{camera0: ")),
    "R not a rotation": lambda tp: (None, _pose(tp, R=[[1, 0, 0], [0, 1, 0], [0, 0, 1.001]])),
    "R a reflection": lambda tp: (None, _pose(tp, R=[[1, 0, 0], [0, 1, 0], [0, 0, -1]])),
    "t zero": lambda tp: (None, _pose(tp, t=[0, 0, 0])),
    "t not finite": lambda tp: (None, _pose(tp, t=[float("nan"), 0, 0])),
    "unknown camera model": lambda tp: (None, _pose(tp, camera0_model="PINHOLE_9000")),
    "wrong number of params": lambda tp: (None, _pose(tp, camera0_params=[100.0, 100.0, 256.0])),
    "image size not the camera's": lambda tp: (None, _pose(tp, camera0_width=640)),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_fails_cleanly(tmp_path, case):
    image, pose = BAD[case](tmp_path)
    d = FIXTURES / "pair_fisheye"
    out = tmp_path / "out"
    p = run(image or d / "image0.jpg", d / "image1.jpg", "--pose", pose or d / "pose.json",
            "-o", out)
    assert p.returncode != 0
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("angtri: error:"), p.stderr
    assert "Traceback" not in p.stderr
    assert not out.exists()


def test_help_lists_the_options():
    p = run("--help")
    assert p.returncode == 0
    for opt in ("--pose", "--model", "--method", "--features", "--max-error", "--min-parallax",
                "--overwrite", "--output", "x1 = R x0 + t"):
        assert opt in p.stdout


def test_non_empty_output_is_refused_and_kept(tmp_path):
    d = FIXTURES / "pair_fisheye"
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    p = run(d / "image0.jpg", d / "image1.jpg", "--pose", d / "pose.json", "-o", out)
    assert p.returncode != 0 and "--overwrite" in p.stderr
    assert [f.name for f in out.iterdir()] == ["keep.txt"]
    p = run(d / "image0.jpg", d / "image1.jpg", "--pose", d / "pose.json", "-o", out, "--overwrite", "-q")
    assert p.returncode == 1 and [f.name for f in out.iterdir()] == ["keep.txt"]
    (out / "keep.txt").unlink()
    for flags in ((), ("--overwrite",)):
        p = run(d / "image0.jpg", d / "image1.jpg", "--pose", d / "pose.json", "-o", out, "-q", *flags)
        assert p.returncode == 0, p.stderr
    assert sorted(f.name for f in out.iterdir()) == [".angtri-output", "points.ply", "report.html",
                                                       "report.json"]


@pytest.mark.parametrize("features", ["orb", "akaze", "brisk"])
def test_other_detectors(tmp_path, features):
    d = FIXTURES / "pair_fisheye"
    out = tmp_path / "out"
    p = run(d / "image0.jpg", d / "image1.jpg", "--pose", d / "pose.json", "-o", out, "-q",
            "--features", features)
    assert p.returncode == 0, p.stderr
    X0, rel = room_depth_error(d, out)
    assert len(X0) >= 150   # the verified matcher keeps fewer of these coarser keypoints
    assert np.median(rel) < 0.03
