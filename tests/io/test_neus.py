"""NeuS/IDR cameras npz: world_mat_i against pycolmap's projection (NeuS's
integer pixel centres), the RQ decomposition against known K, R, t, the
scale_mat normalisation, bad files."""
import shutil

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from angtri.io import neus
from angtri.io.colmap import ModelError
from tests.helpers import FIXTURES

FX = FIXTURES / "multiview_pinhole"


def test_world_mats_project_as_pycolmap_does():
    """Independent of the reader: P @ X of the fixture's world_mat_i is
    pycolmap's projection of X less half a pixel (NeuS's pixel (0, 0) is
    the top-left pixel's centre, COLMAP's (0.5, 0.5))."""
    rec = pycolmap.Reconstruction(str(FX / "model"))
    ims = sorted(rec.images.values(), key=lambda i: i.name)
    X = np.random.default_rng(0).uniform(-1, 1, (50, 3)) * [1.5, 1.0, 1.0]
    with np.load(FX / "cameras_sphere.npz") as z:
        for k, im in enumerate(ims):
            P = z[f"world_mat_{k}"]
            x = (P[:3, :3] @ X.T + P[:3, 3:]).T
            Xc = (im.cam_from_world().matrix() @ np.c_[X, np.ones(len(X))].T).T
            front = Xc[:, 2] > 0.1
            ref = rec.cameras[im.camera_id].img_from_cam(Xc[front])
            assert np.abs(x[front, :2] / x[front, 2:] - (ref - 0.5)).max() < 1e-9


def test_reads_the_colmap_poses_and_camera():
    from tests.io.test_posed import _same_as_model
    scene, files, notes, norm = neus.read_neus(FX)
    assert notes == [] and scene.names == sorted(scene.names) == [f.name for f in files]
    _same_as_model(scene)   # poses within 1e-12, f, f, cx, cy within 1e-12 relative
    assert all(scene.camera(k).model_name == "PINHOLE" for k in range(scene.num_images))
    # the normalisation: world = S @ normalised
    S = np.diag([1.8, 1.8, 1.8, 1.0])
    S[:3, 3] = (0.05, -0.1, 0.1)
    X = np.random.default_rng(1).normal(size=(10, 3))
    assert np.allclose(norm.scale_mat, S) and np.allclose(S[:3, :3] @ norm.to_normalised(X).T + S[:3, 3:], X.T)


def test_decompose_recovers_known_k_r_t():
    rng = np.random.default_rng(3)
    for _ in range(20):
        K = np.array([[rng.uniform(200, 3000), rng.uniform(-1e-3, 1e-3), rng.uniform(100, 900)],
                      [0, rng.uniform(200, 3000), rng.uniform(100, 900)], [0, 0, 1]])
        R = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
        t = rng.normal(size=3) * 3
        for scale in (rng.uniform(0.01, 100), -rng.uniform(0.01, 100)):   # P is known up to any scale
            Kd, Rd, td = neus.decompose(scale * K @ np.c_[R, t])
            assert np.allclose(Kd, K, rtol=1e-9, atol=1e-9) and np.allclose(Rd, R, atol=1e-12)
            assert np.allclose(td, t, atol=1e-9) and np.linalg.det(Rd) > 0


def _npz(tmp_path, **edits):
    shutil.copytree(FX / "images", tmp_path / "image")
    with np.load(FX / "cameras_sphere.npz") as z:
        d = {k: z[k] for k in z.files}
    for k, v in edits.items():
        if v is None:
            d.pop(k)
        else:
            d[k] = v
    np.savez(tmp_path / "cameras.npz", **d)
    return tmp_path / "cameras.npz"


def test_idr_layout_and_missing_scale_mat(tmp_path):
    path = _npz(tmp_path, **{f"scale_mat_{k}": None for k in range(4)})
    scene, files, notes, norm = neus.read_neus(tmp_path)   # the folder: cameras.npz, image/
    assert norm is None and files[0] == tmp_path / "image" / "view0.jpg" and path.is_file()


@pytest.mark.parametrize("edits, message", [
    ({"world_mat_2": None}, "world_mat_i must be numbered 0..N-1 without gaps"),
    ({"world_mat_4": np.eye(4)}, "5 cameras .*, but .* holds 4 images"),
    ({"world_mat_1": np.ones((2, 2))}, "world_mat_1: must be a 4x4 \\(or 3x4\\) matrix"),
    ({"world_mat_1": np.diag([1.0, 1.0, 0.0, 1.0])}, "world_mat_1: not a camera's projection"),
    ({"world_mat_0": np.array([[300.0, 30, 240, 0], [0, 300, 180, 0], [0, 0, 1, 0], [0, 0, 0, 1]])},
     "world_mat_0: K has a skew of 30"),
    ({"scale_mat_0": np.zeros((4, 4))}, "scale_mat_0 must be an invertible 4x4 matrix"),
])
def test_bad_files_are_one_line_errors(tmp_path, edits, message):
    path = _npz(tmp_path, **edits)
    with pytest.raises(ModelError, match=message) as e:
        neus.read_neus(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)


@pytest.mark.realdata
@pytest.mark.slow
def test_real_capture_as_neus_gives_the_colmap_points(realdata, tmp_path):
    """Fountain-P11's ground-truth cameras (Strecha's K, R, C: pixel centres
    at whole numbers, as NeuS/IDR count them) written as a NeuS/IDR capture
    (world_mat_i = K [R | t] scaled per image, image/ beside it) and as a
    COLMAP model (K plus half a pixel): the same cameras and poses, and the
    same points from three of its real 3072x2048 photographs."""
    from angtri.scene import Camera, Scene, quaternion_from_rotation
    from angtri.io import colmap
    from tests.commands.test_pair import _fountain_camera
    from tests.commands.test_triangulate import _points_by_id, run
    d = realdata / "strecha_fountain-P11"
    if not d.is_dir():
        pytest.skip("no Fountain-P11")
    frames = [3, 4, 5]
    (tmp_path / "cap" / "image").mkdir(parents=True)
    mats, cams, R, t = {}, {}, [], []
    for k, i in enumerate(frames):
        K, Ri, ti = _fountain_camera(d, i)
        shutil.copy(d / "images" / f"{i:04d}.jpg", tmp_path / "cap" / "image" / f"{i:04d}.jpg")
        P = np.eye(4)
        P[:3] = (0.5 + k) * K @ np.c_[Ri, ti]
        mats[f"world_mat_{k}"], mats[f"scale_mat_{k}"] = P, np.diag([4.0, 4.0, 4.0, 1.0])
        cams[k + 1] = Camera(k + 1, "PINHOLE", 3072, 2048, np.array([K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]))
        R.append(Ri)
        t.append(ti)
    np.savez(tmp_path / "cap" / "cameras_sphere.npz", **mats)
    model = tmp_path / "model"
    model.mkdir()
    names = [f"{i:04d}.jpg" for i in frames]
    ref = Scene.from_poses(cams, [1, 2, 3], names, [1, 2, 3], quaternion_from_rotation(np.array(R)), np.array(t))
    colmap.write_model(ref, model)
    scene, files, notes, norm = neus.read_neus(tmp_path / "cap")
    for k in range(3):
        np.testing.assert_allclose(scene.camera(k).params, ref.camera(k).params, rtol=1e-9)
        np.testing.assert_allclose(scene.pose(k)[0], ref.pose(k)[0], atol=1e-9)
        c, c0 = -scene.pose(k)[0].T @ scene.pose(k)[1], -ref.pose(k)[0].T @ ref.pose(k)[1]
        assert np.linalg.norm(c - c0) <= 1e-6 * np.linalg.norm(c0)
    a_out, b_out = tmp_path / "a", tmp_path / "b"
    assert run(model, "--images", tmp_path / "cap" / "image", "-o", a_out, "-q").returncode == 0
    assert run(tmp_path / "cap", "-o", b_out, "-q").returncode == 0
    a, b = _points_by_id(a_out / "sparse"), _points_by_id(b_out / "sparse")
    assert len(a) >= 5000 and abs(len(a) - len(b)) <= 0.001 * len(a)
    if len(a) == len(b):
        assert np.abs(a - b).max() <= 1e-5 * np.abs(a).max()
