"""`angtri triangulate`: rendered multi-view sequences against the room's
ground truth (fisheye beyond 90 degrees, 360), a real model against its own
points, the written model against pycolmap, bad input, the cache."""
import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from angtri import synthetic
from tests.helpers import FIXTURES, cli, one_error_line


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


@pytest.mark.realdata
@pytest.mark.slow
def test_phone_video_beats_colmaps_point_triangulator(realdata, tmp_path):
    """The shared phone video (71 blurred frames, its SfM's poses), defaults:
    at least 1.5x the 6,475 points COLMAP's point_triangulator builds on the
    same poses and images, at no more than its 0.809 px mean error, no
    observation over 4 px, every error recomputed by pycolmap's projection;
    with --undistort, undistorted/ as the reference 3DGS loader reads it."""
    d = realdata / "phone_beer_video_colmap"
    if not d.is_dir():
        pytest.skip("no phone video")
    out = tmp_path / "out"
    p = run(d / "sparse" / "0", "--images", d / "images", "-o", out, "-q", "--undistort")
    assert p.returncode == 0, p.stderr
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert assert_undistorted(out, rec) < 0.01   # the crop to valid pixels leaves a few at the border
    errs = []
    for q in rec.points3D.values():
        for el in q.track.elements:
            im = rec.images[el.image_id]
            uv = rec.cameras[im.camera_id].img_from_cam(im.cam_from_world() * q.xyz)
            errs.append(np.linalg.norm(uv - im.points2D[el.point2D_idx].xy))
    errs = np.array(errs)
    assert rec.num_points3D() >= 1.5 * 6475
    assert errs.mean() <= 0.809 and errs.max() <= 4.0


def assert_undistorted(out, rec):
    """out/undistorted/ as the reference 3DGS loader reads it: sparse/0 with
    PINHOLE cameras only, each image at images/basename(name), the points
    of `rec` (out/sparse) with their ids and coordinates, each observation
    inside the undistorted image within COLMAP's 4 px of its point through
    the undistorted camera. Returns the fraction outside (a fisheye's view
    beyond the pinhole crop)."""
    import os
    und = pycolmap.Reconstruction(str(out / "undistorted" / "sparse" / "0"))
    assert {c.model.name for c in und.cameras.values()} <= {"PINHOLE", "SIMPLE_PINHOLE"}
    assert sorted(im.name for im in und.images.values()) == sorted(im.name for im in rec.images.values())
    for im in und.images.values():
        assert Path(os.path.join(out / "undistorted" / "images", os.path.basename(im.name))).is_file()
    assert sorted(und.point3D_ids()) == sorted(rec.point3D_ids())
    for i in rec.point3D_ids():
        assert np.array_equal(und.points3D[i].xyz, rec.points3D[i].xyz)
    errs, outside = [], 0
    for q in und.points3D.values():
        for el in q.track.elements:
            im = und.images[el.image_id]
            cam = und.cameras[im.camera_id]
            uv = cam.img_from_cam(im.cam_from_world() * q.xyz)
            if uv is None or not (0 <= uv[0] < cam.width and 0 <= uv[1] < cam.height):
                outside += 1   # a fisheye's view beyond the pinhole crop
            else:
                errs.append(np.linalg.norm(uv - im.points2D[el.point2D_idx].xy))
    assert len(errs) and np.max(errs) < 4.0
    return outside / (outside + len(errs))


def test_undistort_writes_what_pinhole_loaders_read(tmp_path):
    """The fisheye walk with --undistort: undistorted/ holds pinhole
    cameras, the images and the same points; a 360 camera, which has no
    pinhole view, is one line before any work."""
    fx = FIXTURES / "multiview_fisheye"
    out = tmp_path / "out"
    p = run(fx / "model", "--images", fx / "images", "-o", out, "--undistort")
    assert p.returncode == 0, p.stderr
    assert "undistorted/" in p.stdout
    assert_undistorted(out, pycolmap.Reconstruction(str(out / "sparse")))
    assert sorted(e.name for e in (out / "undistorted").iterdir()) == ["images", "sparse"]
    eq = FIXTURES / "multiview_equirect"
    p = run(eq / "model", "--images", eq / "images", "-o", tmp_path / "eq", "--undistort", "-q")
    assert "EQUIRECTANGULAR cameras have no pinhole undistortion" in one_error_line(p)
    assert not (tmp_path / "eq").exists()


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


def test_python_api_takes_and_gives_pycolmap_reconstructions():
    """A pycolmap.Reconstruction of the posed images (as hloc holds one) or
    the folder's path: the same model as from the Scene; to_pycolmap() gives
    it back as pycolmap reads it."""
    import angtri
    fx = FIXTURES / "multiview_fisheye"
    pairs = [("view0.jpg", "view1.jpg")]
    ref = angtri.triangulate_images(angtri.read_model(fx / "model", points=False), fx / "images", pairs=pairs)
    for given in (pycolmap.Reconstruction(str(fx / "model")), fx / "model"):
        res = angtri.triangulate_images(given, fx / "images", pairs=pairs)
        np.testing.assert_array_equal(res.scene.xyz, ref.scene.xyz)
    rec = ref.to_pycolmap()
    assert rec.num_points3D() == ref.scene.num_points and rec.num_reg_images() == 4
    got = np.array([rec.points3D[int(i)].xyz for i in ref.scene.point_ids])
    np.testing.assert_array_equal(got, ref.scene.xyz)
    with pytest.raises(TypeError, match="expected an angtri Scene, a pycolmap.Reconstruction"):
        angtri.triangulate_images([1, 2], fx / "images")


def test_worker_processes_give_the_same_model(monkeypatch):
    """The features in a worker process of their own and the pair stages on
    two (forced for a small scene), against all in this process: the same
    points, bit for bit, and the same counts."""
    import angtri
    from angtri import _pool, features, matches
    from angtri.commands import triangulate
    fx = FIXTURES / "multiview_fisheye"
    scene = angtri.read_model(fx / "model", points=False)
    here = triangulate.compute(scene, fx / "images", workers=1)
    monkeypatch.setattr(_pool, "MIN_ITEMS", 1)
    monkeypatch.setattr(features, "FEATURE_PROCESSES_FROM", 1)
    pools, start = [], _pool.Workers._start
    monkeypatch.setattr(_pool.Workers, "_start", lambda self: (pools.append(self.n), start(self)))
    there = triangulate.compute(scene, fx / "images", workers=2)
    assert here.scene.num_points >= 5000
    np.testing.assert_array_equal(here.scene.xyz, there.scene.xyz)
    assert here.stages == there.stages and there.options["workers"] == 2
    assert pools == [1, 2], pools   # features on one worker (its threads), pairs on two
    # where the match graph outweighs the idle workers' caches they go while it
    # is built, and the verification starts them again: the same model
    monkeypatch.setattr(matches, "WORKER_CACHE", 0)   # (where `matches.run` looks it up)
    pools.clear()
    again = triangulate.compute(scene, fx / "images", workers=2)
    np.testing.assert_array_equal(here.scene.xyz, again.scene.xyz)
    assert here.stages == again.stages
    assert pools == [1, 2, 2], pools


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
            # 512x512 frames: SIFT's input enlarged by features.UPSAMPLE_MAX, not pair's x2
            assert f[im.name].attrs["upsample"] == pytest.approx(2 ** 0.5)
    with h5py.File(cache / "matches.h5", "r") as f:
        m = f["view0.jpg"]["view1.jpg"]["matches0"][()]
        assert m.dtype == np.int32 and (m >= 0).sum() > 1000


def _pairs_file(tmp_path, text):
    f = tmp_path / "pairs.txt"
    f.write_text(text + "\n")
    return f


# --- poses from nerfstudio, LLFF, NeuS/IDR, instant-ngp ---------------------------------------------------------------------

def _points_by_id(sparse):
    rec = pycolmap.Reconstruction(str(sparse))
    return np.array([rec.points3D[i].xyz for i in sorted(rec.point3D_ids())])


def test_transforms_json_gives_the_colmap_models_points(tmp_path):
    """The rendered sequence as a COLMAP model and as a transforms.json (its
    poses written by the OpenGL convention from pycolmap's): the same
    points; sparse_pc.ply holds them with their colours, and the json copy
    points at the images from the output folder, ply_file_path set."""
    import open3d as o3d
    from tests.io.test_nerfstudio import transforms_from_model
    fx = FIXTURES / "multiview_fisheye"
    path = transforms_from_model(fx / "model", fx / "images", tmp_path / "data")
    p = run(fx / "model", "--images", fx / "images", "-o", tmp_path / "colmap", "-q")
    assert p.returncode == 0, p.stderr
    out = tmp_path / "ns"
    p = run(path.parent, "-o", out)
    assert p.returncode == 0, p.stderr
    assert "sparse_pc.ply, transforms.json" in p.stdout
    a, b = _points_by_id(tmp_path / "colmap" / "sparse"), _points_by_id(out / "sparse")
    assert len(a) >= 5000 and abs(len(a) - len(b)) <= 0.001 * len(a)
    if len(a) == len(b):
        assert np.abs(a - b).max() < 1e-3
    _, rel, _ = room_errors(fx, out)
    assert np.median(rel) <= 0.005
    pc = o3d.io.read_point_cloud(str(out / "sparse_pc.ply"))
    np.testing.assert_allclose(np.asarray(pc.points), b, atol=1e-5 * np.abs(b).max())
    ply = o3d.io.read_point_cloud(str(out / "points.ply"))
    np.testing.assert_array_equal(np.asarray(pc.colors), np.asarray(ply.colors))
    copy = json.loads((out / "transforms.json").read_text())
    assert copy["ply_file_path"] == "sparse_pc.ply"
    src = json.loads(path.read_text())
    for f0, f1 in zip(src["frames"], copy["frames"]):
        assert (out / f1["file_path"]).resolve() == (path.parent / f0["file_path"]).resolve()
        assert f1["transform_matrix"] == f0["transform_matrix"]


def test_transforms_json_with_downscaled_images(tmp_path):
    """nerfstudio's layout: the json for full-size frames, their half-size
    copies in images_2/ given by --images: intrinsics scaled (and said), the
    points on the room's walls."""
    import cv2
    from tests.io.test_nerfstudio import transforms_from_model
    fx = FIXTURES / "multiview_fisheye"
    data = tmp_path / "data"
    (data / "images_2").mkdir(parents=True)
    for f in (fx / "images").iterdir():
        img = cv2.imread(str(f))
        cv2.imwrite(str(data / "images_2" / f.name), cv2.resize(img, (256, 256), interpolation=cv2.INTER_AREA))
    path = transforms_from_model(fx / "model", fx / "images", data, scale=1)
    # the json names images/ (absent): the frames come from --images
    src = json.loads(path.read_text())
    for fr in src["frames"]:
        fr["file_path"] = "images/" + Path(fr["file_path"]).name
    path.write_text(json.dumps(src))
    out = tmp_path / "out"
    p = run(path, "--images", data / "images_2", "-o", out)
    assert p.returncode == 0, p.stderr
    assert "note: images are 1/2 of transforms.json's 512x512: intrinsics scaled to 256x256" in p.stdout
    rec, rel, _ = room_errors(fx, out)
    assert rec.num_points3D() >= 1000 and np.median(rel) <= 0.01
    cam = next(iter(rec.cameras.values()))
    assert (cam.width, cam.height) == (256, 256) and np.allclose(cam.params[:4], [70, 70, 128, 128])
    # the full-size frames are absent: the copy names the ones read, with their intrinsics
    copy = json.loads((out / "transforms.json").read_text())
    for fr in copy["frames"]:
        assert (out / fr["file_path"]).resolve().parent == (data / "images_2").resolve()
        assert (fr["w"], fr["h"], fr["fl_x"], fr["cx"]) == (256, 256, 70.0, 128.0)
    # a size that is no whole fraction of the json's: one line, nothing written
    cv2.imwrite(str(data / "images_2" / "view1.jpg"), np.zeros((200, 200, 3), np.uint8))
    p = run(path, "--images", data / "images_2", "-o", tmp_path / "bad", "-q")
    assert "frame 1: the image is 200x200, the json says 512x512" in one_error_line(p)
    assert not (tmp_path / "bad").exists()


def test_sparse_names_join_as_splatting_loaders_do(tmp_path):
    """nerfstudio's dataset layout (transforms.json beside images/, file
    paths `images/...`): sparse/ names each image relative to images/, so
    the documented joins find every file: gsplat's and nerfstudio's colmap
    parsers (DATA/images/NAME), the reference 3DGS loader
    (DATA/images/basename(NAME))."""
    import os
    from tests.io.test_nerfstudio import transforms_from_model
    fx = FIXTURES / "multiview_fisheye"
    data = tmp_path / "data"
    shutil.copytree(fx / "images", data / "images")
    path = transforms_from_model(fx / "model", data / "images", data)
    assert json.loads(path.read_text())["frames"][0]["file_path"].startswith("images/")
    p = run(path, "-o", data / "out", "-q")
    assert p.returncode == 0, p.stderr
    rec = pycolmap.Reconstruction(str(data / "out" / "sparse"))
    names = [im.name for im in rec.images.values()]
    assert len(names) == 4
    for name in names:
        assert (data / "images" / name).is_file()                        # gsplat, nerfstudio
        assert Path(os.path.join(data / "images", os.path.basename(name))).is_file()   # 3DGS


FORMAT_FILES = ("poses_bounds.npy", "cameras_sphere.npz", "transforms_ngp.json")


@pytest.fixture(scope="module")
def pinhole_from_colmap(tmp_path_factory):
    fx = FIXTURES / "multiview_pinhole"
    out = tmp_path_factory.mktemp("colmap") / "out"
    p = run(fx / "model", "--images", fx / "images", "-o", out, "-q")
    assert p.returncode == 0, p.stderr
    return out


@pytest.mark.parametrize("name", FORMAT_FILES)
def test_every_pose_format_gives_the_colmap_models_points(tmp_path, pinhole_from_colmap, name):
    """LLFF, NeuS/IDR and instant-ngp files of the pinhole walk (written from
    its COLMAP model by their documented layouts): the same points as from
    the model, on the room's walls; NeuS's --normalised cloud is the points
    in scale_mat's frame."""
    import open3d as o3d
    fx = FIXTURES / "multiview_pinhole"
    out = tmp_path / "out"
    args = ["--normalised"] if name.endswith(".npz") else []
    p = run(fx / name, "-o", out, *args)
    assert p.returncode == 0, p.stderr
    a, b = _points_by_id(pinhole_from_colmap / "sparse"), _points_by_id(out / "sparse")
    assert len(a) >= 1000 and abs(len(a) - len(b)) <= 0.001 * len(a)
    if len(a) == len(b):   # poses equal to 1e-16; refinement stops within its tolerance
        assert np.abs(a - b).max() < 1e-5 * np.abs(a).max()
    _, rel, _ = room_errors(fx, out)
    assert np.median(rel) <= 0.005
    if args:
        assert "points_normalised.ply" in p.stdout
        S = np.diag([1.8, 1.8, 1.8, 1.0])
        S[:3, 3] = (0.05, -0.1, 0.1)
        ply = o3d.io.read_point_cloud(str(out / "points.ply"))
        X = np.asarray(ply.points)
        Y = np.asarray(o3d.io.read_point_cloud(str(out / "points_normalised.ply")).points)
        np.testing.assert_allclose(Y * 1.8 + S[:3, 3], X, atol=1e-9 * np.abs(X).max())
    else:
        assert not (out / "points_normalised.ply").exists()


def test_normalised_needs_a_scale_mat(tmp_path):
    fx = FIXTURES / "multiview_pinhole"
    p = run(fx / "poses_bounds.npy", "-o", tmp_path / "o", "--normalised", "-q")
    assert "--normalised needs a NeuS/IDR cameras npz" in one_error_line(p) and not (tmp_path / "o").exists()


@pytest.mark.parametrize("scores", [True, False])
def test_hloc_features_and_matches_give_angtris_model(tmp_path, scores):
    """hloc's layout, written from angtri's own run (its features.h5 and
    matches.h5 of the pinhole walk): keypoints in hloc's pixels with float16
    descriptors, matches0 int16, half of the pairs stored in the other
    order, with and without scores. The model from them is angtri's own
    model: about as many points, on the same spots, on the room's walls."""
    import h5py
    from scipy.spatial import cKDTree
    from tests.io.test_hloc import write_hloc_features, write_hloc_matches
    fx = FIXTURES / "multiview_pinhole"
    names = [f"view{k}.jpg" for k in range(4)]
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    pf = _pairs_file(tmp_path, "\n".join(f"{a} {b}" for a, b in pairs))
    own = tmp_path / "own"
    p = run(fx / "model", "--images", fx / "images", "--pairs", pf, "--cache", tmp_path / "cache", "-o", own, "-q")
    assert p.returncode == 0, p.stderr
    kp, desc, m = {}, {}, {}
    with h5py.File(tmp_path / "cache" / "features.h5", "r") as f:
        for n in names:
            kp[n], desc[n] = f[n]["keypoints"][()], f[n]["descriptors"][()].astype(np.float32) / 255
    with h5py.File(tmp_path / "cache" / "matches.h5", "r") as f:
        for a, b in pairs:
            mm = f[a][b]["matches0"][()]
            i0 = np.flatnonzero(mm >= 0)
            m[(a, b)] = (i0, mm[i0], f[a][b]["matching_scores0"][()][i0], len(kp[a]), len(kp[b]))
    write_hloc_features(tmp_path / "feats-sift.h5", kp, desc, {n: (480, 360) for n in names})
    write_hloc_matches(tmp_path / "matches-nn.h5", m, scores=scores, reverse=pairs[::2])
    out = tmp_path / "hloc"
    p = run(fx / "model", "--images", fx / "images", "--pairs", pf, "--features", tmp_path / "feats-sift.h5",
            "--matches", tmp_path / "matches-nn.h5", "-o", out)
    assert p.returncode == 0, p.stderr
    a, b = _points_by_id(own / "sparse"), _points_by_id(out / "sparse")
    assert 0.9 * len(a) <= len(b) <= 1.1 * len(a)
    dist, _ = cKDTree(a).query(b)
    assert np.median(dist) < 1e-4 * np.abs(a).max()
    _, rel, _ = room_errors(fx, out)
    assert np.median(rel) <= 0.005 and np.percentile(rel, 99) <= 0.05


def test_hloc_files_go_together(tmp_path):
    fx = FIXTURES / "multiview_pinhole"
    pf = _pairs_file(tmp_path, "view0.jpg view1.jpg")
    (tmp_path / "f.h5").write_bytes(b"")
    for args, message in (((), "hloc's files go together"), (("--pairs", pf), "hloc's files go together"),
                          (("--pairs", pf, "--matches", tmp_path / "m.h5"), "not an HDF5 file (hloc's features.h5)"),
                          (("--features", "surf"), "must be one of sift, orb, akaze, brisk or hloc")):
        extra = ("--features", tmp_path / "f.h5") if args[:1] != ("--features",) else ()
        p = run(fx / "model", "--images", fx / "images", *extra, *args, "-o", tmp_path / "o", "-q")
        assert p.returncode != 0 and message in p.stderr, p.stderr
        assert not (tmp_path / "o").exists()


def test_colmap_model_needs_images(tmp_path):
    fx = FIXTURES / "multiview_fisheye"
    p = run(fx / "model", "-o", tmp_path / "o", "-q")
    assert "needs --images" in one_error_line(p) and not (tmp_path / "o").exists()


