"""angtri.retriangulate against pycolmap.estimate_triangulation called track
by track, in the same process, on a synthetic model of ~1 M observations
(200 images, ~100 k points, mean track length ~10), and the whole
`angtri retriangulate` CLI run on that model written to disk (wall time and
peak memory). Run: make bench"""
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import angtri  # noqa: F401  (system zlib before pycolmap)
import numpy as np
import pycolmap

from angtri import synthetic
from bench_kernels import best_of  # same folder


def colmap_inputs(rec):
    """What a track-by-track caller has to gather from the Reconstruction."""
    cams = {i: rec.cameras[im.camera_id] for i, im in rec.images.items()}
    poses = {i: im.cam_from_world() for i, im in rec.images.items()}
    kps = {i: im.points2D for i, im in rec.images.items()}
    out = []
    for p in rec.points3D.values():
        els = p.track.elements
        out.append((np.array([kps[e.image_id][e.point2D_idx].xy for e in els]),
                    [poses[e.image_id] for e in els], [cams[e.image_id] for e in els]))
    return out


def main(n_points=100_000, n_images=200):
    rec, _ = synthetic.strip_model(n_points, n_images, seed=0)
    m = rec.compute_num_observations()
    print(f"retriangulate: synthetic strip model, {rec.num_reg_images()} images, "
          f"{rec.num_points3D():,} tracks, {m:,} observations (mean track {m / rec.num_points3D():.1f})")
    angtri.retriangulate(rec)  # compile / load the kernels
    ours = best_of(lambda: angtri.retriangulate(rec), 3)
    ours_nr = best_of(lambda: angtri.retriangulate(rec, refine=False), 3)

    opts = pycolmap.EstimateTriangulationOptions()
    opts.min_tri_angle, opts.ransac.max_error = math.radians(1.5), math.radians(2.0)
    t = time.perf_counter()
    inputs = colmap_inputs(rec)
    gather = time.perf_counter() - t

    def estimate():
        for xy, poses, cams in inputs:
            pycolmap.estimate_triangulation(xy, poses, cams, opts)
    est = best_of(estimate, 2)
    theirs = gather + est
    print(f"  angtri.retriangulate (l1, refine)       {ours:6.2f} s")
    print(f"  angtri.retriangulate (l1, --no-refine)  {ours_nr:6.2f} s")
    print(f"  estimate_triangulation, track by track  {theirs:6.2f} s "
          f"(gathering inputs {gather:.2f} s + estimating {est:.2f} s)")
    print(f"  ratio: {theirs / ours:.2f}x with refine, {theirs / ours_nr:.2f}x without "
          f"(against the estimator alone: {est / ours:.2f}x, {est / ours_nr:.2f}x)")

    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "model"
        model.mkdir()
        rec.write_binary(str(model))
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "angtri.cli.main", "retriangulate", str(model),
                        "-o", str(Path(tmp) / "out")], check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"  CLI `angtri retriangulate` on it: {wall:.1f} s wall, peak memory {peak:.0f} MB")


if __name__ == "__main__":
    main()
