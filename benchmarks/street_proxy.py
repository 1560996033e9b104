"""A stand-in for a handheld street video with known poses: `n` frames of
480x270 (pinhole, f = 400 px) walking 24 m down a street 8 m wide whose
facades and ground are tiled with the shared real photographs (Merton
College, Lund door, Fountain-P11; 5 x 3.6 m a tile), sky above; the camera
sways and turns as a hand-held one does. Rendered by ray casting
(2 x 2 rays a pixel), so the poses are exact.

For the benchmarks only (`bench_triangulate.py --proxy street`, and
`--proxy street1080` at 1920x1080): the scored captures include a 302-frame
480x270 street video that ../shared lacks, and the acceptance asks for 300
frames of 1920x1080 in 2 GB.

Run: python benchmarks/street_proxy.py OUT [--frames 302] [--size 1920x1080 --rays 1]
(writes OUT/images/*.jpg and the COLMAP text model OUT/sparse)."""
import argparse
import glob
import os
from pathlib import Path

import numpy as np

from angtri import synthetic
from angtri.cameras import cam_rays

ROOT = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get("ANGTRI_REALDATA", ROOT.parent / "shared" / "realdata"))
LO, HI = np.array([-4.0, -1.6, -6.0]), np.array([4.0, 9.0, 34.0])   # the street's box (m), camera height 1.6
TILE = np.array([5.0, 3.6])
W, H, F = 480, 270, 400.0


def photos(real=REAL, width=1536):
    import cv2
    paths = (sorted(glob.glob(str(real / "oxford_merton_college_I" / "images" / "*.jpg")))
             + sorted(glob.glob(str(real / "lund_door_colmap" / "images" / "*.JPG")))
             + sorted(glob.glob(str(real / "strecha_fountain-P11" / "images" / "*.jpg"))))
    out = []
    for p in paths:
        im = cv2.imread(p)
        s = width / im.shape[1]
        out.append(cv2.resize(im, None, fx=s, fy=s, interpolation=cv2.INTER_AREA))
    return out


def render(cam, R, t, textures, ss=2, lo=LO, hi=HI, tile=TILE):
    """BGR uint8 frame of camera `cam` with cam_from_world (R, t), inside
    the box lo..hi (m) whose faces are tiled with `textures`, `tile` (m) a
    tile; its top face (+y) is sky."""
    LO, HI, TILE = np.asarray(lo, float), np.asarray(hi, float), np.asarray(tile, float)
    import cv2
    u, v = np.meshgrid((np.arange(cam.width * ss) + 0.5) / ss, (np.arange(cam.height * ss) + 0.5) / ss)
    d = cam_rays(cam, np.column_stack([u.ravel(), v.ravel()])) @ R
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = -R.T @ t
    dd = np.where(np.abs(d) < 1e-12, 1e-12, d)
    far = np.maximum((LO - c) / dd, (HI - c) / dd)
    axis = np.argmin(far, 1)
    p = c + far[np.arange(len(d)), axis][:, None] * d
    side = d[np.arange(len(d)), axis] > 0
    out = np.zeros((len(p), 3), np.float32)
    sky = (axis == 1) & side
    out[sky] = (235, 200, 170)
    for a in range(3):
        for sg in (False, True):
            sel = (axis == a) & (side == sg) & ~sky
            if not sel.any():
                continue
            if a == 1:     # the ground
                uu, vv = p[sel, 0] - LO[0], p[sel, 2] - LO[2]
            elif a == 0:   # the facades
                uu, vv = p[sel, 2] - LO[2], HI[1] - p[sel, 1]
            else:          # the street's two ends
                uu, vv = p[sel, 0] - LO[0], HI[1] - p[sel, 1]
            iu, iv = np.floor(uu / TILE[0]).astype(int), np.floor(vv / TILE[1]).astype(int)
            which = (iu * 7 + iv * 3 + a * 11 + sg * 5) % len(textures)
            fu, fv = uu / TILE[0] - iu, vv / TILE[1] - iv
            res = np.zeros((sel.sum(), 3), np.float32)
            for k in np.unique(which):
                m = which == k
                tex = textures[k]
                tx, ty = (fu[m] * (tex.shape[1] - 1)).astype(np.float32), (fv[m] * (tex.shape[0] - 1)).astype(np.float32)
                n, cols = len(tx), 1024   # remap wants maps under 32767 rows
                pad = (-n) % cols
                mx, my = (np.append(q, np.zeros(pad, np.float32)).reshape(-1, cols) for q in (tx, ty))
                res[m] = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).reshape(-1, 3)[:n]
            out[sel] = res
    img = out.reshape(cam.height, ss, cam.width, ss, 3).mean(axis=(1, 3))
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def poses(n, seed=0):
    """cam_from_world (R, t) of each frame: forward along +z, swaying 0.8 m
    and turning +-34 degrees, with a little jitter."""
    rng = np.random.default_rng(seed)
    flip = np.diag([-1.0, -1.0, 1.0])   # camera y down, the world's y up
    out = []
    for k in range(n):
        s = k / max(n - 1, 1)
        c = np.array([0.8 * np.sin(3 * np.pi * s), 0.05 * np.sin(40 * s), 24.0 * s])
        yaw = 0.6 * np.sin(4 * np.pi * s) + 0.01 * rng.normal()
        pitch = 0.08 * np.sin(6 * np.pi * s) + 0.01 * rng.normal()
        R = flip @ (synthetic.rotation([0.0, yaw, 0.0]) @ synthetic.rotation([pitch, 0.0, 0.0])).T
        out.append((R, -R @ c))
    return out


def main(out, frames=302, real=REAL, size=(W, H), ss=2):
    """Render the proxy (`size` pixels, the field of view kept; `ss` x `ss`
    rays a pixel) into `out`; returns (model folder, images folder)."""
    import cv2
    w, h = size
    textures = photos(real, width=max(1536, min(3 * w, 3072)))
    if not textures:
        raise SystemExit(f"no photographs under {real}")
    f = F * w / W
    cam = synthetic.camera("PINHOLE", w, h, [f, f, w / 2, h / 2])
    return write_scene(out, cam, poses(frames), [f"frame_{k:05d}.jpg" for k in range(frames)],
                       lambda R, t: render(cam, R, t, textures, ss), [cv2.IMWRITE_JPEG_QUALITY, 92])


def write_scene(out, cam, poses, names, frame, params=()):
    """`frame(R, t)` (a BGR uint8 image) of each pose written to
    out/images/NAME, and the COLMAP text model of the camera and poses to
    out/sparse; returns (model folder, images folder)."""
    import cv2
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    for (R, t), name in zip(poses, names):
        cv2.imwrite(str(out / "images" / name), frame(R, t), list(params))
    synthetic.write_text_model(out / "sparse", cam, poses, names)
    return out / "sparse", out / "images"


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--frames", type=int, default=302)
    ap.add_argument("--size", default=f"{W}x{H}", help="WIDTHxHEIGHT (default %(default)s)")
    ap.add_argument("--rays", type=int, default=2, help="rays a pixel along each axis (default %(default)s)")
    a = ap.parse_args()
    main(a.out, a.frames, size=tuple(int(v) for v in a.size.split("x")), ss=a.rays)
