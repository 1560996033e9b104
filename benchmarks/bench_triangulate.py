"""`angtri triangulate` (defaults) on the real scenes with known poses against
COLMAP's point_triangulator on the same poses and images
(../shared/tools/peer_point_triangulator.py, two-view tracks kept), both run
here one after the other and scored alike on the written models: points,
mean / median reprojection error (pixels, recomputed by pycolmap from the
model), observations over 4 px, wall time and peak memory of each command
(the peak of its process tree's proportional set size: angtri's worker
processes included, their shared pages once).

Run: make bench, or python benchmarks/bench_triangulate.py [--no-peer]
[--scene NAME ...] [--width 480] [--proxy street ...] (skips what
../shared/realdata lacks; --width: small-frame copies, images and cameras
resized; --proxy: also a rendered stand-in for a scored capture that
../shared lacks (`PROXIES`): the street video at 480x270 or 1920x1080
(`street_proxy.py`, the peer matching sequentially), the lab rig at
1600x1200 or 640x480 (`rig_proxy.py`), the weakly textured object on a
ring (`ring_proxy.py`), the DSLR museum object at 3648x3648
(`museum_proxy.py`); --street is --proxy street)."""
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
import museum_proxy  # noqa: E402
import rig_proxy  # noqa: E402
import ring_proxy  # noqa: E402
import street_proxy  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get("ANGTRI_REALDATA", ROOT.parent / "shared" / "realdata"))
PEER = Path(os.environ.get("ANGTRI_TOOLS", ROOT.parent / "shared" / "tools")) / "peer_point_triangulator.py"


def _tree_pss_kb(pid):
    """Proportional set size (kB) of process `pid` and all its descendants
    (angtri's worker processes): shared pages counted once in all."""
    todo, total = [pid], 0
    while todo:
        p = todo.pop()
        try:
            for t in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (t / "children").read_text().split()]
            for line in Path(f"/proc/{p}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += int(line.split()[1])
        except OSError:   # gone meanwhile
            pass
    return total


def timed(cmd):
    """(wall s, peak MB) of the command, the peak of its process tree's
    proportional set size sampled every 0.25 s; or SystemExit with its stderr."""
    with tempfile.TemporaryFile() as log:
        t = time.perf_counter()
        p = subprocess.Popen(list(map(str, cmd)), stdout=subprocess.DEVNULL, stderr=log)
        peak = 0
        while p.poll() is None:
            peak = max(peak, _tree_pss_kb(p.pid))
            time.sleep(0.25)
        wall = time.perf_counter() - t
        log.seek(0)
        err = log.read().decode(errors="replace")
    if p.returncode:
        raise SystemExit(f"{cmd[0]} failed: {err[-2000:]}")
    return wall, peak / 1024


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


def resized(model, images, width, out):
    """A copy of the scene with its images and cameras resized to `width`
    pixels wide (a proxy for small video frames): (model, images)."""
    import cv2
    rec = pycolmap.Reconstruction(str(model))
    (out / "images").mkdir(parents=True)
    (out / "sparse").mkdir()
    for cam in rec.cameras.values():
        s = width / cam.width
        h = int(round(cam.height * s))
        p = np.array(cam.params, float)
        for idxs in (cam.focal_length_idxs(), cam.principal_point_idxs()):
            for k, f in zip(idxs, (s, h / cam.height)):
                p[k] *= f
        cam.width, cam.height, cam.params = width, h, p
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        img = cv2.imread(str(Path(images) / im.name))
        (out / "images" / im.name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out / "images" / im.name), cv2.resize(img, (cam.width, cam.height),
                    interpolation=cv2.INTER_AREA), [cv2.IMWRITE_JPEG_QUALITY, 95])
    for pid in list(rec.point3D_ids()):
        rec.delete_point3D(pid)
    rec.write_binary(str(out / "sparse"))
    return out / "sparse", out / "images"


PROXIES = {   # name: (what, how it is rendered, whether it is a video: the peer matches sequentially)
    "street": ("street video proxy (302 frames 480x270)", lambda out: street_proxy.main(out, real=REAL), True),
    "street1080": ("street video proxy (302 frames 1920x1080)",
                   lambda out: street_proxy.main(out, real=REAL, size=(1920, 1080), ss=1), True),
    "rig": ("rig proxy (49 images 1600x1200)", lambda out: rig_proxy.main(out, real=REAL), False),
    "rig640": ("rig proxy (47 images 640x480)",
               lambda out: rig_proxy.main(out, real=REAL, size=(640, 480), images=47), False),
    "ring": ("ring proxy (47 images 640x480, weak texture)", lambda out: ring_proxy.main(out, real=REAL), False),
    "museum": ("museum proxy (119 images 3648x3648)", lambda out: museum_proxy.main(out, real=REAL), False),
}


def scenes(tmp, proxies=()):
    """(name, model, images, video) of each rendered proxy asked for and
    each real scene present."""
    out = []
    for p in proxies:
        what, render, video = PROXIES[p]
        model, images = render(Path(tmp) / p)
        out.append((what, model, images, video))
    if (REAL / "phone_beer_video_colmap").is_dir():
        d = REAL / "phone_beer_video_colmap"
        out.append(("phone video (71 frames 720x1280)", d / "sparse" / "0", d / "images", True))
    if (REAL / "lund_door_colmap").is_dir():
        d = REAL / "lund_door_colmap"
        out.append(("Lund door (12 images)", d / "colmap_ground_truth", d / "images", False))
    if (REAL / "strecha_fountain-P11").is_dir():
        model = datasets.strecha_model(REAL / "strecha_fountain-P11", Path(tmp) / "fountain_model")
        out.append(("Fountain-P11 (11 images 3072x2048)", model, REAL / "strecha_fountain-P11" / "images", False))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--scene", action="append", help="only scenes whose name starts with this")
    ap.add_argument("--width", type=int, help="each scene resized to this width first (small frames); "
                    "the video's peer then matches sequentially, 20 frames ahead")
    ap.add_argument("--proxy", action="append", choices=sorted(PROXIES), default=[],
                    help="also this rendered stand-in for a scored capture ../shared lacks "
                         "(street_proxy.py, rig_proxy.py, ring_proxy.py, museum_proxy.py)")
    ap.add_argument("--street", action="append_const", dest="proxy", const="street", help="--proxy street")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        todo = [s for s in scenes(tmp, a.proxy) if not a.scene or any(s[0].startswith(n) for n in a.scene)]
        if not todo:
            print(f"no real scenes at {REAL}: skipped")
            return
        peer = PEER.is_file() and not a.no_peer
        print("| scene | run | points | mean / median px | obs > 4 px | wall s | peak MB |")
        print("|---|---|---|---|---|---|---|")
        for name, model, images, video in todo:
            extra = ["--pairing", "sequential", "--overlap", "20"] if video and "proxy" in name else []
            if a.width:
                model, images = resized(model, images, a.width, Path(tmp) / "small")
                name = f"{name.split(' (')[0]} at width {a.width}"
                extra = ["--pairing", "sequential", "--overlap", "20"] if video else []
            runs = [("angtri", [ROOT / ".venv" / "bin" / "angtri", "triangulate", model, "--images", images,
                                "-o", Path(tmp) / "a", "-q"], Path(tmp) / "a" / "sparse")]
            if peer:
                runs.append(("COLMAP", [sys.executable, PEER, model, images, Path(tmp) / "p",
                                        "--ignore-two-view-tracks", "0", *extra], Path(tmp) / "p" / "triangulated"))
            for who, cmd, sparse in runs:
                wall, mb = timed(cmd)
                n, mean, med, over = score(sparse)
                print(f"| {name} | {who} | {n:,} | {mean:.3f} / {med:.3f} | {over} | {wall:.1f} | {mb:,.0f} |",
                      flush=True)
                subprocess.run(["rm", "-rf", str(sparse.parent)])
            subprocess.run(["rm", "-rf", str(Path(tmp) / "small")])


if __name__ == "__main__":
    main()
