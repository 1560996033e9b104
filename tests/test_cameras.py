"""Rays and pixels of every camera model, with pycolmap's cameras as the reference."""
import numpy as np
import pycolmap
import pytest

from angtri.cameras import _closed_form, cam_rays, pixel_metric, project, reprojection_errors, track_rays
from angtri.io import colmap
from angtri.scene import Camera
from angtri.synthetic import rotation, synthetic_model


def two_camera_model(seed=3):
    """A pycolmap.Reconstruction whose points are seen by images of two
    camera models (SIMPLE_RADIAL, OPENCV), with gaps in the point ids."""
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    cams = [pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 400.0, 640, 480),
            pycolmap.Camera.create_from_model_name(2, "OPENCV", 500.0, 800, 600)]
    cams[1].params = [500.0, 510.0, 400.0, 300.0, 0.01, -0.02, 0.001, 0.002]
    for cam in cams:
        rec.add_camera_with_trivial_rig(cam)
    X = rng.normal(0, 1, (60, 3)) + (0, 0, 6)
    for i in range(1, 5):
        cam = cams[i % 2]
        R = rotation(rng.normal(0, 0.05, 3))
        t = -R @ np.array([i - 2.5, rng.normal(0, 0.1), 0.0])
        uv = np.asarray(cam.img_from_cam(X @ R.T + t))
        img = pycolmap.Image(name=f"{i}.png", keypoints=uv, camera_id=cam.camera_id, image_id=i)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    for k in range(len(X)):
        els = [pycolmap.TrackElement(i, k) for i in range(1, 5) if (k + i) % 5]
        rec.add_point3D(X[k], pycolmap.Track(els), np.array([k, 2 * k, 3 * k], np.uint8))
    for pid in (3, 10, 11):
        rec.delete_point3D(pid)
    return rec


@pytest.mark.parametrize("model, params", [
    ("SIMPLE_PINHOLE", [500, 320, 240]), ("PINHOLE", [500, 510, 321, 239]),
    ("SIMPLE_RADIAL", [500, 320, 240, -0.3]), ("RADIAL", [500, 320, 240, -0.3, 0.05]),
    ("OPENCV", [500, 510, 321, 239, -0.3, 0.05, 0.002, -0.003])])
def test_closed_form_camera_models_equal_pycolmaps(model, params):
    """`project` (all five) and `cam_rays` (the pinholes) evaluate these models
    themselves: pycolmap's img_from_cam / cam_ray_from_img are the truth, NaNs
    (behind the camera, |z| below machine epsilon) included."""
    ref = pycolmap.Camera.create_from_model_name(1, model, 1.0, 640, 480)
    ref.params = params
    cam = Camera.from_pycolmap(ref)
    assert _closed_form(cam) is not None   # the path under test, not pycolmap's
    rng = np.random.default_rng(3)
    X = rng.normal(size=(20000, 3)) * [1, 1, 2]
    X[:9] = [[0.1, 0.2, 1.0], [0.1, 0.2, 0.0], [0.1, 0.2, 1e-17], [0.1, 0.2, 3e-16],
             [0.1, 0.2, -1.0], [0, 0, 1e-300], [np.nan, 0, 1], [1, 2, -1e-17], [1, 2, 2.2e-16]]
    for check in (True, False):
        ours, theirs = project(cam, X, check), np.asarray(ref.img_from_cam(X, check_cheirality=check))
        np.testing.assert_array_equal(np.isnan(ours), np.isnan(theirs))
        assert np.isnan(ours[1]).all() and np.isnan(ours[4]).all() == check
        np.testing.assert_allclose(ours, theirs, rtol=1e-13, atol=1e-9)
    xy = rng.uniform(-200, 900, (5000, 2))
    xy[0] = np.nan
    if model.endswith("PINHOLE"):
        rays = cam_rays(cam, xy)
        np.testing.assert_array_equal(np.isnan(rays), np.isnan(ref.cam_ray_from_img(xy)))
        np.testing.assert_allclose(rays, ref.cam_ray_from_img(xy), rtol=1e-14, atol=1e-15)
    else:   # the distorted models' unprojection is pycolmap's
        np.testing.assert_array_equal(cam_rays(cam, xy), ref.cam_ray_from_img(xy))
        assert cam._pycolmap is not None


def test_other_models_go_through_pycolmap_made_on_first_use():
    ref = pycolmap.Camera.create_from_model_name(2, "FULL_OPENCV", 500.0, 800, 600)
    ref.params = [500.0, 510.0, 400.0, 300.0, 0.01, -0.02, 0.001, 0.002, 0.001, 0.0, 0.0, 0.0]
    cam = Camera.from_pycolmap(ref)
    assert cam._pycolmap is None
    rng = np.random.default_rng(2)
    xy = rng.uniform(0, [800, 600], (100, 2))
    np.testing.assert_array_equal(cam_rays(cam, xy), ref.cam_ray_from_img(xy))
    X = rng.normal(size=(100, 3)) + [0, 0, 4]
    np.testing.assert_array_equal(project(cam, X), ref.img_from_cam(X))
    assert cam.pycolmap().camera_id == 2 and cam.pycolmap().model == ref.model


def test_fisheye_beyond_90_degrees_both_ways():
    """OPENCV_FISHEYE is evaluated here (pycolmap 4.2 folds rays beyond 90
    degrees): pixel -> ray -> pixel is the identity out to 110 degrees."""
    cam = Camera(1, "OPENCV_FISHEYE", 640, 640, np.array([180.0, 180.0, 320.0, 320.0, 0.02, -0.01, 0.0, 0.0]))
    rng = np.random.default_rng(0)
    th = rng.uniform(0, np.radians(110), 2000)
    ph = rng.uniform(0, 2 * np.pi, 2000)
    rays = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    back = cam_rays(cam, project(cam, rays))
    np.testing.assert_allclose(back, rays, atol=1e-12)
    assert (rays[:, 2] < 0).sum() > 200


def test_track_rays_are_pycolmaps():
    """Every observation's ray, world direction and camera centre, as
    pycolmap's objects give them."""
    rec = two_camera_model()
    scene = colmap.from_reconstruction(rec)
    rays = track_rays(scene)
    for k, pid in enumerate(scene.point_ids):
        p = rec.points3D[int(pid)]
        for e, o in zip(p.track.elements, range(scene.track_ptr[k], scene.track_ptr[k + 1])):
            img = rec.images[e.image_id]
            xy = img.points2D[e.point2D_idx].xy
            np.testing.assert_array_equal(scene.track_xy[o], xy)
            ray = np.asarray(img.camera.cam_ray_from_img(xy)).ravel()
            np.testing.assert_allclose(rays.rays[o], ray / np.linalg.norm(ray), atol=1e-12)
            Rw = np.asarray(img.cam_from_world().rotation.matrix())
            np.testing.assert_allclose(rays.dirs[o], Rw.T @ rays.rays[o], atol=1e-12)
            np.testing.assert_allclose(rays.centres[o], img.projection_center(), atol=1e-12)


@pytest.mark.parametrize("second", ["OPENCV", "FULL_OPENCV"])
def test_reprojection_errors_equal_pycolmaps_projection(second):
    """Per observation, |img_from_cam(R X + t) - xy| by pycolmap's objects:
    SIMPLE_RADIAL + OPENCV takes the one-pass closed-form path, with
    FULL_OPENCV the per-camera one; a point behind a camera gives NaN."""
    rec = two_camera_model()
    if second == "FULL_OPENCV":
        rec.cameras[2].model = pycolmap.CameraModelId.FULL_OPENCV
        rec.cameras[2].params = [500.0, 510.0, 400.0, 300.0, 0.01, -0.02, 0.001, 0.002, 0.0, 0.0, 0.0, 0.0]
    scene = colmap.from_reconstruction(rec)
    rays = track_rays(scene)
    rng = np.random.default_rng(5)
    X = scene.xyz + rng.normal(0, 0.02, scene.xyz.shape)
    o4 = scene.track_ptr[4]
    X[4] = rays.centres[o4] - 3 * rays.dirs[o4]   # behind its first camera
    ours = reprojection_errors(scene, X)
    theirs = np.empty(scene.num_observations)
    for o in range(scene.num_observations):
        img = rec.images[int(scene.image_ids[scene.track_image[o]])]
        uv = img.camera.img_from_cam(img.cam_from_world() * X[scene.track_of[o]])
        theirs[o] = np.nan if uv is None else np.linalg.norm(np.asarray(uv) - scene.track_xy[o])
    assert np.isnan(theirs[o4])
    np.testing.assert_array_equal(np.isnan(ours), np.isnan(theirs))
    np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("kind", ["pinhole", "fisheye", "equirect"])
def test_pixel_metric_is_first_order_reprojection_error(kind):
    scene, _ = synthetic_model(kind, n_points=150, n_images=4, seed=2)
    rays = track_rays(scene)
    G = pixel_metric(scene, rays).astype(np.float64)
    # points on each observation's own ray, nudged by ~0.3 px worth of angle
    rng = np.random.default_rng(0)
    depth = rng.uniform(3, 6, len(rays.dirs))
    X = rays.centres + depth[:, None] * rays.dirs + rng.normal(0, 2e-3, (len(rays.dirs), 3))
    v = X - rays.centres
    first_order = np.sqrt((np.einsum("mij,mj->mi", G, v) ** 2).sum(1)) / np.einsum("mi,mi->m", rays.dirs, v)
    # each observation its own track of one point
    one = scene.with_points(np.arange(1, len(X) + 1, dtype=np.uint64), X, np.zeros((len(X), 3), np.uint8),
                            np.zeros(len(X)), np.arange(len(X) + 1), scene.track_image, scene.track_kp)
    exact = reprojection_errors(one)
    ok = np.isfinite(exact)
    assert ok.mean() > 0.95
    np.testing.assert_allclose(first_order[ok], exact[ok], rtol=0.02, atol=1e-3)
