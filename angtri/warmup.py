"""Compile and cache angtri's numba kernels (`make install` runs it), so that
a user's first command does not sit still for tens of seconds compiling:
`python -m angtri.warmup`. It also writes the bytecode of angtri's own
modules, which an editable install (and PYTHONDONTWRITEBYTECODE) leaves
unwritten: 0.1-0.15 s of every command's start-up otherwise."""
import compileall
import tempfile
from pathlib import Path

FIXTURES = Path(__file__).resolve().parents[1] / "data_fixtures"


def main():
    import numpy as np
    import angtri
    from angtri.matching import epipolar_match
    rng = np.random.default_rng(0)
    f = rng.normal(size=(64, 3)) + [0, 0, 4]
    for m in angtri.METHODS:   # one pose (structure-of-arrays kernels), then per-point poses
        angtri.triangulate(f, f + [0.1, 0, 0], np.eye(3), [0.1, 0, 0], m, max_error=0.1,
                           min_parallax=0.01).errors
        angtri.triangulate(f, f + [0.1, 0, 0], np.broadcast_to(np.eye(3), (64, 3, 3)),
                           np.broadcast_to([0.1, 0, 0], (64, 3)), m)
    import pycolmap
    from angtri.cameras import cam_rays, project
    for model in ("PINHOLE", "SIMPLE_RADIAL"):   # the closed-form projection and unprojection
        cam = pycolmap.Camera.create_from_model_name(1, model, 500.0, 640, 480)
        project(cam, cam_rays(cam, rng.uniform(0, 480, (64, 2))))
    d = rng.integers(0, 255, (64, 128)).astype(np.uint8)
    epipolar_match(f, f, d, d, np.eye(3), [1.0, 0, 0], 0.01)
    if (FIXTURES / "pinhole_model").is_dir():  # a source checkout: the pipelines too
        from angtri.pair import run_pair
        from angtri.pipeline import run_retriangulate
        with tempfile.TemporaryDirectory() as tmp:
            run_retriangulate(FIXTURES / "pinhole_model", Path(tmp) / "r")   # text
            run_retriangulate(Path(tmp) / "r" / "sparse", Path(tmp) / "b")   # binary
            p = FIXTURES / "pair_fisheye"
            run_pair(p / "image0.jpg", p / "image1.jpg", Path(tmp) / "p", pose=p / "pose.json")
    import angtri.cli
    for package in (angtri, angtri.cli):
        compileall.compile_dir(str(Path(package.__file__).resolve().parent), quiet=1)
    print("angtri: kernels compiled and cached")


if __name__ == "__main__":
    main()
