"""`angtri triangulate`: rendered multi-view sequences against the room's
ground truth (fisheye beyond 90 degrees, 360), a real model against its own
points, the written model against pycolmap, tracks, pairs and bad input."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pycolmap
import pytest

from angtri import synthetic
from angtri.multiview import build_tracks, read_pairs, view_overlap
from conftest import FIXTURES


def run(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "angtri", "triangulate", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def room_errors(fixture, out):
    """Relative 3D error of every written point: its distance from the first
    observing camera against the distance to the wall along the same ray."""
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    half = np.array(json.loads((fixture / "scene.json").read_text())["room_half_size"])
    pts = list(rec.points3D.values())
    X = np.array([p.xyz for p in pts])
    ims = [rec.images[p.track.elements[0].image_id] for p in pts]
    C = np.array([im.projection_center() for im in ims])
    v = X - C
    d = np.linalg.norm(v, axis=1)
    truth, _ = synthetic.room_hit(C, v / d[:, None], half)
    # off-axis angle of each point in its first camera
    xc = np.array([im.cam_from_world() * x for im, x in zip(ims, X)])
    off = np.degrees(np.arctan2(np.linalg.norm(xc[:, :2], axis=1), xc[:, 2]))
    return rec, np.abs(d - truth) / truth, off


@pytest.mark.parametrize("kind", ["fisheye", "equirect"])
def test_rendered_sequence_against_ground_truth(tmp_path, kind):
    fx = FIXTURES / f"multiview_{kind}"
    out = tmp_path / "out"
    p = run(fx / "model", "--images", fx / "images", "-o", out, "-q")
    assert p.returncode == 0, p.stderr
    rec, rel, off = room_errors(fx, out)
    assert rec.num_points3D() >= 5000
    assert np.median(rel) <= 0.005            # issue 10: median 3D error <= 0.5% of depth
    assert np.mean(rel > 0.05) <= 0.01
    assert (off > 90).sum() >= 500            # beyond a pinhole's reach
    assert np.median(rel[off > 90]) <= 0.006
    lengths = np.array([p.track.length() for p in rec.points3D.values()])
    assert (lengths == 2).any() and (lengths >= 3).any()    # two-view tracks kept
    rep = json.loads((out / "report.json").read_text())
    assert rep["counts"]["kept"] == rec.num_points3D()
    assert rep["pairs"]["matched"] == 6
    # every image's keypoints are its points2D, no keypoint twice in a track
    for name, n in rep["keypoints_per_image"].items():
        im = next(i for i in rec.images.values() if i.name == name)
        assert im.num_points2D() == n
    for p_ in rec.points3D.values():
        ids = [e.image_id for e in p_.track.elements]
        assert len(ids) == len(set(ids))


def test_cameras_and_poses_are_bit_identical(tmp_path):
    fx = FIXTURES / "multiview_fisheye"
    binary = tmp_path / "bin"
    binary.mkdir()
    pycolmap.Reconstruction(str(fx / "model")).write_binary(str(binary))
    from concurrent.futures import ThreadPoolExecutor
    models = (fx / "model", binary)
    with ThreadPoolExecutor(2) as pool:   # the text and the binary model at once
        runs = list(pool.map(lambda m: run(m, "--images", fx / "images", "-o",
                                           tmp_path / f"out-{m.name}", "-q"), models))
    for model, p in zip(models, runs):
        out = tmp_path / f"out-{model.name}"
        assert p.returncode == 0, p.stderr
        a, b = pycolmap.Reconstruction(str(model)), pycolmap.Reconstruction(str(out / "sparse"))
        assert sorted(a.images) == sorted(b.images)
        for i in a.images:
            assert np.array_equal(a.images[i].cam_from_world().matrix(), b.images[i].cam_from_world().matrix())
        for c in a.cameras:
            assert a.cameras[c].model == b.cameras[c].model
            assert np.array_equal(a.cameras[c].params, b.cameras[c].params)
    for f in ("rigs.bin", "frames.bin"):   # a binary model's rigs and frames: byte for byte
        assert (binary / f).read_bytes() == (tmp_path / "out-bin" / "sparse" / f).read_bytes()


@pytest.mark.realdata
def test_real_model_lands_on_its_own_points(realdata, tmp_path):
    """Four Lund door images with the model's poses, every pair: points near
    the model's own (COLMAP's) points, low reprojection error in the model's
    SIMPLE_RADIAL camera."""
    from scipy.spatial import cKDTree
    d = realdata / "lund_door_colmap"
    names = ["DSC_0003.JPG", "DSC_0004.JPG", "DSC_0005.JPG", "DSC_0006.JPG"]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("\n".join(f"{a} {b}" for i, a in enumerate(names) for b in names[i + 1:]) + "\n")
    out = tmp_path / "out"
    p = run(d / "colmap_ground_truth", "--images", d / "images", "--pairs", pairs, "-o", out, "-q")
    assert p.returncode == 0, p.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["pairs"]["matched"] == 6
    assert rep["reprojection_error_px"]["mean"] < 0.3
    got = pycolmap.Reconstruction(str(out / "sparse"))
    ref = pycolmap.Reconstruction(str(d / "colmap_ground_truth"))
    X = np.array([q.xyz for q in got.points3D.values()])
    R = np.array([q.xyz for q in ref.points3D.values()])
    dist, _ = cKDTree(R).query(X)
    extent = np.linalg.norm(np.percentile(R, 95, 0) - np.percentile(R, 5, 0))
    assert len(X) >= 5000
    assert np.median(dist) < 0.005 * extent


def test_tracks_never_hold_two_keypoints_of_one_image():
    # images 0, 1, 2; a0-b0 and b0-c0 are good, a1-c0 (worse) would put a0
    # and a1 into one track: refused, the track splits there.
    matches = [(0, [0], 1, [0], [0.1]), (1, [0], 2, [0], [0.2]), (0, [1], 2, [0], [0.9])]
    ptr, img, kp, refused = build_tracks([2, 1, 1], matches)
    assert refused == 1
    tracks = {tuple(zip(img[ptr[k]:ptr[k + 1]], kp[ptr[k]:ptr[k + 1]])) for k in range(len(ptr) - 1)}
    assert tracks == {((0, 0), (1, 0), (2, 0))}
    # the same matches, the bad one first: it wins, the later clash is refused
    matches[2] = (0, [1], 2, [0], [0.0])
    ptr, img, kp, refused = build_tracks([2, 1, 1], matches)
    tracks = {tuple(zip(img[ptr[k]:ptr[k + 1]], kp[ptr[k]:ptr[k + 1]])) for k in range(len(ptr) - 1)}
    assert refused == 1 and tracks == {((0, 1), (2, 0)), ((0, 0), (1, 0))}


def test_view_overlap_any_camera_model():
    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 500.0, 640, 480)
    ahead = synthetic.look_at(np.array([0.0, 0, 0]), (0, 0, 5))
    beside = synthetic.look_at(np.array([1.0, 0, 0]), (1, 0, 5))
    behind = synthetic.look_at(np.array([0.5, 0, 0]), (0.5, 0, -5))
    ov = view_overlap([cam, cam, cam], [ahead, beside, behind])
    assert ov[0, 1] > 0.3 and ov[0, 2] == 0 and ov[1, 2] == 0
    sphere = pycolmap.Camera.create_from_model_name(1, "EQUIRECTANGULAR", 1.0, 1024, 512)
    sphere.params = [1024.0, 512.0]
    ov = view_overlap([cam, sphere], [ahead, behind])  # a 360 camera sees everything
    assert ov[0, 1] > 0.4


def test_pairs_file_names_are_checked(tmp_path):
    f = tmp_path / "pairs.txt"
    f.write_text("view0.jpg view1.jpg\n# comment\nview1.jpg view3.jpg\n")
    assert read_pairs(f, ["view0.jpg", "view1.jpg", "view2.jpg", "view3.jpg"]) == [(0, 1), (1, 3)]


def _bad(tmp_path):
    fx = FIXTURES / "multiview_fisheye"
    cases = {}
    imgs = tmp_path / "imgs_missing"
    shutil.copytree(fx / "images", imgs)
    (imgs / "view2.jpg").unlink()
    cases["an image missing"] = (fx / "model", imgs, None)
    imgs = tmp_path / "imgs_broken"
    shutil.copytree(fx / "images", imgs)
    (imgs / "view1.jpg").write_bytes(b"not a jpeg at all")
    cases["an image unreadable"] = (fx / "model", imgs, None)
    imgs = tmp_path / "imgs_size"
    shutil.copytree(fx / "images", imgs)
    import cv2
    cv2.imwrite(str(imgs / "view1.jpg"), np.zeros((100, 120, 3), np.uint8))
    cases["an image of another size"] = (fx / "model", imgs, None)
    one = tmp_path / "one_image"
    shutil.copytree(fx / "model", one)
    lines = (one / "images.txt").read_text().split("\n")
    (one / "images.txt").write_text("\n".join(lines[:2]) + "\n")
    cases["one posed image"] = (one, fx / "images", None)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("view0.jpg nosuch.jpg\n")
    cases["pairs file names an unknown image"] = (fx / "model", fx / "images", pairs)
    cases["no image folder"] = (fx / "model", tmp_path / "nope", None)
    return cases


def test_bad_input_fails_cleanly(tmp_path):
    for name, (model, images, pairs) in _bad(tmp_path).items():
        out = tmp_path / "out"
        args = [model, "--images", images, "-o", out, "-q"] + (["--pairs", pairs] if pairs else [])
        p = run(*args, timeout=120)
        assert p.returncode == 1, (name, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("angtri: error:"), (name, p.stderr)
        assert not out.exists(), name


def test_python_api_matches_the_command(tmp_path):
    import angtri
    fx = FIXTURES / "multiview_fisheye"
    rec = pycolmap.Reconstruction(str(fx / "model"))
    res = angtri.triangulate_images(rec, fx / "images", pairs=[("view0.jpg", "view1.jpg")])
    assert len(res.points) >= 1000 and res.pairs == [(0, 1)]
    assert set(np.unique(res.image_ids)) <= {1, 2}
    p = run(fx / "model", "--images", fx / "images", "-o", tmp_path / "o", "-q",
            "--pairs", _pairs_file(tmp_path, "view0.jpg view1.jpg"))
    assert p.returncode == 0, p.stderr
    got = pycolmap.Reconstruction(str(tmp_path / "o" / "sparse"))
    X = np.array([q.xyz for q in got.points3D.values()])
    np.testing.assert_allclose(np.sort(X[:, 0]), np.sort(res.points[:, 0]), atol=1e-9)


def _pairs_file(tmp_path, text):
    f = tmp_path / "pairs.txt"
    f.write_text(text + "\n")
    return f


def test_pairs_from_poses_beyond_twenty_images():
    """30 cameras along a line, all looking ahead: every image gets partners
    (at most PAIRS_PER_IMAGE of its own choosing), its neighbours among them,
    and cameras looking away from each other are never paired."""
    from angtri.multiview import PAIRS_PER_IMAGE, select_pairs
    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 500.0, 640, 480)
    poses = [synthetic.look_at(np.array([0.3 * k, 0, 0]), (0.3 * k, 0, 10)) for k in range(30)]
    poses.append(synthetic.look_at(np.array([4.5, 0, 0]), (4.5, 0, -10)))   # faces the other way
    pairs, how = select_pairs([cam] * len(poses), poses)
    assert "view overlap" in how
    partners = {i: set() for i in range(len(poses))}
    for a, b in pairs:
        partners[a].add(b)
        partners[b].add(a)
    for k in range(30):
        assert {k - 1, k + 1} & set(range(30)) <= partners[k]
    assert not partners[30]
    assert len(pairs) <= 30 * PAIRS_PER_IMAGE
