"""A stand-in for a DSLR capture of a museum object: 119 images of
3648x3648 (pinhole, f = 8664 px) on three rings around the small temple of
`ring_proxy.py` (0.1 m across, filling about 70% of the frame), 40, 40 and
39 images at 10, 30 and 50 degrees of elevation, 0.42 m away. Its surfaces
are the shared real photographs at 0.8 of their contrast on a light grey,
shaded by a distant light, against a black cloth.
Rendered by ray casting (one ray a pixel), so the poses are exact.

For the benchmarks only (`bench_triangulate.py --proxy museum`): the
scored captures include a 119-image 3648x3648 DSLR object that ../shared
lacks; the issue bounds its peak memory (4 GB).

Run: python benchmarks/museum_proxy.py OUT [--size 3648 --images 119]
(writes OUT/images/*.jpg and the COLMAP text model OUT/sparse)."""
import argparse

import numpy as np

import ring_proxy
from angtri import synthetic
from street_proxy import REAL, photos, write_scene

SIZE, F = 3648, 8664.0
RINGS = ((10.0, 40), (30.0, 40), (50.0, 39))   # elevation (degrees), images


def poses(seed=0):
    """cam_from_world (R, t) of the rings' images (`ring_proxy.poses`, each
    ring half a step round from the last)."""
    rng = np.random.default_rng(seed)
    return [p for r, (elevation, n) in enumerate(RINGS)
            for p in ring_proxy.poses(n, elevation=elevation, phase=0.5 * r, rng=rng)]


def main(out, real=REAL, size=SIZE, images=None):
    """Render the proxy (the first `images` of its poses, all by default,
    `size` pixels square, the field of view kept) into `out`; returns
    (model folder, images folder)."""
    import cv2
    textures = [cv2.cvtColor(p, cv2.COLOR_BGR2GRAY) for p in photos(real, width=1536)]
    if not textures:
        raise SystemExit(f"no photographs under {real}")
    f = F * size / SIZE
    cam = synthetic.camera("PINHOLE", size, size, [f, f, size / 2, size / 2])
    ps = poses()[:images]
    return write_scene(out, cam, ps, [f"museum_{k:03d}.jpg" for k in range(len(ps))],
                       lambda R, t: ring_proxy.render(cam, R, t, textures, ss=1, contrast=0.8, blur=0.0),
                       [cv2.IMWRITE_JPEG_QUALITY, 92])


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--size", type=int, default=SIZE, help="pixels a side (default %(default)s)")
    ap.add_argument("--images", type=int, default=None, help="the first N poses (default: all 119)")
    a = ap.parse_args()
    main(a.out, size=a.size, images=a.images)
