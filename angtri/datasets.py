"""Ground truth of the public benchmarks angtri is measured on: Middlebury
2014 stereo (calib.txt, PFM disparity) and Strecha's .camera files. Used by
the tests and benchmarks; nothing here is needed to run angtri."""
import json
from pathlib import Path

import numpy as np


def read_pfm(path):
    """(H, W) float32 of a PFM file, top row first (inf: unknown)."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"Pf":
            raise ValueError(f"{path}: not a one-channel PFM file")
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        data = np.fromfile(f, "<f4" if scale < 0 else ">f4").reshape(h, w)
    return data[::-1]  # PFM rows run bottom to top


def middlebury(scene_dir):
    """{K0, K1, width, height, baseline, doffs, disparity} of a Middlebury
    2014 scene (calib.txt writes `key=value` or `key= value`)."""
    d = Path(scene_dir)
    calib = {}
    for line in (d / "calib.txt").read_text().splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            calib[k.strip()] = v.strip()
    K0, K1 = (np.array(calib[k].strip("[]").replace(";", " ").split(), float).reshape(3, 3)
              for k in ("cam0", "cam1"))
    return {"K0": K0, "K1": K1, "width": int(calib["width"]), "height": int(calib["height"]),
            "baseline": float(calib["baseline"]), "doffs": float(calib["doffs"]),
            "disparity": read_pfm(d / "disp0GT.pfm")}


def middlebury_pose(scene, path):
    """Write a POSE.json for a Middlebury scene (camera 1 at +baseline along
    x; Middlebury's pixel centres are integers, COLMAP's at +0.5)."""
    def cam(K):
        return {"model": "PINHOLE", "width": scene["width"], "height": scene["height"],
                "params": [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]}
    Path(path).write_text(json.dumps({"camera0": cam(scene["K0"]), "camera1": cam(scene["K1"]),
                                      "R": np.eye(3).tolist(), "t": [-scene["baseline"], 0, 0]}))
    return path


def middlebury_depth_error(scene, X, u0, v0):
    """Relative depth error of points X (camera 0 frame) against the ground
    truth at their image-0 pixels (u0, v0, COLMAP convention); NaN where the
    ground truth is unknown."""
    disp = scene["disparity"][np.floor(v0).astype(int), np.floor(u0).astype(int)]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = scene["baseline"] * scene["K0"][0, 0] / (disp + scene["doffs"])
        rel = np.abs(X[:, 2] - z) / z
    return np.where(np.isfinite(disp), rel, np.nan)


def strecha_camera(path):
    """(K, R, t) cam_from_world of a Strecha .camera file (K; distortion;
    R camera-to-world; C; size), R projected back onto SO(3)."""
    v = np.array(Path(path).read_text().split(), float)
    K, Rwc, C = v[:9].reshape(3, 3), v[12:21].reshape(3, 3), v[21:24]
    U, _, Vt = np.linalg.svd(Rwc)  # printed to 6 digits
    R = (U @ Vt).T
    return K, R, -R @ C


def strecha_model(root, out):
    """Write a COLMAP text model of a Strecha scene's ground-truth cameras
    (one PINHOLE camera per image, principal point +0.5 for COLMAP's pixel
    convention, no points) into `out`; returns `out`."""
    from scipy.spatial.transform import Rotation
    root, out = Path(root), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cams, imgs = [], []
    for k, f in enumerate(sorted((root / "gt_dense_cameras").glob("*.camera")), 1):
        K, R, t = strecha_camera(f)
        K, t = K.tolist(), [float(v) for v in t]
        w, h = (int(v) for v in f.read_text().split()[-2:])
        cams.append(f"{k} PINHOLE {w} {h} {K[0][0]!r} {K[1][1]!r} {K[0][2] + 0.5!r} {K[1][2] + 0.5!r}")
        x, y, z, qw = (float(v) for v in Rotation.from_matrix(R).as_quat())
        imgs.append(f"{k} {qw!r} {x!r} {y!r} {z!r} {t[0]!r} {t[1]!r} {t[2]!r} {k} {f.name[:-len('.camera')]}\n")
    (out / "cameras.txt").write_text("\n".join(cams) + "\n")
    (out / "images.txt").write_text("\n".join(imgs) + "\n")
    (out / "points3D.txt").write_text("")
    return out
