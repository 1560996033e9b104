"""How `angtri triangulate` scales with the number of frames: a rendered
hand-held walk down a street at 640x480 (`street_proxy.render`, the shared
real photographs as facades and ground), the same motion per frame however
long the walk (0.08 m a frame, swaying and turning with periods in frames,
the street as long as the walk), triangulated at each length asked for with
the defaults. Prints points, wall time per frame and the peak of the
process tree's proportional set size (`bench_triangulate.timed`) at each
length, and each length's time per frame against the shortest's.

Run: python benchmarks/bench_scaling.py [--frames 300 --frames 3000] [--keep DIR]
(the renders, about 0.1 s a frame, go to a temporary folder, or to DIR and
are reused from there)."""
import argparse
import tempfile
from pathlib import Path

import numpy as np

import angtri  # noqa: F401  (zlib before pycolmap)
from angtri import synthetic

import street_proxy
from bench_triangulate import ROOT, REAL, score, timed

W, H, F = 640, 480, 500.0
STEP = 0.08   # metres a frame (the 302-frame street proxy's 24 m walk)


def poses(n, seed=0):
    """cam_from_world (R, t) of each frame: forward along +z, STEP a frame,
    swaying 0.8 m (every 200 frames) and turning +-34 degrees (every 150),
    a little jitter."""
    rng = np.random.default_rng(seed)
    flip = np.diag([-1.0, -1.0, 1.0])   # camera y down, the world's y up
    out = []
    for k in range(n):
        c = np.array([0.8 * np.sin(2 * np.pi * k / 200), 0.05 * np.sin(k / 7.5), STEP * k])
        yaw = 0.6 * np.sin(2 * np.pi * k / 150) + 0.01 * rng.normal()
        pitch = 0.08 * np.sin(2 * np.pi * k / 100) + 0.01 * rng.normal()
        R = flip @ (synthetic.rotation([0.0, yaw, 0.0]) @ synthetic.rotation([pitch, 0.0, 0.0])).T
        out.append((R, -R @ c))
    return out


def render(out, n):
    """The walk of `n` frames into `out` (reused where it is there already):
    (model folder, images folder)."""
    import cv2
    out = Path(out)
    if (out / "sparse" / "images.txt").is_file() and len(list((out / "images").glob("*.jpg"))) == n:
        return out / "sparse", out / "images"
    textures = street_proxy.photos(REAL, width=1920)
    if not textures:
        raise SystemExit(f"no photographs under {REAL}")
    cam = synthetic.camera("PINHOLE", W, H, [F, F, W / 2, H / 2])
    lo, hi = np.array([-4.0, -1.6, -6.0]), np.array([4.0, 9.0, STEP * n + 10.0])
    return street_proxy.write_scene(out, cam, poses(n), [f"frame_{k:05d}.jpg" for k in range(n)],
                                    lambda R, t: street_proxy.render(cam, R, t, textures, 1, lo, hi),
                                    [cv2.IMWRITE_JPEG_QUALITY, 92])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, action="append", help="walk lengths (default 300 and 3000)")
    ap.add_argument("--keep", type=Path, help="render into (and reuse from) this folder")
    a = ap.parse_args()
    lengths = sorted(a.frames or [300, 3000])
    with tempfile.TemporaryDirectory() as tmp:
        base = a.keep or Path(tmp)
        print("| frames | points | mean px | obs > 4 px | wall s | s a frame | x shortest | peak MB |")
        print("|---|---|---|---|---|---|---|---|")
        first = None
        for n in lengths:
            model, images = render(base / f"walk{n}", n)
            out = Path(tmp) / f"out{n}"
            wall, mb = timed([ROOT / ".venv" / "bin" / "angtri", "triangulate", model, "--images", images,
                              "-o", out, "-q"])
            pts, mean, _, over = score(out / "sparse")
            first = first or wall / n
            print(f"| {n:,} | {pts:,} | {mean:.3f} | {over} | {wall:.0f} | {wall / n:.3f} | "
                  f"{wall / n / first:.2f} | {mb:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
