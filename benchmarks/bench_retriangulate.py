"""`angtri retriangulate` at scale, all in one run (issue 11):

- the CLI's wall time and peak memory on Lund door (73 k observations, when
  the real data is there), and on synthetic strip models of 1 M and 10 M
  observations written here by `synthetic.write_strip_model` (nothing stored),
  against pycolmap's read + write_binary of the same model, timed in the
  same run;
- in process, `angtri.retriangulate` against pycolmap.estimate_triangulation
  called track by track (COLMAP's estimator loop), on short tracks (the 1 M
  model, ~10 per track) and long ones (`write_orbit_model`: 100-300 per
  track).
Run: make bench (ANGTRI_BENCH_10M=0 skips the 10 M model)."""
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import angtri  # noqa: F401  (system zlib before pycolmap)
import numpy as np
import pycolmap

from angtri import synthetic
from angtri.cameras import track_rays
from angtri.io.colmap import read_model
from angtri.tracks import retriangulate_tracks

REALDATA = Path(os.environ.get("ANGTRI_REALDATA", Path(__file__).resolve().parents[2] / "shared" / "realdata"))


def cli(model, out, *args):
    """(wall s, peak RSS GiB) of one `angtri retriangulate` run."""
    t = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "angtri", "retriangulate", str(model), "-o", str(out),
                          "-q", *args])
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t
    if status:
        raise SystemExit(f"angtri retriangulate {model} failed")
    return wall, usage.ru_maxrss / 2**20


def pycolmap_io(model, tmp):
    t = time.perf_counter()
    rec = pycolmap.Reconstruction(str(model))
    out = Path(tmp) / "pycolmap_out"
    out.mkdir(exist_ok=True)
    rec.write_binary(str(out))
    return time.perf_counter() - t


def estimator_loop(rec):
    """Seconds of COLMAP's estimator over every track, with the gathering
    of its inputs from the Reconstruction a caller has to do (also alone)."""
    opts = pycolmap.EstimateTriangulationOptions()
    opts.min_tri_angle, opts.ransac.max_error = math.radians(1.5), math.radians(2.0)
    t = time.perf_counter()
    cams = {i: rec.cameras[im.camera_id] for i, im in rec.images.items()}
    poses = {i: im.cam_from_world() for i, im in rec.images.items()}
    kps = {i: im.points2D for i, im in rec.images.items()}
    inputs = []
    for p in rec.points3D.values():
        els = p.track.elements
        inputs.append((np.array([kps[e.image_id][e.point2D_idx].xy for e in els]),
                       [poses[e.image_id] for e in els], [cams[e.image_id] for e in els]))
    gather = time.perf_counter() - t
    t = time.perf_counter()
    for xy, ps, cs in inputs:
        pycolmap.estimate_triangulation(xy, ps, cs, opts)
    return gather + time.perf_counter() - t, time.perf_counter() - t


def in_process(model, label):
    rec = pycolmap.Reconstruction(str(model))
    scene = read_model(model)
    rays = track_rays(scene)
    L = scene.track_lengths
    retriangulate_tracks(scene, rays)   # load the kernels
    rows = []
    for refine in ("angular", "none"):
        t = time.perf_counter()
        retriangulate_tracks(scene, rays, refine=refine)
        rows.append((refine, time.perf_counter() - t))
    theirs, est = estimator_loop(rec)
    print(f"  {label}: {len(L):,} tracks, length {L.min()}-{L.max()} (mean {L.mean():.1f}); "
          f"COLMAP's estimator loop {theirs:.2f} s ({est:.2f} s without gathering its inputs)")
    for refine, ours in rows:
        print(f"    tracks.retriangulate_tracks, refine {refine:<8} {ours:6.2f} s   "
              f"{theirs / ours:5.1f}x the loop ({est / ours:.1f}x the estimator alone)")


def main():
    with tempfile.TemporaryDirectory(prefix="angtri-bench-") as tmp:
        tmp = Path(tmp)
        models = []
        lund = REALDATA / "lund_door_colmap" / "colmap_ground_truth"
        if lund.is_dir():
            models.append(("Lund door", lund))
        sizes = [("1 M", 100_000)] + ([("10 M", 1_000_000)] if os.environ.get("ANGTRI_BENCH_10M") != "0" else [])
        for label, n in sizes:
            # in a child process: this one stays small, so that the CLI
            # children it forks do not start with (and count) its memory
            t = time.perf_counter()
            m = subprocess.run([sys.executable, "-c", "import sys; from angtri import synthetic; print("
                                "synthetic.write_strip_model(sys.argv[1], int(sys.argv[2]), 200, seed=0))",
                                str(tmp / label.replace(" ", "")), str(n)],
                               check=True, capture_output=True, text=True).stdout.strip()
            print(f"wrote the {label} model ({int(m):,} observations) in {time.perf_counter() - t:.1f} s")
            models.append((f"strip, {label}", tmp / label.replace(" ", "")))
        cli(models[0][1], tmp / "warm")   # the kernel cache is warm from here on
        print("retriangulate CLI (default: l1, refine angular), wall and peak memory; "
              "pycolmap read + write_binary of the same model in this run:")
        print(f"  {'model':<16}{'observations':>14}{'CLI wall':>10}{'peak RSS':>10}{'pycolmap':>10}{'ratio':>7}")
        for label, model in models:
            n = pycolmap.Reconstruction(str(model)).compute_num_observations()
            wall, rss = cli(model, tmp / f"out-{label}")
            io = pycolmap_io(model, tmp)
            print(f"  {label:<16}{n:>14,}{wall:>9.2f}s{rss:>8.2f}GiB{io:>9.2f}s{wall / io:>6.1f}x")
        print("in process against COLMAP's estimator, track by track (short and long tracks):")
        in_process(tmp / "1M", "short tracks (1 M model)")
        synthetic.write_orbit_model(tmp / "orbit", 2000, 300, seed=0)
        in_process(tmp / "orbit", "long tracks (orbit model)")


if __name__ == "__main__":
    main()
