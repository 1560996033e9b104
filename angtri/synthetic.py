"""Synthetic two-view problems: the paper's protocol (Sec. 9) and wide-angle cases.

Used by the tests and by `angtri evaluate`. All poses are cam_from_world
(x_cam = R x_world + t); pixels come from a pinhole K with f = 512 and a
1024 x 1024 image unless said otherwise.
"""
from pathlib import Path

import numpy as np

F, SIZE = 512.0, 1024
K = np.array([[F, 0.0, SIZE / 2], [0.0, F, SIZE / 2], [0.0, 0.0, 1.0]])
CONFIGS = ("orbital", "lateral", "forward")


def look_at(centre, target, up=(0.0, 1.0, 0.0)):
    """cam_from_world (R, t) of a camera at `centre` looking at `target`."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    if np.linalg.norm(x) < 1e-9:  # looking along `up`
        x = np.cross((1.0, 0.0, 0.0), z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ centre


def rotation(axis_angle):
    """Rotation matrix of an axis-angle vector (Rodrigues)."""
    v = np.asarray(axis_angle, float)
    a = np.linalg.norm(v)
    if a == 0.0:
        return np.eye(3)
    k = v / a
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def camera_pair(config, d, rng, jitter=0.01):
    """Two cam_from_world poses of the paper's configurations, jittered by
    U(0, jitter) on each rotation angle (radians) and centre coordinate."""
    target = np.array([0.0, 0.0, d])
    if config == "orbital":
        centres, targets = [(-0.5, 0, 0), (0.5, 0, 0)], [target, target]
    elif config == "lateral":
        centres = [(-0.5, 0, 0), (0.5, 0, 0)]
        targets = [np.add(c, (0, 0, 1)) for c in centres]
    elif config == "forward":
        centres = [(0, 0, -0.5), (0, 0, 0.5)]
        targets = [np.add(c, (0, 0, 1)) for c in centres]
    else:
        raise ValueError(f"unknown configuration {config!r}")
    poses = []
    for c, g in zip(centres, targets):
        c = np.asarray(c, float) + rng.uniform(0, jitter, 3)
        R, _ = look_at(c, g)
        R = rotation(rng.uniform(0, jitter, 3)) @ R
        poses.append((R, -R @ c))
    return poses


def paper_problem(config, n, d, sigma, rng):
    """n points of a cloud N((0,0,d), (d/4)^2) seen by a camera pair with
    Gaussian pixel noise sigma. Returns dict with world points X, poses,
    noisy pixels u0, u1 and the corresponding rays f0, f1 = K^-1 [u; 1]."""
    X = rng.normal(0.0, d / 4, (n, 3)) + (0.0, 0.0, d)
    poses = camera_pair(config, d, rng)
    out = {"X": X, "poses": poses}
    for k, (R, t) in enumerate(poses):
        xc = X @ R.T + t
        u = xc[:, :2] / xc[:, 2:] * F + SIZE / 2 + rng.normal(0, sigma, (n, 2))
        out[f"u{k}"] = u
        out[f"f{k}"] = np.column_stack([(u - SIZE / 2) / F, np.ones(n)])
    return out


def random_directions(n, rng):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def perturb(rays, sigma, rng):
    """Rotate each unit ray by a random angle ~ |N(0, sigma)| about a random
    axis normal to it."""
    axis = np.cross(rays, random_directions(len(rays), rng))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    a = rng.normal(0.0, sigma, (len(rays), 1))
    return np.cos(a) * rays + np.sin(a) * axis


# --- synthetic COLMAP models with ground truth ------------------------------

MODEL_KINDS = {
    # kind: (camera model, width, height, params, pixel noise sigma)
    "pinhole": ("PINHOLE", 640, 480, [500.0, 500.0, 320.0, 240.0], 1.0),
    "fisheye": ("OPENCV_FISHEYE", 640, 640, [180.0, 180.0, 320.0, 320.0, 0.0, 0.0, 0.0, 0.0], 0.5),
    "equirect": ("EQUIRECTANGULAR", 1024, 512, [1024.0, 512.0], 0.5),
    # strong barrel distortion (k1 = -15 in normalised units, as real models
    # of long-focal cameras carry): monotonic only within r < 0.149
    "radial": ("SIMPLE_RADIAL", 640, 480, [3400.0, 320.0, 240.0, -15.0], 1.0),
}


def _visible(cam, xc, kind):
    """Pixels of camera-frame points and which of them the camera sees."""
    from .cameras import project
    uv = project(cam, xc, check_cheirality=False)
    ok = np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) \
        & (uv[:, 0] < cam.width) & (uv[:, 1] < cam.height)
    if kind == "pinhole":
        ok &= xc[:, 2] > 0
    elif kind == "radial":
        ok &= (xc[:, 2] > 0) & (np.linalg.norm(xc[:, :2], axis=1) < 0.13 * xc[:, 2])
    elif kind == "fisheye":  # up to 100 degrees off the optical axis (200-degree lens)
        ok &= np.arctan2(np.linalg.norm(xc[:, :2], axis=1), xc[:, 2]) < np.radians(100)
    return uv, ok


def _scene(cam, poses, names, keypoints, tracks, xyz):
    """A Scene of one camera, posed images with keypoints, and the points xyz
    (T, 3) with tracks [(image row, keypoint)] per point."""
    from .scene import Scene, csr, quaternion_from_rotation
    scene = Scene.from_poses({1: cam}, np.arange(1, len(poses) + 1), names, np.ones(len(poses), np.int64),
                             quaternion_from_rotation(np.array([R for R, _ in poses])),
                             np.array([t for _, t in poses]), keypoints)
    el = [e for tr in tracks for e in tr]
    return scene.with_points(np.arange(1, len(xyz) + 1, dtype=np.uint64), xyz,
                             np.tile(np.array([200, 120, 40], np.uint8), (len(xyz), 1)), np.zeros(len(xyz)),
                             csr([len(tr) for tr in tracks]), [i for i, _ in el], [j for _, j in el])


def camera(model, width, height, params):
    """A `scene.Camera` (id 1)."""
    from .scene import Camera
    return Camera(1, model, width, height, np.array(params, np.float64))


def synthetic_model(kind, n_points=400, n_images=6, seed=0, point_noise=0.05, pixel_noise=None):
    """A `Scene` of `kind` ('pinhole', 'radial', 'fisheye' or 'equirect')
    with Gaussian pixel noise, and its ground-truth points (T, 3), row for
    row with the scene's points.

    Pinhole (and strongly distorted 'radial') cameras stand on an arc looking
    at a cloud; fisheye and equirectangular cameras stand inside a 'room' of
    points around them, so many observations lie more than 90 degrees off
    the optical axis. The model's own point positions are the truth plus
    N(0, point_noise^2) noise, as a stand-in for an earlier reconstruction.
    pixel_noise: sigma in pixels (default: the kind's own, 0.5-1 px).
    """
    rng = np.random.default_rng(seed)
    model, w, h, params, sigma = MODEL_KINDS[kind]
    sigma = sigma if pixel_noise is None else pixel_noise
    cam = camera(model, w, h, params)
    if kind in ("pinhole", "radial"):
        X = rng.normal(0, 1.0 if kind == "pinhole" else 0.3, (n_points, 3)) + (0, 0, 6)
        poses = [look_at(np.array([3 * np.sin(a), 0.3 * rng.normal(), 6 - 6 * np.cos(a)]), (0, 0, 6))
                 for a in np.linspace(-0.5, 0.5, n_images)]
    else:
        X = random_directions(n_points, rng) * rng.uniform(3, 8, (n_points, 1))
        poses = []
        for _ in range(n_images):
            c = rng.uniform(-0.6, 0.6, 3)
            R = random_rotation(rng)
            poses.append((R, -R @ c))
    tracks = [[] for _ in range(n_points)]
    keypoints = []
    for i, (R, t) in enumerate(poses):
        xc = X @ R.T + t
        uv, ok = _visible(cam, xc, kind)
        idx = np.flatnonzero(ok)
        keypoints.append(uv[idx] + rng.normal(0, sigma, (len(idx), 2)))
        for j, k in enumerate(idx):
            tracks[k].append((i, j))
    keep = [k for k in range(n_points) if len(tracks[k]) >= 2]
    xyz = X[keep] + rng.normal(0, point_noise, (len(keep), 3))
    scene = _scene(cam, poses, [f"{kind}_{i + 1:03d}.png" for i in range(n_images)], keypoints,
                   [tracks[k] for k in keep], xyz)
    return scene, X[keep]


# --- rendered image pairs of a textured room (fisheye and 360 fixtures) -------

ROOM = np.array([2.0, 1.5, 2.5])  # half sizes of the box the cameras stand in


def room_hit(centres, dirs, half=ROOM):
    """Distance along unit rays `dirs` from `centres` (inside the box
    [-half, half]) to the wall they hit, and the axis of that wall."""
    d = np.where(np.abs(dirs) < 1e-15, 1e-15, dirs)
    far = np.maximum((-half - centres) / d, (half - centres) / d)  # exit per axis
    axis = np.argmin(far, axis=1)
    return far[np.arange(len(far)), axis], axis


def room_textures(seed=0, size=1024):
    """Six colour textures (one per wall) full of blobs and corners."""
    import cv2
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(6):
        img = np.zeros((size, size, 3), np.float32)
        for sigma, w in ((3, 0.35), (9, 0.45), (27, 0.6)):
            noise = rng.normal(0, 1, (size, size, 3)).astype(np.float32)
            img += w * cv2.GaussianBlur(noise, (0, 0), sigma) * sigma
        img = (img - img.mean()) / img.std() * 40 + 128
        for _ in range(250):
            c = tuple(int(v) for v in rng.integers(0, 256, 3))
            x, y = (int(v) for v in rng.integers(0, size, 2))
            r = int(rng.integers(6, 40))
            if rng.random() < 0.5:
                cv2.circle(img, (x, y), r, c, -1, cv2.LINE_AA)
            else:
                cv2.rectangle(img, (x - r, y - r // 2), (x + r, y + r // 2), c, -1, cv2.LINE_AA)
        out.append(np.clip(img, 0, 255).astype(np.float32))
    return out


def render_room(cam, R, t, textures, half=ROOM, supersample=2):
    """BGR uint8 image of the textured room seen by camera `cam`
    with cam_from_world (R, t), box-filtered from supersample^2 rays per
    pixel. Rays come from `cameras.cam_rays`, as angtri reads them."""
    import cv2
    from .cameras import cam_rays
    s = supersample
    u, v = np.meshgrid((np.arange(cam.width * s) + 0.5) / s, (np.arange(cam.height * s) + 0.5) / s)
    rays = cam_rays(cam, np.column_stack([u.ravel(), v.ravel()]))
    dirs = rays @ R                                  # R^T ray, row-wise
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    c = -R.T @ t
    dist, axis = room_hit(np.broadcast_to(c, dirs.shape), dirs, half)
    p = c + dist[:, None] * dirs
    side = np.sign(p[np.arange(len(p)), axis]) > 0
    out = np.zeros((len(p), 3), np.float32)
    size = textures[0].shape[0]
    for a in range(3):
        o = [k for k in range(3) if k != a]
        for sgn in (False, True):
            sel = (axis == a) & (side == sgn)
            if not sel.any():
                continue
            tx = ((p[sel, o[0]] / half[o[0]] + 1) / 2 * (size - 1)).astype(np.float32)
            ty = ((p[sel, o[1]] / half[o[1]] + 1) / 2 * (size - 1)).astype(np.float32)
            n, cols = len(tx), 1024  # remap wants maps under 32767 rows
            pad = (-n) % cols
            mx, my = (np.append(m, np.zeros(pad, np.float32)).reshape(-1, cols) for m in (tx, ty))
            out[sel] = cv2.remap(textures[2 * a + sgn], mx, my, cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REFLECT).reshape(-1, 3)[:n]
    img = out.reshape(cam.height, s, cam.width, s, 3).mean(axis=(1, 3))
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


PAIR_KINDS = {
    # kind: (camera model, width, height, params)
    "fisheye": ("OPENCV_FISHEYE", 512, 512, [140.0, 140.0, 256.0, 256.0, 0.02, 0.0, 0.0, 0.0]),
    "equirect": ("EQUIRECTANGULAR", 1024, 512, [1024.0, 512.0]),
}
# the walks: the pairs' cameras and a pinhole one (the pose formats that know no other: LLFF, NeuS)
SEQUENCE_KINDS = dict(PAIR_KINDS, pinhole=("SIMPLE_PINHOLE", 480, 360, [260.0, 240.0, 180.0]))


def room_pair(kind, seed=0):
    """(camera, (R0, t0), (R1, t1)) of a rendered pair: two cameras 0.5 apart
    inside the room, the second turned a little."""
    cam = camera(*PAIR_KINDS[kind])
    R0 = rotation([0.0, 0.3, 0.0])
    R1 = rotation([0.05, 0.15, -0.08])
    c0, c1 = np.array([-0.25, 0.1, -0.3]), np.array([0.25, 0.0, -0.2])
    return cam, (R0, -R0 @ c0), (R1, -R1 @ c1)


def room_sequence(kind, n=4, seed=0):
    """(camera, [cam_from_world (R, t)] * n): a short walk through the room,
    each camera turned a little more than the last (the multi-view fixtures)."""
    cam = camera(*SEQUENCE_KINDS[kind])
    poses = []
    for k in range(n):
        s = k / max(n - 1, 1)
        R = rotation([0.04 * np.sin(3 * s), 0.3 - 0.35 * s, 0.05 * s])
        c = np.array([-0.4 + 0.8 * s, 0.1 - 0.15 * s, -0.3 + 0.2 * s])
        poses.append((R, -R @ c))
    return cam, poses


def write_text_model(folder, cam, poses, names):
    """A COLMAP text model of one camera and posed images, no points."""
    from scipy.spatial.transform import Rotation
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text(
        f"1 {cam.model_name} {cam.width} {cam.height} " + " ".join(repr(float(p)) for p in cam.params) + "\n")
    lines = []
    for k, ((R, t), name) in enumerate(zip(poses, names), 1):
        x, y, z, w = (float(v) for v in Rotation.from_matrix(R).as_quat())
        lines.append(f"{k} {w!r} {x!r} {y!r} {z!r} " + " ".join(repr(float(v)) for v in t) + f" 1 {name}\n")
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("")


# --- big models written straight to COLMAP binary files (benchmarks) ---------

def _write_model(folder, poses, X, rng, sigma=1.0, in_view=None):
    """A binary model in `folder` of PINHOLE 640x480 (f 500) cameras `poses`
    [(R, t)] seeing points X with pixel noise sigma; points seen fewer than
    twice are left out. in_view(i) -> candidate point indices for image i
    (default: all). Returns the number of observations."""
    from .io.colmap import write_model
    from .scene import Scene, csr, quaternion_from_rotation
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cam = camera("PINHOLE", 640, 480, [500.0, 500.0, 320.0, 240.0])
    kps, obs_p, obs_i, obs_j = [], [], [], []
    for i, (R, t) in enumerate(poses):
        cand = np.arange(len(X)) if in_view is None else in_view(i)
        xc = X[cand] @ R.T + t
        uv = xc[:, :2] / xc[:, 2:] * 500.0 + (320.0, 240.0)
        ok = (xc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
        idx = cand[ok]
        kps.append(uv[ok] + rng.normal(0, sigma, (len(idx), 2)))
        obs_p.append(idx)
        obs_i.append(np.full(len(idx), i, np.int64))
        obs_j.append(np.arange(len(idx), dtype=np.int64))
    p, im, j = np.concatenate(obs_p), np.concatenate(obs_i), np.concatenate(obs_j)
    order = np.lexsort((im, p))
    p, im, j = p[order], im[order], j[order]
    count = np.bincount(p, minlength=len(X))
    keep = count[p] >= 2
    pts = np.flatnonzero(count >= 2)
    scene = Scene.from_poses({1: cam}, np.arange(1, len(poses) + 1),
                             [f"img_{i:05d}.png" for i in range(len(poses))], np.ones(len(poses), np.int64),
                             quaternion_from_rotation(np.array([R for R, _ in poses])),
                             np.array([t for _, t in poses]), kps)
    scene = scene.with_points((pts + 1).astype(np.uint64), X[pts] + rng.normal(0, 0.05, (len(pts), 3)),
                              np.tile(np.array([200, 120, 40], np.uint8), (len(pts), 1)), np.zeros(len(pts)),
                              csr(count[pts]), im[keep], j[keep])
    write_model(scene, folder)
    return scene.num_observations


def write_strip_model(folder, n_points=100_000, n_images=200, seed=0, sigma=1.0):
    """`strip_model`'s scene (tracks of ~10) written straight to a binary
    model in `folder`, vectorised: 10 M observations in seconds. Returns
    the number of observations."""
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-3, n_images + 3, n_points), rng.uniform(-3, 3, n_points),
                         rng.uniform(6, 10, n_points)])
    X = X[np.argsort(X[:, 0])]
    poses = []
    for i in range(n_images):
        R = rotation(rng.normal(0, 0.01, 3))
        poses.append((R, -R @ np.array([i, rng.normal(0, 0.1), 0.0])))
    lo = np.searchsorted(X[:, 0], np.arange(n_images) - 8.0)
    hi = np.searchsorted(X[:, 0], np.arange(n_images) + 8.0)
    return _write_model(folder, poses, X, rng, sigma, lambda i: np.arange(lo[i], hi[i]))


def write_orbit_model(folder, n_points=2000, n_images=300, seed=0, sigma=1.0):
    """Long tracks (100-300 observations): `n_images` cameras on a ring
    around a compact cloud, each looking at it; every point is seen by each
    camera with probability 1/3 to 1. Returns the number of observations."""
    rng = np.random.default_rng(seed)
    X = rng.normal(0, 0.7, (n_points, 3))
    p_seen = rng.uniform(1 / 3, 1, n_points)
    poses = []
    for a in np.linspace(0, 2 * np.pi, n_images, endpoint=False):
        c = np.array([10 * np.sin(a), rng.normal(0, 0.5), 10 * np.cos(a)])
        poses.append(look_at(c, np.zeros(3)))
    return _write_model(folder, poses, X, rng, sigma,
                        lambda i: np.flatnonzero(rng.uniform(size=n_points) < p_seen))
