"""Posed images from every format: each fixture file to the same Scene as
the COLMAP model pycolmap reads, detection by content (not by name), one
image folder the names are relative to, one-line errors."""
import json
import shutil

import numpy as np
import pycolmap
import pytest

from angtri.io.colmap import ModelError
from angtri.io.posed import detect, read_posed
from tests.helpers import FIXTURES

FX = FIXTURES / "multiview_pinhole"
FILES = {"llff": "poses_bounds.npy", "neus": "cameras_sphere.npz", "transforms": "transforms_ngp.json"}


def _same_as_model(scene):
    rec = pycolmap.Reconstruction(str(FX / "model"))
    by_name = {im.name: im for im in rec.images.values()}
    assert sorted(scene.names) == sorted(by_name)
    for k, name in enumerate(scene.names):
        R, t = scene.pose(k)
        M = by_name[name].cam_from_world().matrix()
        assert np.abs(R - M[:, :3]).max() < 1e-12 and np.abs(t - M[:, 3]).max() < 1e-12
        f, cx, cy = rec.cameras[by_name[name].camera_id].params
        cam = scene.camera(k)
        fx, fy, px, py = (cam.params[0], cam.params[0], *cam.params[1:]) if len(cam.params) == 3 else cam.params
        assert (cam.width, cam.height) == (480, 360) and np.allclose([fx, fy, px, py], [f, f, cx, cy], rtol=1e-12)


@pytest.mark.parametrize("fmt", sorted(FILES))
def test_each_format_reads_the_same_scene(fmt):
    posed = read_posed(FX / FILES[fmt])
    assert posed.format == fmt and posed.notes == []
    _same_as_model(posed.scene)
    assert posed.image_root.resolve() == (FX / "images").resolve()
    # names relative to the image folder: a COLMAP loader's join finds every file
    assert all((posed.image_root / n).resolve() == p.resolve() for n, p in zip(posed.scene.names, posed.paths))


def test_instant_ngp_focal_from_camera_angle():
    d = json.loads((FX / "transforms_ngp.json").read_text())
    assert "fl_x" not in d and "w" not in d and "camera_model" not in d and "aabb_scale" in d
    assert d["frames"][0]["file_path"].startswith("./images/")


@pytest.mark.parametrize("fmt", sorted(FILES))
def test_detected_by_content_not_by_name(tmp_path, fmt):
    shutil.copytree(FX / "images", tmp_path / "images")
    renamed = tmp_path / "poses.dat"
    shutil.copy(FX / FILES[fmt], renamed)
    assert detect(renamed) == (fmt, renamed)
    if fmt != "transforms":   # the formats whose images folder is fixed: found beside the file
        _same_as_model(read_posed(renamed).scene)


def test_folders_by_what_they_hold(tmp_path):
    assert detect(FX / "model")[0] == "colmap"
    with pytest.raises(ModelError, match="a COLMAP model needs --images"):
        read_posed(FX / "model")
    posed = read_posed(FX / "model", FX / "images")
    assert posed.format == "colmap" and posed.paths is None
    _same_as_model(posed.scene)
    for fmt in ("llff", "neus"):
        d = tmp_path / fmt
        shutil.copytree(FX / "images", d / "images")
        shutil.copy(FX / FILES[fmt], d / FILES[fmt])
        assert detect(d) == (fmt, d / FILES[fmt])
    with pytest.raises(ModelError, match="holds no posed images angtri reads") as e:
        detect(FX / "images")
    assert "\n" not in str(e.value)


def test_junk_is_one_line_error(tmp_path):
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00\x01 not a pose file")
    with pytest.raises(ModelError, match="not a transforms.json, a poses_bounds.npy nor a NeuS/IDR cameras npz"):
        read_posed(junk)
    with pytest.raises(ModelError, match="no such file or folder"):
        read_posed(tmp_path / "missing")
