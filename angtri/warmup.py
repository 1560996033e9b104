"""Compile and cache angtri's numba kernels (`make install` runs it), so that
a user's first command does not sit still for minutes compiling:
`python -m angtri.warmup`. It also writes the bytecode of angtri's own
modules, which an editable install (and PYTHONDONTWRITEBYTECODE) leaves
unwritten."""
import compileall
import math
import tempfile
from pathlib import Path

FIXTURES = Path(__file__).resolve().parents[1] / "data_fixtures"


def main():
    import numpy as np
    import angtri
    from angtri import cameras, matching, synthetic
    rng = np.random.default_rng(0)
    f = rng.normal(size=(64, 3)) + [0, 0, 4]
    for m in angtri.METHODS:   # one pose (structure-of-arrays kernels), then per-point poses
        angtri.triangulate(f, f + [0.1, 0, 0], np.eye(3), [0.1, 0, 0], m, max_error=0.1,
                           min_parallax=0.01).errors
        angtri.triangulate(f, f + [0.1, 0, 0], np.broadcast_to(np.eye(3), (64, 3, 3)),
                           np.broadcast_to([0.1, 0, 0], (64, 3)), m)
    for model, params in (("PINHOLE", [500.0, 500.0, 320.0, 240.0]), ("SIMPLE_RADIAL", [500.0, 320.0, 240.0, 0.01])):
        cam = synthetic.camera(model, 640, 480, params)   # the closed-form projection and unprojection
        cameras.project(cam, cameras.cam_rays(cam, rng.uniform(0, 480, (64, 2))))
    d = rng.integers(0, 255, (64, 128)).astype(np.uint8)
    matching.epipolar_match(f, f, d, d, np.eye(3), [1.0, 0, 0], 0.01)
    xy, J, e = rng.uniform(10, 30, (8, 2)), np.broadcast_to(np.eye(2), (8, 2, 2)), np.tile([1.0, 0.0], (8, 1))
    for g in (rng.integers(0, 255, (40, 40)).astype(np.uint8), rng.uniform(0, 255, (40, 40)).astype(np.float32)):
        matching.dense_check(g, g, xy, xy, J, e, e)   # images SIFT took as they are, and enlarged ones
    from angtri import pairs   # the pair step's fused overlap kernel, on a walk of 24 frames
    cam = synthetic.camera("PINHOLE", 640, 480, [500.0, 500.0, 320.0, 240.0])
    walk = [synthetic.look_at(np.array([0.1 * k, 0, 0]), np.array([0.1 * k, 0, 5.0])) for k in range(24)]
    from angtri.scene import Scene, quaternion_from_rotation
    pairs.select(Scene.from_poses({1: cam}, np.arange(1, 25), [f"{k}.jpg" for k in range(24)], [1] * 24,
                                  quaternion_from_rotation(np.array([R for R, _ in walk])),
                                  np.array([t for _, t in walk])))
    for method in angtri.METHODS:
        for refine in ("angular", "reprojection", "none"):
            scene, _ = synthetic.synthetic_model("pinhole", n_points=30, n_images=3)
            angtri.retriangulate(scene, method=method, refine=refine, max_error=math.radians(2))
    if (FIXTURES / "pinhole_model").is_dir():  # a source checkout: the commands too
        from angtri.commands import pair, retriangulate, triangulate
        with tempfile.TemporaryDirectory() as tmp:
            retriangulate.main(model=FIXTURES / "pinhole_model", output=Path(tmp) / "r")   # text
            retriangulate.main(model=Path(tmp) / "r" / "sparse", output=Path(tmp) / "b")   # binary
            p = FIXTURES / "pair_fisheye"
            pair.main(image0=p / "image0.jpg", image1=p / "image1.jpg", output=Path(tmp) / "p",
                      pose=p / "pose.json")
            m = FIXTURES / "multiview_fisheye"
            triangulate.main(model=m / "model", images=m / "images", output=Path(tmp) / "t")
    import angtri.cli
    for package in (angtri, angtri.cli):
        compileall.compile_dir(str(Path(package.__file__).resolve().parent), quiet=1)
    print("angtri: kernels compiled and cached")


if __name__ == "__main__":
    main()
