"""LLFF's poses_bounds.npy: the fixture's rows against pycolmap's poses by
LLFF's documented layout (its loader's own turn into OpenGL axes), the
focal length of downscaled copies, bad files."""
import shutil

import cv2
import numpy as np
import pycolmap
import pytest

from angtri.io import llff
from angtri.io.colmap import ModelError
from tests.helpers import FIXTURES

FX = FIXTURES / "multiview_pinhole"


def _by_name():
    rec = pycolmap.Reconstruction(str(FX / "model"))
    return rec, {im.name: im for im in rec.images.values()}


def test_rows_are_llffs_layout_of_the_colmap_poses():
    """Independent of the reader: LLFF's loader turns [down, right, back]
    into OpenGL's [right, up, back] as poses[:, 1], -poses[:, 0], poses[:, 2];
    that camera-to-world must be pycolmap's pose in the OpenGL convention."""
    rows = np.load(FX / llff.POSES)
    rec, by_name = _by_name()
    names = sorted(by_name)
    assert rows.shape == (len(names), 17)
    for row, name in zip(rows, names):
        m = row[:15].reshape(3, 5)
        gl = np.stack([m[:, 1], -m[:, 0], m[:, 2]], axis=1)
        M = by_name[name].cam_from_world().matrix()
        assert np.allclose(gl, M[:, :3].T @ np.diag([1.0, -1.0, -1.0]), atol=1e-12)
        assert np.allclose(m[:, 3], -M[:, :3].T @ M[:, 3], atol=1e-12)
        cam = rec.cameras[by_name[name].camera_id]
        assert list(m[:, 4]) == [cam.height, cam.width, cam.params[0]]


def test_reads_the_colmap_poses_and_camera():
    scene, files, notes = llff.read_llff(FX)
    rec, by_name = _by_name()
    assert notes == [] and [f.name for f in files] == scene.names == sorted(by_name)
    for k, name in enumerate(scene.names):
        R, t = scene.pose(k)
        M = by_name[name].cam_from_world().matrix()
        assert np.abs(R - M[:, :3]).max() < 1e-12 and np.abs(t - M[:, 3]).max() < 1e-12
        ref = rec.cameras[by_name[name].camera_id]
        cam = scene.camera(k)
        # one focal length; principal point at (w/2, h/2) in COLMAP's pixels, as the model has it
        assert cam.model_name == "SIMPLE_PINHOLE" and np.allclose(cam.params, ref.params, rtol=1e-15)


def test_downscaled_copy_scales_the_focal_length(tmp_path):
    shutil.copy(FX / llff.POSES, tmp_path / llff.POSES)
    (tmp_path / "images_2").mkdir()
    for f in sorted((FX / "images").iterdir()):
        img = cv2.imread(str(f))
        cv2.imwrite(str(tmp_path / "images_2" / f.name), cv2.resize(img, (240, 180), interpolation=cv2.INTER_AREA))
    scene, files, notes = llff.read_llff(tmp_path / llff.POSES, images=tmp_path / "images_2")
    assert notes == ["images are 240x180, LLFF's hwf says 480x360: focal scaled by 0.5"]
    cam = scene.camera(0)
    assert (cam.width, cam.height) == (240, 180) and np.allclose(cam.params, [130.0, 120.0, 90.0])
    with pytest.raises(ModelError, match=r"no such image folder \(LLFF's images/ beside poses_bounds.npy\)"):
        llff.read_llff(tmp_path)   # no images/ beside it


@pytest.mark.parametrize("edit, message", [
    (lambda a: a[:, :15], r"must be an \(N, 17\) array of poses and bounds, is \(4, 15\)"),
    (lambda a: a[:3], "3 poses, but .* holds 4 images"),
    (lambda a: np.where(np.arange(17) == 0, 2.0, a), "row 0: its \\[down, right, back\\] columns are not a rotation"),
    (lambda a: np.where(np.arange(17) == 14, -1.0, a), "row 0: height, width and focal must be positive"),
    (lambda a: np.where(np.arange(17) == 9, 500.0, a), "row 0: view0.jpg is 480x360, the poses say 500x360"),
    (lambda a: np.where(np.arange(17) == 3, np.nan, a), "holds a number that is not finite"),
])
def test_bad_files_are_one_line_errors(tmp_path, edit, message):
    shutil.copytree(FX / "images", tmp_path / "images")
    np.save(tmp_path / llff.POSES, edit(np.load(FX / llff.POSES)))
    with pytest.raises(ModelError, match=message) as e:
        llff.read_llff(tmp_path)
    assert "\n" not in str(e.value) and str(tmp_path / llff.POSES) in str(e.value)
