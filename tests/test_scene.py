"""Scene: the arrays of one model, and the scenes derived from it."""
import numpy as np
import pytest

from angtri.scene import INVALID_POINT3D, quaternion_from_rotation, rotation_from_quaternion
from angtri.synthetic import random_rotation, synthetic_model


def test_quaternions_and_rotations_round_trip():
    rng = np.random.default_rng(0)
    R = np.array([random_rotation(rng) for _ in range(200)] + [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                                                               np.diag([-1.0, -1, 1]), np.eye(3)])
    q = quaternion_from_rotation(R)
    assert (q[:, 0] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-15)
    np.testing.assert_allclose(rotation_from_quaternion(q), R, atol=1e-14)
    np.testing.assert_allclose(rotation_from_quaternion(3 * q), R, atol=1e-14)   # normalised first


def test_tracks_keypoints_and_back_references():
    scene, truth = synthetic_model("pinhole", n_points=80, n_images=5, seed=1)
    assert scene.num_points == len(truth) and scene.num_observations == scene.track_ptr[-1]
    back = scene.point3D_of_keypoints()
    for k in range(scene.num_points):
        for o in range(scene.track_ptr[k], scene.track_ptr[k + 1]):
            row, kp = scene.track_image[o], scene.track_kp[o]
            assert back[scene.kp_ptr[row] + kp] == scene.point_ids[k]
            np.testing.assert_array_equal(scene.track_xy[o], scene.keypoints(row)[kp])
            assert scene.track_of[o] == k
    assert (back == INVALID_POINT3D).sum() == len(back) - scene.num_observations
    np.testing.assert_array_equal(scene.image_rows(scene.image_ids[::-1]), np.arange(scene.num_images)[::-1])
    with pytest.raises(KeyError):
        scene.image_rows([999])
    C = scene.centres
    for k in range(scene.num_images):
        R, t = scene.pose(k)
        np.testing.assert_allclose(R @ C[k] + t, 0, atol=1e-12)


def test_subset_of_tracks_keeps_the_chosen_observations():
    scene, _ = synthetic_model("pinhole", n_points=60, n_images=5, seed=2)
    rng = np.random.default_rng(0)
    keep = rng.random(scene.num_points) < 0.5
    obs = rng.random(scene.num_observations) < 0.7
    sub = scene.subset_tracks(keep, obs)
    assert sub.num_points == keep.sum()
    pairs = {(int(scene.point_ids[scene.track_of[o]]), int(scene.track_image[o]), int(scene.track_kp[o]))
             for o in np.flatnonzero(keep[scene.track_of] & obs)}
    got = {(int(sub.point_ids[sub.track_of[o]]), int(sub.track_image[o]), int(sub.track_kp[o]))
           for o in range(sub.num_observations)}
    assert got == pairs
    np.testing.assert_array_equal(sub.xyz, scene.xyz[keep])
    assert sub.kp_xy is scene.kp_xy   # cameras, images and keypoints shared, not copied
