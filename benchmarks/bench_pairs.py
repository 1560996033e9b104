"""`angtri pairs` at scale: a drone survey of posed images (no image files),
and the pairs against the dense n x n rule on the scenes at hand.

The survey: a lawn-mower grid of nadir cameras at 100 m (PINHOLE 4000x3000,
f = 3000 px: a 133 x 100 m footprint), 20 m apart along a line (80 %
overlap) and 40 m between lines (70 %), each tilted up to 3 degrees and
turned up to 5 degrees at random; lines flown back and forth, images named
in flight order. Its grid's neighbour pairs (along and across the lines)
must be among the pairs.

Run: python benchmarks/bench_pairs.py [--images 10000] [--models SPARSE ...]
(the survey's time and peak memory are the command's, as its own process)."""
import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from angtri import pairs, synthetic
from angtri.io import colmap


def drone_survey(folder, n=10_000, seed=0):
    """A COLMAP text model of about n nadir images on a grid; returns (model
    folder, the set of grid-neighbour name pairs)."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(seed)
    lines = int(round(np.sqrt(n / 2)))
    per = int(np.ceil(n / lines))
    cam = synthetic.camera("PINHOLE", 4000, 3000, [3000.0, 3000.0, 2000.0, 1500.0])
    nadir = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])   # camera x east, y south, z down
    poses, names, where = [], [], {}
    for i in range(lines):
        for k in range(per):
            j = k if i % 2 == 0 else per - 1 - k
            c = np.array([40.0 * i, 20.0 * j, 100.0]) + rng.normal(0, 0.5, 3)
            tilt = Rotation.from_rotvec(np.radians(np.r_[rng.uniform(-3, 3, 2), rng.uniform(-5, 5)])).as_matrix()
            R = tilt @ nadir
            name = f"DJI_{len(names):05d}.JPG"
            poses.append((R, -R @ c))
            names.append(name)
            where[(i, j)] = name
    synthetic.write_text_model(folder, cam, poses, names)
    neighbours = set()
    for (i, j), name in where.items():
        for di, dj in ((1, 0), (0, 1)):
            if (i + di, j + dj) in where:
                neighbours.add(tuple(sorted((name, where[(i + di, j + dj)]))))
    return Path(folder), neighbours


def _read_pairs(path):
    return {tuple(sorted(ln.split())) for ln in Path(path).read_text().splitlines() if ln.strip()}


def survey(n):
    with tempfile.TemporaryDirectory() as tmp:
        model, neighbours = drone_survey(Path(tmp) / "survey", n)
        out = Path(tmp) / "pairs.txt"
        t0 = time.perf_counter()
        p = subprocess.run(["/usr/bin/time", "-v", sys.executable, "-m", "angtri", "pairs", str(model), "-o",
                            str(out), "-q"], capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            raise SystemExit(p.stderr)
        rss = next(int(ln.split()[-1]) for ln in p.stderr.splitlines() if "Maximum resident" in ln) / 2**20
        got = _read_pairs(out)
        count = {}
        for a, b in got:
            count[a] = count.get(a, 0) + 1
            count[b] = count.get(b, 0) + 1
        found = len(neighbours & got) / len(neighbours)
        print(f"drone survey, {n} images: {len(got)} pairs, {wall:.1f} s, peak {rss:.2f} GB (the command's "
              f"process); grid neighbours among them {found:.2%} of {len(neighbours)}; partners per image "
              f"max {max(count.values())}, median {int(np.median(list(count.values())))}")


def against_dense(model):
    s = colmap.read_model(model, points=False)
    t0 = time.perf_counter()
    new, _ = pairs.select(s)
    t1 = time.perf_counter() - t0
    t0 = time.perf_counter()
    old = pairs.dense_pairs(s)
    t2 = time.perf_counter() - t0
    a, b = set(new), set(old)
    print(f"{model}: {s.num_images} images; {len(a)} pairs in {t1:.2f} s, the dense rule's {len(b)} in {t2:.2f} s;"
          f" the dense rule's found {len(a & b) / max(len(b), 1):.2%}, {len(a - b)} others")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=10_000)
    ap.add_argument("--models", nargs="*", default=[])
    a = ap.parse_args()
    for m in a.models:
        against_dense(m)
    survey(a.images)
