"""`angtri triangulate` (defaults) on the real scenes with known poses, scored
on the written model as COLMAP's point_triangulator is: points, mean / median
reprojection error (pixels, recomputed by pycolmap from sparse/), share of
points whose mean error is over 2 px, wall time of the whole command; beside
the peer's numbers from issue 10 (pycolmap 4.2.1, this machine, two-view
tracks kept). Run: make bench (skips what ../shared/realdata lacks)."""
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import angtri  # noqa: F401  (zlib before pycolmap)
import pycolmap
from angtri import datasets

ROOT = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get("ANGTRI_REALDATA", ROOT.parent / "shared" / "realdata"))
PEER = {"Fountain-P11": (22667, 0.426, 0.310, 0.64, 137), "Lund door": (25709, 0.294, 0.192, 0.43, 136)}


def score(sparse):
    rec = pycolmap.Reconstruction(str(sparse))
    errs, per_point = [], []
    for p in rec.points3D.values():
        e = []
        for el in p.track.elements:
            im = rec.images[el.image_id]
            uv = rec.cameras[im.camera_id].img_from_cam(im.cam_from_world() * p.xyz)
            e.append(np.linalg.norm(uv - im.points2D[el.point2D_idx].xy))
        errs += e
        per_point.append(np.mean(e))
    errs, per_point = np.array(errs), np.array(per_point)
    return rec.num_points3D(), errs.mean(), np.median(errs), 100 * np.mean(per_point > 2)


def main():
    with tempfile.TemporaryDirectory() as tmp:
        scenes = []
        if (REAL / "strecha_fountain-P11").is_dir():
            model = datasets.strecha_model(REAL / "strecha_fountain-P11", Path(tmp) / "fountain_model")
            scenes.append(("Fountain-P11", model, REAL / "strecha_fountain-P11" / "images"))
        if (REAL / "lund_door_colmap").is_dir():
            scenes.append(("Lund door", REAL / "lund_door_colmap" / "colmap_ground_truth",
                           REAL / "lund_door_colmap" / "images"))
        if not scenes:
            print(f"no real scenes at {REAL}: skipped")
            return
        print("| scene | points | mean / median px | > 2 px | wall s | COLMAP (two-view kept): points, mean / median, > 2 px, wall |")
        print("|---|---|---|---|---|---|")
        for name, model, images in scenes:
            out = Path(tmp) / name.replace(" ", "_")
            t = time.perf_counter()
            p = subprocess.run([str(ROOT / ".venv" / "bin" / "angtri"), "triangulate", str(model),
                                "--images", str(images), "-o", str(out), "-q", *sys.argv[1:]],
                               capture_output=True, text=True)
            wall = time.perf_counter() - t
            if p.returncode:
                raise SystemExit(p.stderr)
            n, mean, med, over = score(out / "sparse")
            q = PEER[name]
            print(f"| {name} | {n} | {mean:.3f} / {med:.3f} | {over:.2f}% | {wall:.0f} | "
                  f"{q[0]}, {q[1]} / {q[2]}, {q[3]}%, {q[4]} s |")


if __name__ == "__main__":
    main()
