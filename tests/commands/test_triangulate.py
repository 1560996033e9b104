"""`angtri triangulate`: rendered multi-view sequences against the room's
ground truth (fisheye beyond 90 degrees, 360), a real model against its own
points, the written model against pycolmap, bad input, the cache."""
import json
import shutil

import numpy as np
import pycolmap
import pytest

from angtri import synthetic
from tests.helpers import FIXTURES, cli


def run(*args):
    return cli("triangulate", *args)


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
    models = (fx / "model", binary)
    runs = [run(m, "--images", fx / "images", "-o", tmp_path / f"out-{m.name}", "-q") for m in models]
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
@pytest.mark.slow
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
        p = run(*args)
        assert p.returncode == 1, (name, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("angtri: error:"), (name, p.stderr)
        assert not out.exists(), name


def test_python_api_matches_the_command(tmp_path):
    import angtri
    fx = FIXTURES / "multiview_fisheye"
    scene = angtri.read_model(fx / "model", points=False)
    res = angtri.triangulate_images(scene, fx / "images", pairs=[("view0.jpg", "view1.jpg")])
    assert res.scene.num_points >= 1000 and res.pairs == [(0, 1)]
    assert set(np.unique(res.scene.track_image)) <= {0, 1}
    p = run(fx / "model", "--images", fx / "images", "-o", tmp_path / "o", "-q",
            "--pairs", _pairs_file(tmp_path, "view0.jpg view1.jpg"))
    assert p.returncode == 0, p.stderr
    got = pycolmap.Reconstruction(str(tmp_path / "o" / "sparse"))
    X = np.array([got.points3D[i].xyz for i in sorted(got.point3D_ids())])
    np.testing.assert_array_equal(X, res.scene.xyz)


def test_cache_reused_gives_the_same_model(tmp_path):
    """--cache keeps features.h5 and matches.h5 (hloc's layout: pycolmap-free
    readers see keypoints in hloc's pixel convention); a second run with the
    same folder reads them instead of computing, and writes the same model."""
    import h5py
    fx = FIXTURES / "multiview_fisheye"
    cache = tmp_path / "cache"
    outs = []
    for k in range(2):
        out = tmp_path / f"o{k}"
        p = run(fx / "model", "--images", fx / "images", "-o", out, "-q", "--cache", cache)
        assert p.returncode == 0, p.stderr
        outs.append(json.loads((out / "report.json").read_text()))
    assert outs[1]["timing_s"]["features"] < 0.5 * outs[0]["timing_s"]["features"]
    assert outs[1]["timing_s"]["match"] < 0.5 * outs[0]["timing_s"]["match"]
    assert outs[0]["matches_by_stage"] == outs[1]["matches_by_stage"]
    for f in ("points3D.bin", "images.bin"):
        assert (tmp_path / "o0" / "sparse" / f).read_bytes() == (tmp_path / "o1" / "sparse" / f).read_bytes()
    rec = pycolmap.Reconstruction(str(tmp_path / "o0" / "sparse"))
    with h5py.File(cache / "features.h5", "r") as f:
        for im in rec.images.values():
            kp = f[im.name]["keypoints"][()]
            np.testing.assert_array_equal(kp + 0.5, np.array([p.xy for p in im.points2D]))
            assert f[im.name]["descriptors"].shape == (128, len(kp))
    with h5py.File(cache / "matches.h5", "r") as f:
        m = f["view0.jpg"]["view1.jpg"]["matches0"][()]
        assert m.dtype == np.int32 and (m >= 0).sum() > 1000


def _pairs_file(tmp_path, text):
    f = tmp_path / "pairs.txt"
    f.write_text(text + "\n")
    return f
