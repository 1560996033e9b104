"""`angtri triangulate` (defaults) on the real scenes with known poses against
COLMAP's point_triangulator on the same poses and images
(../shared/tools/peer_point_triangulator.py, two-view tracks kept), both run
here one after the other and scored alike on the written models: points,
mean / median reprojection error (pixels, recomputed by pycolmap from the
model), observations over 4 px, wall time and peak memory of each command.

Run: make bench, or python benchmarks/bench_triangulate.py [--no-peer]
[--scene NAME ...] (skips what ../shared/realdata lacks)."""
import argparse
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
PEER = Path(os.environ.get("ANGTRI_TOOLS", ROOT.parent / "shared" / "tools")) / "peer_point_triangulator.py"
# a child's peak resident memory: the only child of a small wrapper
TIMED = ("import resource, subprocess, sys, time; t = time.perf_counter(); "
         "rc = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE).returncode; "
         "print(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, rc)")


def timed(cmd):
    """(wall s, peak MB) of the command, or SystemExit with its stderr."""
    p = subprocess.run([sys.executable, "-c", TIMED, *map(str, cmd)], capture_output=True, text=True)
    wall, kb, rc = p.stdout.split()
    if int(rc):
        raise SystemExit(f"{cmd[0]} failed: {p.stderr[-2000:]}")
    return float(wall), int(kb) / 1024


def score(sparse):
    """(points, mean px, median px, observations over 4 px) by pycolmap's projection."""
    rec = pycolmap.Reconstruction(str(sparse))
    errs = []
    for p in rec.points3D.values():
        for el in p.track.elements:
            im = rec.images[el.image_id]
            uv = rec.cameras[im.camera_id].img_from_cam(im.cam_from_world() * p.xyz)
            errs.append(np.linalg.norm(uv - im.points2D[el.point2D_idx].xy))
    errs = np.array(errs)
    return rec.num_points3D(), errs.mean(), np.median(errs), int((errs > 4).sum())


def scenes(tmp):
    out = []
    if (REAL / "phone_beer_video_colmap").is_dir():
        d = REAL / "phone_beer_video_colmap"
        out.append(("phone video (71 frames 720x1280)", d / "sparse" / "0", d / "images"))
    if (REAL / "lund_door_colmap").is_dir():
        d = REAL / "lund_door_colmap"
        out.append(("Lund door (12 images)", d / "colmap_ground_truth", d / "images"))
    if (REAL / "strecha_fountain-P11").is_dir():
        model = datasets.strecha_model(REAL / "strecha_fountain-P11", Path(tmp) / "fountain_model")
        out.append(("Fountain-P11 (11 images 3072x2048)", model, REAL / "strecha_fountain-P11" / "images"))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--scene", action="append", help="only scenes whose name starts with this")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        todo = [s for s in scenes(tmp) if not a.scene or any(s[0].startswith(n) for n in a.scene)]
        if not todo:
            print(f"no real scenes at {REAL}: skipped")
            return
        peer = PEER.is_file() and not a.no_peer
        print("| scene | run | points | mean / median px | obs > 4 px | wall s | peak MB |")
        print("|---|---|---|---|---|---|---|")
        for name, model, images in todo:
            runs = [("angtri", [ROOT / ".venv" / "bin" / "angtri", "triangulate", model, "--images", images,
                                "-o", Path(tmp) / "a", "-q"], Path(tmp) / "a" / "sparse")]
            if peer:
                runs.append(("COLMAP", [sys.executable, PEER, model, images, Path(tmp) / "p",
                                        "--ignore-two-view-tracks", "0"], Path(tmp) / "p" / "triangulated"))
            for who, cmd, sparse in runs:
                wall, mb = timed(cmd)
                n, mean, med, over = score(sparse)
                print(f"| {name} | {who} | {n:,} | {mean:.3f} / {med:.3f} | {over} | {wall:.1f} | {mb:,.0f} |",
                      flush=True)
                subprocess.run(["rm", "-rf", str(sparse.parent)])


if __name__ == "__main__":
    main()
