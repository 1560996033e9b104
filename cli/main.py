"""angtri's command line: arguments, progress bars, messages and signals; no math.

Each command reads its inputs, computes a result and writes it whole
(`angtri.commands.*.main`); this module turns options into keyword
arguments, SIGINT/SIGTERM into a flag the work checks at its chunk
boundaries (`angtri.control`), and failures into one line.

Exit codes: 0 success, 1 failure (bad input, I/O), 2 usage error (argparse),
130 interrupted (SIGINT), 143 terminated (SIGTERM). Every failure is one line
on stderr and leaves no output behind.
"""
import argparse
import math
import os
import signal
import sys
import warnings

from .. import __version__

EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED, EXIT_TERMINATED = 1, 2, 130, 143


# --- argument types ---------------------------------------------------------------------------

def _number(s):
    try:
        return float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not a number") from None


def _degrees(s):
    v = _number(s)
    if not (0 <= v <= 90):
        raise argparse.ArgumentTypeError("must be between 0 and 90 degrees")
    return v


def _positive_int(s):
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return v


def _positive_float(s):
    v = _number(s)
    if not (0 < v < float("inf")):
        raise argparse.ArgumentTypeError("must be a positive number")
    return v


def _pixels_or_off(s):
    v = _number(s)
    if not (0 <= v < float("inf")):
        raise argparse.ArgumentTypeError("must be a number of pixels >= 0 (0: off)")
    return v


def _ratio(s):
    v = _number(s)
    if not (0 < v <= 1):
        raise argparse.ArgumentTypeError("must be in (0, 1]")
    return v


# --- options shared by the commands ---------------------------------------------------------------

def _output_options(p):
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder (created whole, or not at all)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier angtri output "
                   "(never a folder angtri did not write, nor one holding an input)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")


def _method_options(p, error_of, angle_of):
    p.add_argument("--method", choices=("l1", "l2", "linf", "midpoint"), default="l1",
                   help="two-view method (default: l1)")
    p.add_argument("--max-error", type=_degrees, default=2.0, metavar="DEG",
                   help=f"max angular error of {error_of}, degrees (default: 2, as COLMAP)")
    p.add_argument("--min-parallax", type=_degrees, default=1.5, metavar="DEG",
                   help=f"min triangulation angle{angle_of}, degrees (default: 1.5, as COLMAP)")


def _track_options(p, noise=False):
    p.add_argument("--max-pairs", type=_positive_int, default=10, metavar="N",
                   help="two-view hypotheses per track, widest parallax first (default: 10)")
    p.add_argument("--refine", choices=("angular", "reprojection", "none"), default="angular",
                   help="polish each point over its inlier observations: angular (default): to the "
                   "optimum of the method's own criterion over all of them (l1 the sum of angular "
                   "errors, l2 and midpoint the sum of their squared sines, linf the largest); "
                   "reprojection: least squares in pixels of each camera model, exact (for bundle "
                   "adjustment next); none: the best pair's point itself")
    p.add_argument("--no-refine", dest="refine", action="store_const", const="none",
                   help="same as --refine none")
    p.add_argument("--max-reproj-error", type=_pixels_or_off, default=4.0, metavar="PX",
                   help="drop observations whose reprojection error through their camera exceeds PX "
                   "after refinement, refine again, and drop points left with too few (default: 4, "
                   "COLMAP's filter; 0: off)" + (
                       "; also those over 3x their track's median error (and 1.5 px), and, once the "
                       "tracks are final, over 3x their image's median error but for each track's "
                       "two best (each image's noise: its points stay)" if noise else ""))


def _undistort_option(p, needs=""):
    p.add_argument("--undistort", action="store_true", help="also undistorted/: images/ and sparse/0/ "
                   "with PINHOLE cameras and the same points, made by COLMAP's image undistorter, for "
                   "loaders that take pinhole cameras only (the reference 3D Gaussian splatting code: "
                   "`train.py -s OUTPUT/undistorted`)" + needs)


DETECTORS = ("sift", "orb", "akaze", "brisk")


def _detector_or_h5(value):
    from ..io.hloc import is_h5
    if value in DETECTORS or is_h5(value):
        return value
    raise argparse.ArgumentTypeError(f"must be one of {', '.join(DETECTORS)} or hloc's features .h5 file, "
                                     f"not {value!r}")


def _matcher_options(p, hloc=False):
    if hloc:
        p.add_argument("--features", type=_detector_or_h5, default="sift", metavar="{sift,orb,akaze,brisk,FILE.h5}",
                       help="OpenCV detector and descriptor (default: sift), or hloc's features.h5 "
                       "(SuperPoint, DISK, ALIKED, ...; with --matches and --pairs)")
        p.add_argument("--matches", metavar="FILE.h5", help="hloc's matches.h5 for --pairs (LightGlue, "
                       "SuperGlue, ...; with --features FILE.h5): its matches are checked against the "
                       "poses (triangulated within the discard rules and --epipolar-px in both images; "
                       "within 1 px and with depth support to make a two-view point alone) instead of "
                       "angtri's own matching")
    else:
        p.add_argument("--features", choices=DETECTORS, default="sift",
                       help="OpenCV detector and descriptor (default: sift)")
    p.add_argument("--matcher", choices=("verified", "fast"), default="verified",
                   help="verified (default): mutual epipolar matches, then kept only if they "
                   "triangulate within 1 px, agree in orientation and scale with their neighbours "
                   "through the local plane, pass a dense left-right NCC check along the epipolar "
                   "line, and have depth support; fast: mutual ratio-tested epipolar matches only "
                   "(angtri 0.1)")
    p.add_argument("--max-features", type=_positive_int, default=None, metavar="N",
                   help="keypoints per image, strongest first (default: 32768 for SIFT, 8192 "
                   "otherwise; triangulate's SIFT: by image size, 7,530 at 480x270 up to 32768 from "
                   "1600x1200, enough for each keypoint's epipolar band to hold ~128 others). SIFT "
                   "runs on the image enlarged to a longer side of 1600 px, by at most x2 (pair) or "
                   "x1.41 (triangulate): finer, more repeatable keypoints on small images")
    p.add_argument("--epipolar-px", type=_positive_float, default=2.0, metavar="PX",
                   help="matching tolerance: how far (in pixels at the image centre) a ray may "
                   "be moved to meet the other's epipolar plane (default: 2)")
    p.add_argument("--ratio", type=_ratio, default=None, metavar="R",
                   help="Lowe's ratio test against the second-best epipolar candidate (default: "
                   "none with the verified matcher, whose later stages judge ambiguity by geometry "
                   "and appearance; 0.7 with fast)")


def build_parser():
    p = argparse.ArgumentParser(prog="angtri", description=(
        "Closed-form optimal two-view triangulation on angular errors "
        "(Lee & Civera, ICCV 2019) for COLMAP models and image pairs."))
    p.add_argument("--version", action="version", version=f"angtri {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("retriangulate", help="retriangulate every track of a COLMAP model",
                       description="Retriangulate every track of a COLMAP sparse model (binary or text) "
                       "pairwise with the chosen method and the discard rules; write points.ply, an "
                       "updated model in sparse/, report.json and report.html into --output.")
    r.add_argument("model", metavar="MODEL_DIR", help="COLMAP model folder (cameras, images, points3D)")
    _output_options(r)
    _method_options(r, "an observation", " of a pair")
    _track_options(r)
    r.add_argument("--images", metavar="DIR", help="image folder: colour points from the images")
    _undistort_option(r, " (needs --images)")
    r.set_defaults(func=_retriangulate)

    q = sub.add_parser("pair", help="match and triangulate two images with known cameras and pose",
                       description="Detect features in two images with known cameras and relative pose, "
                       "match them along the epipolar planes (any camera model), triangulate with the "
                       "chosen method and the discard rules, and write points.ply, report.json and "
                       "report.html into --output. POSE.json: {\"camera0\": {\"model\", \"width\", "
                       "\"height\", \"params\"}, \"camera1\": {...} (optional), \"R\": 3x3, \"t\": 3} "
                       "with x1 = R x0 + t; points come out in camera 0's frame, in the units of t.")
    q.add_argument("image0", metavar="IMG0", help="first image (camera 0)")
    q.add_argument("image1", metavar="IMG1", help="second image (camera 1)")
    src = q.add_mutually_exclusive_group(required=True)
    src.add_argument("--pose", metavar="POSE.json", help="cameras and relative pose (see above)")
    src.add_argument("--model", metavar="MODEL_DIR", help="COLMAP model holding both images (by file "
                     "name): cameras and poses from it, points in its world frame")
    _output_options(q)
    _method_options(q, "a ray", "")
    _matcher_options(q)
    q.set_defaults(func=_pair)

    m = sub.add_parser("triangulate", help="a sparse model from posed images (any camera model)",
                       description="Detect features once per posed image, match image pairs along "
                       "their known epipolar geometry (verified as in `pair`), build tracks (never two "
                       "keypoints of one image in a track), triangulate them pairwise with the method "
                       "and the discard rules, refine, and write sparse/ (cameras and poses as given, "
                       "every image's keypoints as its points2D, the new points3D; images named relative "
                       "to their folder), points.ply, report.json and report.html into --output. Posed "
                       "images come from a COLMAP model (its points3D ignored), a transforms.json "
                       "(nerfstudio, instant-ngp, NeRF-synthetic), LLFF's poses_bounds.npy or NeuS/IDR's "
                       "cameras_sphere.npz / cameras.npz, told apart by content. From a transforms.json "
                       "also sparse_pc.ply and a copy of the json with ply_file_path set, so that "
                       "`ns-train splatfacto --data OUTPUT` starts from these points.")
    m.add_argument("model", metavar="MODEL", help="COLMAP model folder (binary or text), a transforms.json, "
                   "poses_bounds.npy or cameras_sphere.npz / cameras.npz, or the folder holding one")
    m.add_argument("--images", metavar="DIR", help="image folder: required for a COLMAP model (its image "
                   "names, sub-folders allowed); for the other formats, the images by file name instead "
                   "of the folder the format names (e.g. a downscaled images_2/ or images_4/: "
                   "intrinsics are scaled)")
    m.add_argument("--normalised", action="store_true", help="NeuS/IDR: also points_normalised.ply, the "
                   "points in the unit-sphere frame of its scale_mat (points.ply and sparse/ stay in "
                   "the world frame of world_mat)")
    _undistort_option(m)
    m.add_argument("--pairs", metavar="FILE", help="hloc-style pairs file (`name0 name1` per line). "
                   "Without it: every pair for up to 20 images; beyond that, for each image the up "
                   "to 20 others whose view cones overlap its own most")
    m.add_argument("--cache", metavar="DIR", help="keep features.h5 and matches.h5 (hloc's layout) "
                   "here; a run with the same folder and settings reuses them")
    m.add_argument("--workers", type=_positive_int, default=_cores(), metavar="N",
                   help=f"processes for matching and checking the pairs, threads for the features "
                   f"(default: the cores this process may use, {_cores()})")
    m.add_argument("--scheduler", metavar="ADDRESS", default=os.environ.get("DASK_SCHEDULER_ADDRESS"),
                   help="a Dask scheduler (`dask scheduler`; tcp:// or tls:// as Dask takes them): the "
                   "features and the pair stages run on its workers, which must read the images and "
                   "--cache (required) at the same paths (default: $DASK_SCHEDULER_ADDRESS, else this "
                   "machine's --workers)")
    _output_options(m)
    _method_options(m, "an observation", " of a pair")
    m.add_argument("--min-track-length", type=_positive_int, default=2, metavar="N",
                   help="observations a point needs (default: 2: two-view tracks are kept)")
    _track_options(m, noise=True)
    _matcher_options(m, hloc=True)
    m.set_defaults(func=_triangulate)

    pp = sub.add_parser("pairs", help="which image pairs to match, from the poses alone (hloc's pairs file)",
                        description="Choose the image pairs to match from the poses alone (no image is "
                        "read): every pair up to 20 images; beyond, each image's --per-image partners "
                        "whose views overlap its own most, tested among its nearest cameras, the cameras "
                        "near what it looks at and, for a numbered sequence of names, its neighbours in "
                        "that order (time and memory grow with the images, not their square). Writes "
                        "hloc's pairs file (`name0 name1` a line) for `angtri triangulate --pairs`, hloc's "
                        "match_features or COLMAP's matches_importer.")
    pp.add_argument("model", metavar="MODEL", help="posed images in any format `triangulate` reads (a "
                    "COLMAP model needs no --images here)")
    pp.add_argument("-o", "--output", required=True, metavar="FILE", help="the pairs file to write")
    pp.add_argument("--images", metavar="DIR", help="as for triangulate (the other formats' image folder)")
    pp.add_argument("--per-image", type=_positive_int, default=20, metavar="N",
                    help="partners each image keeps (default: 20)")
    pp.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    pp.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    pp.set_defaults(func=_pairs)

    e = sub.add_parser("evaluate", help="reproduce the paper's evaluation (Tables 2 and 3, Fig. 5)",
                       description="Run the synthetic protocol of Lee & Civera Sec. 9 (3 camera "
                       "configurations x 8 distances x 5 noise levels, 2,500 points per cloud) and the real "
                       "scenes when present, for ours (l1, l2, linf) and the baselines (midpoint, dlt, "
                       "hs_l2, lindstrom); write evaluation.json, table2.md, table3.md and fig5.svg.")
    _output_options(e)
    e.add_argument("--quick", action="store_true", help="850 points per cloud (102,000 problems) and a "
                   "smaller speed run: a few minutes")
    e.add_argument("--realdata", metavar="DIR", default=None,
                   help="real scenes (default: $ANGTRI_REALDATA, else ../shared/realdata; skipped when absent)")
    e.add_argument("--seed", type=int, default=0, help="random seed of the synthetic problems (default: 0)")
    e.set_defaults(func=_evaluate)
    return p


# --- the commands ---------------------------------------------------------------------------

def _angles(a):
    return dict(method=a.method, max_error=math.radians(a.max_error), min_parallax=math.radians(a.min_parallax))


def _tracks(a):
    return dict(max_pairs=a.max_pairs, refine=a.refine, max_reproj_error=a.max_reproj_error or None)


def _matching(a):
    return dict(features=a.features, max_features=a.max_features, epipolar_px=a.epipolar_px, ratio=a.ratio,
                matcher=a.matcher)


def _retriangulate(a, run):
    from ..commands import retriangulate
    res = retriangulate.main(model=a.model, output=a.output, overwrite=a.overwrite, images=a.images,
                             undistort=a.undistort, **_angles(a), **_tracks(a), **run)
    extra = ", undistorted/" if a.undistort else ""
    return retriangulate.summary(res) + [_timing(res.timing_s),
                                         f"wrote {a.output}/points.ply, sparse/, report.json, report.html{extra}"]


def _pair(a, run):
    from ..commands import pair
    res = pair.main(image0=a.image0, image1=a.image1, output=a.output, pose=a.pose, model=a.model,
                    overwrite=a.overwrite, **_angles(a), **_matching(a), **run)
    for w in res.warnings:
        print(f"angtri: warning: {w}", file=sys.stderr)
    return pair.summary(res) + [_timing(res.timing_s),
                                f"wrote {a.output}/points.ply, report.json, report.html ({res.frame} frame)"]


def _cores():
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:   # not on Linux
        return os.cpu_count() or 1


def _triangulate(a, run):
    from ..commands import triangulate
    res = triangulate.main(model=a.model, images=a.images, output=a.output, pairs=a.pairs, cache=a.cache,
                           workers=a.workers, scheduler=a.scheduler, normalised=a.normalised,
                           undistort=a.undistort, matches=a.matches,
                           overwrite=a.overwrite, min_track_length=a.min_track_length, **_angles(a),
                           **_tracks(a), **_matching(a), **run)
    extra = ", sparse_pc.ply, transforms.json" if res.options.get("poses") == "transforms" else ""
    extra += ", points_normalised.ply" if a.normalised else ""
    extra += ", undistorted/" if a.undistort else ""
    return triangulate.summary(res) + [_timing(res.timing_s),
                                       f"wrote {a.output}/sparse/, points.ply, report.json, report.html{extra}"]


def _pairs(a, run):
    from ..commands import pairs
    res = pairs.main(model=a.model, output=a.output, images=a.images, per_image=a.per_image,
                     overwrite=a.overwrite, **run)
    return pairs.summary(res) + [_timing(res.timing_s), f"wrote {a.output}"]


def _evaluate(a, run):
    import os
    from pathlib import Path
    from ..commands import evaluate
    real = a.realdata or os.environ.get("ANGTRI_REALDATA") or "../shared/realdata"
    if a.realdata and not Path(a.realdata).is_dir():
        raise ValueError(f"{a.realdata}: no such folder")
    res = evaluate.main(output=a.output, quick=a.quick, realdata=real if Path(real).is_dir() else None,
                        overwrite=a.overwrite, seed=a.seed, **run)
    return evaluate.summary(res) + [f"wrote {a.output}/evaluation.json, table2.md, table3.md, fig5.svg"]


def _timing(t):
    parts = ", ".join(f"{k} {v:.2f}s" for k, v in t.items() if "." not in k)
    return f"time: {parts}; total {sum(v for k, v in t.items() if '.' not in k):.2f}s"


# --- progress, signals, errors ------------------------------------------------------------------

class _Bars:
    """progress(stage, done, total) as one tqdm bar per stage on stderr."""

    def __init__(self):
        from tqdm import tqdm
        self.tqdm, self.bar, self.stage = tqdm, None, None

    def __call__(self, stage, done, total):
        if stage != self.stage:
            self.close()
            self.stage = stage
            self.bar = self.tqdm(total=total or None, desc=f"{stage:<22}", file=sys.stderr, leave=False,
                                 disable=None, unit="", bar_format="{desc} {bar} {n_fmt}/{total_fmt} [{elapsed}]"
                                 if total > 1 else "{desc} [{elapsed}]")
        if self.bar is not None and total > 1:
            self.bar.update(done - self.bar.n)

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class _Signals:
    """SIGINT and SIGTERM recorded, not raised: the work stops at its next
    checkpoint (`cancelled`), the output's temporary folder is removed. The
    previous handlers and signal mask come back on leaving."""

    def __init__(self, taken=None):
        self.taken = [] if taken is None else taken

    def __enter__(self):
        self.old = {s: signal.signal(s, self._record) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def _record(self, signum, frame):
        self.taken.append(signum)

    def cancelled(self):
        return bool(self.taken)

    def import_pycolmap(self):
        """pycolmap's import installs glog's own SIGTERM handler (a native
        stack dump): import it with both signals blocked, put ours back, then
        let a signal that came meanwhile through."""
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            import pycolmap  # noqa: F401
        finally:
            for s in (signal.SIGINT, signal.SIGTERM):
                signal.signal(s, self._record)
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)

    def __exit__(self, *exc):
        for s, h in self.old.items():
            signal.signal(s, h)


def _stopped(signum):
    interrupted = signum == signal.SIGINT
    print(f"angtri: {'interrupted' if interrupted else 'terminated'}", file=sys.stderr)
    return EXIT_INTERRUPTED if interrupted else EXIT_TERMINATED


def _compile_notice(args):
    """Say so when numba's cache lacks angtri's kernels (`make install` fills
    it; a plain `pip install` does not), instead of a bar that sits still."""
    if args.quiet:
        return
    import os
    from pathlib import Path
    import angtri
    root = Path(os.environ.get("NUMBA_CACHE_DIR") or Path(angtri.__file__).resolve().parent)
    if not any(root.rglob("_kernels.*.nbi")):
        print("angtri: compiling kernels (first run only, a few minutes)", file=sys.stderr)


def main(argv=None, taken=None):
    """Run the command line `argv` (default sys.argv[1:]); returns the exit
    code. The process's signal handlers and warning filters are as they were
    when it returns. taken: signals recorded before (the console script's)."""
    with _Signals(taken) as sig, warnings.catch_warnings():
        # One line per failure: numpy's RuntimeWarnings and other library
        # warnings never reach stderr beside it.
        warnings.simplefilter("ignore")
        bars = None
        try:
            args = build_parser().parse_args(argv)
            import zlib  # noqa: F401  (before pycolmap's: see angtri/__init__)
            sig.import_pycolmap()
            if sig.taken:   # during start-up: nothing done yet
                return _stopped(sig.taken[0])
            _compile_notice(args)
            bars = None if args.quiet else _Bars()
            lines = args.func(args, dict(progress=bars, cancelled=sig.cancelled))
            if bars is not None:
                bars.close()
            if not args.quiet:
                print("\n".join(lines))
            return 0
        except SystemExit as e:   # argparse: --help (0) and usage errors (2)
            return e.code if isinstance(e.code, int) else EXIT_USAGE
        except Exception as e:
            from ..control import Cancelled
            if bars is not None:
                bars.close()
            if isinstance(e, Cancelled) or sig.taken:
                return _stopped(sig.taken[0] if sig.taken else signal.SIGINT)
            if not isinstance(e, (ValueError, OSError, RuntimeError, OverflowError, MemoryError)):
                raise
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            print(f"angtri: error: {msg}", file=sys.stderr)
            return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
