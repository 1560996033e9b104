"""A stand-in for a lab capture on a camera rig: 49 images of 1600x1200
(pinhole, f = 2400 px) from positions on a sphere around a target 0.65 m
away, in five rows of elevation 25-53 degrees and +-35 degrees of azimuth
(the layout of a structured-light rig's robot arm), looking into a corner
whose floor and two walls are tiled with the shared real photographs
(0.2 m a tile). Rendered by ray casting (2 x 2 rays a pixel), so the poses
are exact.

For the benchmarks only (`bench_triangulate.py --rig`): the scored
captures include a 49-image 1600x1200 lab scene that ../shared lacks.

Run: python benchmarks/rig_proxy.py OUT [--size 640x480 --images 47]
(writes OUT/images/*.jpg and the COLMAP text model OUT/sparse)."""
import argparse

import numpy as np

from angtri import synthetic
from street_proxy import REAL, photos, render, write_scene

LO, HI, TILE = np.array([-0.5, 0.0, -0.5]), np.array([0.8, 1.4, 0.8]), np.array([0.2, 0.2])
W, H, F = 1600, 1200, 2400.0
TARGET = np.array([-0.36, 0.08, -0.36])
ROWS = ((25, 11), (32, 11), (39, 10), (46, 9), (53, 8))   # elevation (degrees), positions


def poses(radius=0.65, seed=0):
    """cam_from_world (R, t) of the 49 positions, each looking at TARGET
    with a little jitter."""
    rng = np.random.default_rng(seed)
    out = []
    for el, n in ROWS:
        for az in np.linspace(-35, 35, n):
            e, a = np.radians(el), np.radians(45 + az)
            d = np.array([np.cos(e) * np.cos(a), np.sin(e), np.cos(e) * np.sin(a)])
            c = TARGET + radius * d
            R, _ = synthetic.look_at(c, TARGET + 0.01 * rng.normal(size=3), up=(0.0, -1.0, 0.0))
            out.append((R, -R @ c))
    return out


def main(out, real=REAL, size=(W, H), images=49):
    """Render the proxy (`images` of the rig's positions, first first, at
    `size` pixels, the field of view kept) into `out`; returns (model
    folder, images folder)."""
    import cv2
    textures = photos(real)
    if not textures:
        raise SystemExit(f"no photographs under {real}")
    w, h = size
    f = F * w / W
    cam = synthetic.camera("PINHOLE", w, h, [f, f, w / 2, h / 2])
    ps = poses()[:images]
    return write_scene(out, cam, ps, [f"rig_{k:03d}.jpg" for k in range(len(ps))],
                       lambda R, t: render(cam, R, t, textures, lo=LO, hi=HI, tile=TILE),
                       [cv2.IMWRITE_JPEG_QUALITY, 92])


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--size", default=f"{W}x{H}", help="WIDTHxHEIGHT (default %(default)s)")
    ap.add_argument("--images", type=int, default=49)
    a = ap.parse_args()
    main(a.out, size=tuple(int(v) for v in a.size.split("x")), images=a.images)
