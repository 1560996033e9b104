"""A stand-in for a lab capture of a weakly textured object: 47 images of
640x480 (pinhole, f = 1520 px) on a ring around a small plaster-like
temple (a base, eight columns, a roof; 0.1 m across) against a black
background, 30 degrees above it, one every 7.7 degrees (the layout of a
spherical gantry's ring). The surfaces are the shared real photographs at
0.6 of their contrast (--contrast) on a light grey, shaded by a distant
light, the frames blurred by 0.8 px, so SIFT finds what it finds on
plaster: the shading's edges and a weak grain.
Rendered by ray casting (2 x 2 rays a pixel), so the poses are exact.

For the benchmarks only (`bench_triangulate.py --ring`): the scored
captures include a 47-image 640x480 lab scene that ../shared lacks.

Run: python benchmarks/ring_proxy.py OUT [--contrast 0.6]"""
import argparse

import numpy as np

from angtri import synthetic
from angtri.cameras import cam_rays
from street_proxy import REAL, photos, write_scene

W, H, F = 640, 480, 1520.0
LIGHT = np.array([0.4, 0.8, 0.45]) / np.linalg.norm([0.4, 0.8, 0.45])


def boxes():
    """(lo, hi) corners (m) of the temple's parts."""
    out = [((-0.05, 0.0, -0.035), (0.05, 0.012, 0.035)),      # the base
           ((-0.055, 0.062, -0.04), (0.055, 0.072, 0.04)),    # the roof
           ((-0.03, 0.072, -0.02), (0.03, 0.085, 0.02))]      # its ridge
    for x in (-0.04, -0.0135, 0.0135, 0.04):
        for z in (-0.025, 0.025):
            out.append(((x - 0.006, 0.012, z - 0.006), (x + 0.006, 0.062, z + 0.006)))
    return [(np.array(a), np.array(b)) for a, b in out]


def render(cam, R, t, textures, ss=2, contrast=0.6, blur=0.8, chunk=1 << 21):
    """BGR uint8 frame of camera `cam` with cam_from_world (R, t): the
    photographs at `contrast` of theirs, the frame blurred by a Gaussian of
    `blur` px (the optics). Cast `chunk` rays at a time, only those that
    meet the temple's bounding box against its parts."""
    import cv2
    c = -R.T @ t
    parts = boxes()
    lo_all, hi_all = np.min([lo for lo, _ in parts], 0), np.max([hi for _, hi in parts], 0)
    n = cam.width * ss * cam.height * ss
    out = np.full((n, 3), 12.0, np.float32)   # the black cloth
    for s0 in range(0, n, chunk):
        k = np.arange(s0, min(n, s0 + chunk))
        u, v = (k % (cam.width * ss) + 0.5) / ss, (k // (cam.width * ss) + 0.5) / ss
        d = cam_rays(cam, np.column_stack([u, v])) @ R
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        dd = np.where(np.abs(d) < 1e-12, 1e-12, d)
        a, b = (lo_all - c) / dd, (hi_all - c) / dd
        meet = (np.minimum(a, b).max(1) <= np.maximum(a, b).min(1)) & (np.maximum(a, b).min(1) > 0)
        k, d, dd = k[meet], d[meet], dd[meet]
        best = np.full(len(d), np.inf)
        which, axis = np.full(len(d), -1), np.zeros(len(d), int)
        for j, (lo, hi) in enumerate(parts):
            a, b = (lo - c) / dd, (hi - c) / dd
            near = np.minimum(a, b)
            tn, tf = near.max(1), np.maximum(a, b).min(1)
            hit = (tn <= tf) & (tn > 0) & (tn < best)
            best[hit], which[hit], axis[hit] = tn[hit], j, near[hit].argmax(1)
        sel = which >= 0
        out[k[sel]] = _surface(c + best[sel, None] * d[sel], d[sel], axis[sel], which[sel], textures, contrast)
    img = out.reshape(cam.height, ss, cam.width, ss, 3).mean(axis=(1, 3))
    img = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    return cv2.GaussianBlur(img, (0, 0), blur) if blur > 0 else img


def _surface(p, d, ax, which, textures, contrast):
    """BGR float32 of the surface points p (world, m) seen along d, on the
    faces normal to world axis ax of the parts `which`."""
    import cv2
    normal = np.zeros((len(p), 3))
    normal[np.arange(len(ax)), ax] = -np.sign(d[np.arange(len(ax)), ax])
    shade = 0.35 + 0.65 * np.clip(normal @ LIGHT, 0, 1)
    # texture coordinates: the two world axes across the face, 5 cm a tile
    uu = np.where(ax == 0, p[:, 2], p[:, 0]) / 0.05
    vv = np.where(ax == 1, p[:, 2], p[:, 1]) / 0.05
    tex = np.zeros(len(ax), np.float32)
    tile = (np.floor(uu).astype(int) * 7 + np.floor(vv).astype(int) * 3 + ax * 11 + which * 5) % len(textures)
    for k in np.unique(tile):
        m = tile == k
        g = textures[k]
        tx = ((uu[m] % 1) * (g.shape[1] - 1)).astype(np.float32)
        ty = ((vv[m] % 1) * (g.shape[0] - 1)).astype(np.float32)
        n, cols = len(tx), 1024
        pad = (-n) % cols
        mx, my = (np.append(q, np.zeros(pad, np.float32)).reshape(-1, cols) for q in (tx, ty))
        tex[m] = cv2.remap(g, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).ravel()[:n]
    return ((200 + contrast * (tex - 128)) * shade)[:, None] * np.array([0.97, 1.0, 1.0], np.float32)


def poses(n=47, radius=0.42, elevation=30.0, seed=0, phase=0.0, rng=None):
    """cam_from_world (R, t) of each image, one every 360/n degrees from
    `phase` of that step, looking at the temple's middle (jittered by
    `rng`, default one seeded with `seed`)."""
    rng = np.random.default_rng(seed) if rng is None else rng
    target = np.array([0.0, 0.04, 0.0])
    out = []
    for k in range(n):
        a, e = 2 * np.pi * (k + phase) / n, np.radians(elevation + 0.5 * rng.normal())
        c = target + radius * np.array([np.cos(e) * np.cos(a), np.sin(e), np.cos(e) * np.sin(a)])
        R, _ = synthetic.look_at(c, target + 0.002 * rng.normal(size=3), up=(0.0, -1.0, 0.0))
        out.append((R, -R @ c))
    return out


def main(out, real=REAL, images=47, contrast=0.6):
    """Render the proxy into `out`; returns (model folder, images folder)."""
    import cv2
    textures = [cv2.cvtColor(p, cv2.COLOR_BGR2GRAY) for p in photos(real, width=512)]
    if not textures:
        raise SystemExit(f"no photographs under {real}")
    cam = synthetic.camera("PINHOLE", W, H, [F, F, W / 2, H / 2])
    ps = poses(images)
    return write_scene(out, cam, ps, [f"ring_{k:03d}.png" for k in range(len(ps))],
                       lambda R, t: render(cam, R, t, textures, contrast=contrast))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--images", type=int, default=47)
    ap.add_argument("--contrast", type=float, default=0.6, help="of the photographs' (default %(default)s)")
    a = ap.parse_args()
    main(a.out, images=a.images, contrast=a.contrast)
