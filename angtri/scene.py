"""The one in-memory model: cameras, posed images, keypoints and tracks, as arrays.

A `Scene` is what `angtri.io.colmap.read_model` and `angtri.io.nerfstudio`
read and what `angtri.io.colmap.write_model` writes; every command computes
on one. Frames and conventions (COLMAP's):

- a pose maps world to camera, `x_cam = R @ x_world + t`, R from the unit
  quaternion (w, x, y, z);
- pixels put the centre of the top-left pixel at (0.5, 0.5);
- image rows: image k of the arrays below is `image_ids[k]`; tracks name
  images by row and keypoints by their index in that image (COLMAP's
  point2D_idx), in CSR form: track j owns rows track_ptr[j]:track_ptr[j+1].
"""
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

INVALID_POINT3D = np.uint64(2**64 - 1)


@dataclass(eq=False)
class Camera:
    """A COLMAP camera: model name, size in pixels, parameters in COLMAP's
    order. `cameras.cam_rays` / `cameras.project` evaluate it (angtri's own
    closed forms, pycolmap's for the other models)."""
    camera_id: int
    model_name: str
    width: int
    height: int
    params: np.ndarray
    _pycolmap: object = field(default=None, repr=False)

    def pycolmap(self):
        """The same camera as a `pycolmap.Camera` (made on first use)."""
        if self._pycolmap is None:
            import pycolmap
            cam = pycolmap.Camera.create_from_model_name(int(self.camera_id), self.model_name, 1.0,
                                                         int(self.width), int(self.height))
            cam.params = np.asarray(self.params, np.float64)
            self._pycolmap = cam
        return self._pycolmap

    @classmethod
    def from_pycolmap(cls, cam):
        return cls(int(cam.camera_id), cam.model_name, int(cam.width), int(cam.height),
                   np.array(cam.params, np.float64))


def rotation_from_quaternion(q):
    """(N, 3, 3) rotations of quaternions q (N, 4) = (w, x, y, z), each
    normalised first, as COLMAP reads them."""
    q = np.asarray(q, np.float64).reshape(-1, 4)
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1).reshape(-1, 3, 3)


def quaternion_from_rotation(R):
    """(N, 4) unit quaternions (w, x, y, z), w >= 0, of rotations R (N, 3, 3)."""
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    out = np.empty((len(R), 4))
    for k, m in enumerate(R):
        tr = np.trace(m)
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        else:
            i = int(np.argmax(np.diag(m)))
            j, k2 = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k2, k2])
            q = [0.0] * 4
            q[0] = (m[k2, j] - m[j, k2]) / s
            q[1 + i] = 0.25 * s
            q[1 + j] = (m[j, i] + m[i, j]) / s
            q[1 + k2] = (m[k2, i] + m[i, k2]) / s
        q = np.array(q)
        out[k] = (q if q[0] >= 0 else -q) / np.linalg.norm(q)
    return out


def csr(lengths):
    """CSR offsets (n+1,) int64 of n runs of the given lengths."""
    return np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)]).astype(np.int64)


@dataclass(eq=False)
class Scene:
    """Cameras, posed images, their keypoints and the 3D points with tracks.

    cameras      {camera_id: Camera}
    image_ids    (I,) int64, ascending
    names        (I,) list of image names (COLMAP's, relative to an image folder)
    camera_ids   (I,) int64, each image's camera
    quats        (I, 4) float64 (w, x, y, z) cam_from_world rotation, unit length
    trans        (I, 3) float64 cam_from_world translation
    kp_ptr       (I+1,) int64 CSR offsets into kp_xy: image k's keypoints (points2D)
    kp_xy        (N, 2) float64 pixels
    point_ids    (T,) uint64 ascending
    xyz          (T, 3) float64 world points
    rgb          (T, 3) uint8
    error        (T,) float64: each point's mean reprojection error, pixels
    track_ptr    (T+1,) int64 CSR offsets into track_image / track_kp
    track_image  (M,) int64 image row of each observation
    track_kp     (M,) int64 its keypoint index within that image
    rigs, frames COLMAP >= 3.12 rigs and frames as read ({rig_id: (ref sensor
                 or None, [(type, id, pose or None)])}, {frame_id: (rig_id, pose
                 (7,), [(type, sensor_id, data_id)])}), or None for one rig per
                 camera and one frame per image (written so)
    """
    cameras: dict
    image_ids: np.ndarray
    names: list
    camera_ids: np.ndarray
    quats: np.ndarray
    trans: np.ndarray
    kp_ptr: np.ndarray
    kp_xy: np.ndarray
    point_ids: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    track_ptr: np.ndarray
    track_image: np.ndarray
    track_kp: np.ndarray
    rigs: dict = None
    frames: dict = None

    @classmethod
    def from_poses(cls, cameras, image_ids, names, camera_ids, quats, trans, keypoints=None,
                   rigs=None, frames=None):
        """A scene of posed images and no points; keypoints: a list of (n_k, 2)
        arrays, one per image (default: none)."""
        n = len(image_ids)
        kps = keypoints if keypoints is not None else [np.empty((0, 2))] * n
        return cls(cameras=dict(cameras), image_ids=np.asarray(image_ids, np.int64), names=list(names),
                   camera_ids=np.asarray(camera_ids, np.int64),
                   quats=np.asarray(quats, np.float64).reshape(-1, 4),
                   trans=np.asarray(trans, np.float64).reshape(-1, 3),
                   kp_ptr=csr([len(k) for k in kps]),
                   kp_xy=np.concatenate([np.asarray(k, np.float64).reshape(-1, 2) for k in kps]
                                        + [np.empty((0, 2))]),
                   **_no_points(), rigs=rigs, frames=frames)

    # --- sizes -------------------------------------------------------------------
    @property
    def num_images(self):
        return len(self.image_ids)

    @property
    def num_points(self):
        return len(self.point_ids)

    @property
    def num_observations(self):
        return len(self.track_image)

    @property
    def track_lengths(self):
        return np.diff(self.track_ptr)

    # --- poses ---------------------------------------------------------------------
    @cached_property
    def rotations(self):
        """(I, 3, 3) cam_from_world rotations (read-only)."""
        R = rotation_from_quaternion(self.quats)
        R.flags.writeable = False
        return R

    @cached_property
    def centres(self):
        """(I, 3) camera centres in the world frame, -R^T t (read-only)."""
        C = -np.einsum("nji,nj->ni", self.rotations, self.trans)
        C.flags.writeable = False
        return C

    def pose(self, row):
        """(R (3, 3), t (3,)) of image row `row`."""
        return self.rotations[row], self.trans[row]

    def camera(self, row):
        """The Camera of image row `row`."""
        return self.cameras[int(self.camera_ids[row])]

    def image_rows(self, image_ids):
        """Rows of the given image ids (KeyError for an id not in the scene)."""
        ids = np.asarray(image_ids, np.int64)
        rows = np.searchsorted(self.image_ids, ids)
        rows = np.minimum(rows, max(self.num_images - 1, 0))
        if self.num_images == 0 or (self.image_ids[rows] != ids).any():
            raise KeyError("an image id not in the scene")
        return rows

    # --- keypoints and observations -----------------------------------------------
    def keypoints(self, row):
        """(n, 2) keypoints of image row `row`."""
        return self.kp_xy[self.kp_ptr[row]:self.kp_ptr[row + 1]]

    @cached_property
    def track_xy(self):
        """(M, 2) pixels of every observation (read-only)."""
        xy = self.kp_xy[self.kp_ptr[self.track_image] + self.track_kp]
        xy.flags.writeable = False
        return xy

    @cached_property
    def track_of(self):
        """(M,) the point row each observation belongs to (read-only)."""
        r = np.repeat(np.arange(self.num_points, dtype=np.int64), self.track_lengths)
        r.flags.writeable = False
        return r

    def point3D_of_keypoints(self):
        """(N,) uint64 point3D id of every keypoint (INVALID_POINT3D where it
        observes none): COLMAP's points2D back-references, from the tracks."""
        out = np.full(len(self.kp_xy), INVALID_POINT3D, np.uint64)
        out[self.kp_ptr[self.track_image] + self.track_kp] = np.repeat(self.point_ids, self.track_lengths)
        return out

    # --- derived scenes ---------------------------------------------------------------
    def with_points(self, point_ids, xyz, rgb, error, track_ptr, track_image, track_kp):
        """This scene's cameras, images and keypoints with other points."""
        return replace(self, point_ids=np.asarray(point_ids, np.uint64),
                       xyz=np.asarray(xyz, np.float64).reshape(-1, 3),
                       rgb=np.asarray(rgb, np.uint8).reshape(-1, 3), error=np.asarray(error, np.float64),
                       track_ptr=np.asarray(track_ptr, np.int64),
                       track_image=np.asarray(track_image, np.int64),
                       track_kp=np.asarray(track_kp, np.int64))

    def with_keypoints(self, keypoints):
        """This scene's cameras and images with other keypoints (a list of (n_k,
        2) arrays, one per image row) and no points."""
        return replace(self, kp_ptr=csr([len(k) for k in keypoints]),
                       kp_xy=np.concatenate([np.asarray(k, np.float64).reshape(-1, 2) for k in keypoints]
                                            + [np.empty((0, 2))]), **_no_points())

    def subset_tracks(self, keep_points, keep_obs=None):
        """The scene with only the points `keep_points` (bool (T,)) and, of
        their observations, those `keep_obs` (bool (M,), default all)."""
        keep_points = np.asarray(keep_points, bool)
        obs = keep_points[self.track_of]
        if keep_obs is not None:
            obs &= np.asarray(keep_obs, bool)
        n = np.bincount(self.track_of[obs], minlength=self.num_points)[keep_points]
        return self.with_points(self.point_ids[keep_points], self.xyz[keep_points], self.rgb[keep_points],
                                self.error[keep_points], csr(n), self.track_image[obs], self.track_kp[obs])


def _no_points():
    return dict(point_ids=np.empty(0, np.uint64), xyz=np.empty((0, 3)), rgb=np.empty((0, 3), np.uint8),
                error=np.empty(0), track_ptr=np.zeros(1, np.int64), track_image=np.empty(0, np.int64),
                track_kp=np.empty(0, np.int64))
