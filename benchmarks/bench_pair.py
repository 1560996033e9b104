"""`angtri pair` (defaults: the verified matcher) on the Middlebury 2014
quarter-size scenes, scored against ground-truth disparity (correct: relative
depth error <= 5%, gross: > 5%), and on a full-size Fountain-P11 pair; whole
command wall time. Run: make bench (skips what ../shared/realdata lacks).
Pass --matcher fast to score the previous matcher."""
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import angtri  # noqa: F401
from angtri import datasets

ROOT = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get("ANGTRI_REALDATA", ROOT.parent / "shared" / "realdata"))
SCENES = ["Adirondack", "ArtL", "Jadeplant", "Piano", "Pipes", "Playroom", "Recycle", "Shelves", "Vintage"]
BEFORE = {"Adirondack": (859, 819, 3.9), "ArtL": (212, 192, 9.4), "Jadeplant": (428, 404, 4.3),
          "Piano": (902, 826, 5.0), "Pipes": (1311, 1200, 7.0), "Playroom": (937, 853, 3.9),
          "Recycle": (342, 305, 7.0), "Shelves": (680, 618, 4.2), "Vintage": (1194, 1165, 1.3)}


def run_pair(img0, img1, pose, out, extra):
    t = time.perf_counter()
    p = subprocess.run([str(ROOT / ".venv" / "bin" / "angtri"), "pair", str(img0), str(img1),
                        "--pose", str(pose), "-o", str(out), "-q", *extra], capture_output=True, text=True)
    if p.returncode:
        raise SystemExit(p.stderr)
    return time.perf_counter() - t


def ply_fields(path, names):

    from trimesh.exchange.ply import load_ply
    with open(path, "rb") as f:
        d = load_ply(f)
    v = d["metadata"]["_ply_raw"]["vertex"]["data"]
    return {n: np.asarray(v[n], float) for n in names}


def main():
    extra = sys.argv[1:]
    d = REAL / "middlebury2014_Q"
    if not d.is_dir():
        print(f"no Middlebury scenes at {d}: skipped")
        return
    print("| scene | points | correct | gross | median error | before: points / correct / gross | correct x | wall s |")
    print("|---|---|---|---|---|---|---|---|")
    tot, tot_before = 0, 0
    with tempfile.TemporaryDirectory() as tmp:
        for name in SCENES:
            sd = d / name
            if not sd.is_dir():
                continue
            sc = datasets.middlebury(sd)
            pose = datasets.middlebury_pose(sc, Path(tmp) / f"{name}.json")
            out = Path(tmp) / name
            wall = run_pair(sd / "im0.png", sd / "im1.png", pose, out, extra)
            f = ply_fields(out / "points.ply", ["x", "y", "z", "u0", "v0"])
            X = np.stack([f["x"], f["y"], f["z"]], 1)
            rel = datasets.middlebury_depth_error(sc, X, f["u0"], f["v0"])
            rel = rel[np.isfinite(rel)]
            correct = int((rel <= 0.05).sum())
            b = BEFORE[name]
            tot += correct
            tot_before += b[1]
            print(f"| {name} | {len(rel)} | {correct} | {100 * np.mean(rel > 0.05):.2f}% | "
                  f"{100 * np.median(rel):.3f}% | {b[0]} / {b[1]} / {b[2]}% | {correct / b[1]:.2f} | {wall:.1f} |")
        print(f"total correct: {tot} (before {tot_before}, x{tot / tot_before:.2f})")
        fd = REAL / "strecha_fountain-P11"
        if fd.is_dir():
            K, R0, t0 = datasets.strecha_camera(fd / "gt_dense_cameras" / "0004.jpg.camera")
            _, R1, t1 = datasets.strecha_camera(fd / "gt_dense_cameras" / "0005.jpg.camera")
            import json
            R = R1 @ R0.T
            cam = {"model": "PINHOLE", "width": 3072, "height": 2048,
                   "params": [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]}
            pose = Path(tmp) / "fountain.json"
            pose.write_text(json.dumps({"camera0": cam, "R": R.tolist(), "t": (t1 - R @ t0).tolist()}))
            wall = run_pair(fd / "images" / "0004.jpg", fd / "images" / "0005.jpg", pose,
                            Path(tmp) / "fountain", extra)
            n = len(ply_fields(Path(tmp) / "fountain" / "points.ply", ["x"])["x"])
            print(f"Fountain-P11 0004-0005 (3072x2048): {n} points, whole command {wall:.1f} s")


if __name__ == "__main__":
    main()
