"""nerfstudio's transforms.json: poses against pycolmap's (OpenGL camera-to-world
from its documented convention), intrinsics, downscaled images, bad files, the
image-size headers against OpenCV."""
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from angtri.io import nerfstudio
from angtri.io.colmap import ModelError
from tests.helpers import FIXTURES

GL = np.diag([1.0, -1.0, -1.0])


def transforms_from_model(model, images, folder, scale=1, **extra):
    """A transforms.json in `folder` for the COLMAP model's posed images
    (file paths relative to `folder`), written from pycolmap's poses by the
    OpenGL convention; the json's w, h and intrinsics `scale` times the
    images' (nerfstudio's downscaled copies)."""
    rec = pycolmap.Reconstruction(str(model))
    cam = next(iter(rec.cameras.values()))
    frames = []
    for im in sorted(rec.images.values(), key=lambda i: i.name):
        M = im.cam_from_world().matrix()
        c2w = np.eye(4)
        c2w[:3, :3] = M[:, :3].T @ GL
        c2w[:3, 3] = -M[:, :3].T @ M[:, 3]
        frames.append({"file_path": os.path.relpath(Path(images) / im.name, folder), "transform_matrix": c2w.tolist()})
    p = [float(v) * (scale if k < 4 else 1) for k, v in enumerate(cam.params)]
    model_name = cam.model.name
    d = {"w": cam.width * scale, "h": cam.height * scale, "fl_x": p[0], "fl_y": p[1], "cx": p[2], "cy": p[3]}
    if model_name == "OPENCV_FISHEYE":
        d.update(camera_model="OPENCV_FISHEYE", k1=p[4], k2=p[5], k3=p[6], k4=p[7])
    elif model_name == "PINHOLE":
        d.update(camera_model="PINHOLE")
    else:
        raise ValueError(model_name)
    d.update(extra, frames=frames)
    Path(folder).mkdir(parents=True, exist_ok=True)
    (Path(folder) / "transforms.json").write_text(json.dumps(d))
    return Path(folder) / "transforms.json"


def test_poses_and_cameras_as_pycolmap_has_them(tmp_path):
    fx = FIXTURES / "multiview_fisheye"
    path = transforms_from_model(fx / "model", fx / "images", tmp_path / "data")
    for where in (path, path.parent):       # the file or its folder
        tf = nerfstudio.read_transforms(where)
        rec = pycolmap.Reconstruction(str(fx / "model"))
        assert tf.notes == [] and len(tf.scene.cameras) == 1
        by_name = {im.name: im for im in rec.images.values()}
        assert sorted(tf.scene.names) == sorted(by_name)
        for k, name in enumerate(tf.scene.names):
            R, t = tf.scene.pose(k)
            M = by_name[name].cam_from_world().matrix()
            assert np.abs(R - M[:, :3]).max() < 1e-12 and np.abs(t - M[:, 3]).max() < 1e-12
            assert tf.paths[k].resolve() == (fx / "images" / name).resolve()
        cam, ref = tf.scene.camera(0), next(iter(rec.cameras.values()))
        assert cam.model_name == "OPENCV_FISHEYE" and np.array_equal(cam.params, ref.params)


def test_downscaled_images_scale_the_intrinsics(tmp_path):
    fx = FIXTURES / "multiview_fisheye"
    path = transforms_from_model(fx / "model", fx / "images", tmp_path / "data", scale=4)
    tf = nerfstudio.read_transforms(path)
    ref = next(iter(pycolmap.Reconstruction(str(fx / "model")).cameras.values()))
    assert tf.notes == ["images are 1/4 of transforms.json's 2048x2048: intrinsics scaled to 512x512"]
    assert np.allclose(tf.scene.camera(0).params, ref.params, rtol=1e-15)
    # and a size that is no whole fraction: one line naming the frame
    bad = transforms_from_model(fx / "model", fx / "images", tmp_path / "bad", scale=1.5)
    with pytest.raises(ModelError, match=r"frame 0: the image is 512x512, the json says 768x768"):
        nerfstudio.read_transforms(bad)


def test_opencv_distortion_maps_to_colmap_models(tmp_path):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((30, 40, 3), np.uint8))
    c2w = np.eye(4).tolist()
    cases = [({}, "PINHOLE", [10, 11, 20, 15]),
             ({"k1": 0.1, "p2": 0.01}, "OPENCV", [10, 11, 20, 15, 0.1, 0, 0, 0.01]),
             ({"k1": 0.1, "k3": 0.02}, "FULL_OPENCV", [10, 11, 20, 15, 0.1, 0, 0, 0, 0.02, 0, 0, 0])]
    for dist, model, params in cases:
        d = {"fl_x": 10, "fl_y": 11, "cx": 20, "cy": 15, "w": 40, "h": 30, **dist,
             "frames": [{"file_path": "a.png", "transform_matrix": c2w}]}
        (tmp_path / "transforms.json").write_text(json.dumps(d))
        cam = nerfstudio.read_transforms(tmp_path).scene.camera(0)
        assert (cam.model_name, list(cam.params)) == (model, params)
        # nerfstudio's distortion and COLMAP's camera agree on a pixel
        if model != "PINHOLE":
            pc = pycolmap.Camera(model=model, width=40, height=30, params=cam.params)
            x = np.array([[0.3, -0.2]])
            r2 = (x ** 2).sum()
            k1, k2, k3, p1, p2 = (dist.get(k, 0.0) for k in ("k1", "k2", "k3", "p1", "p2"))
            radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
            u, v = x[0]
            xd = u * radial + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
            yd = v * radial + p1 * (r2 + 2 * v * v) + 2 * p2 * u * v
            assert np.allclose(pc.img_from_cam(np.array([[u, v, 1.0]])), [[10 * xd + 20, 11 * yd + 15]])


@pytest.mark.parametrize("text, message", [
    ("{", "not valid JSON"),
    ('{"frames": []}', "holds no frames"),
    ('{"w": 40, "h": 30, "fl_x": 10, "frames": [{"file_path": "a.png"}]}', "frame 0: transform_matrix must be"),
    ('{"w": 40, "h": 30, "fl_x": 10, "frames": [{"file_path": "a.png", "transform_matrix": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}',
     "not a rotation"),
    ('{"w": 40, "h": 30, "fl_x": 10, "camera_model": "SIMPLE", "frames": [{"file_path": "a.png", "transform_matrix": []}]}',
     "camera_model 'SIMPLE' is not one of"),
    ('{"w": 40, "h": 30, "fl_x": 10, "k4": 0.1, "frames": [{"file_path": "a.png", "transform_matrix": '
     '[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}', "OPENCV with k4"),
    ('{"w": 40, "h": 30, "frames": [{"file_path": "a.png", "transform_matrix": []}]}', "lacks 'fl_x'"),
    ('{"w": 40, "h": 30, "fl_x": 10, "frames": [{"file_path": "b.png", "transform_matrix": []}]}', "no such image file"),
])
def test_bad_files_are_one_line_errors(tmp_path, text, message):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((30, 40, 3), np.uint8))
    (tmp_path / "transforms.json").write_text(text)
    with pytest.raises(ModelError, match=message) as e:
        nerfstudio.read_transforms(tmp_path / "transforms.json")
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp"])
def test_image_size_from_headers_as_opencv_reads(tmp_path, ext):
    rng = np.random.default_rng(0)
    for w, h in ((7, 5), (640, 480), (1001, 3)):
        p = tmp_path / f"x{w}{ext}"
        cv2.imwrite(str(p), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
        assert nerfstudio.image_size(p) == (w, h)
    progressive = tmp_path / "p.jpg"
    cv2.imwrite(str(progressive), np.zeros((33, 77, 3), np.uint8), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert nerfstudio.image_size(progressive) == (77, 33)
