"""Regenerate the bundled fixtures: small synthetic COLMAP models (text) with
ground truth. Run `make fixtures` (or this file) from the repository root."""
from pathlib import Path

import angtri  # noqa: F401  (loads zlib before pycolmap)
from angtri.synthetic import synthetic_model

HERE = Path(__file__).resolve().parent


def main():
    for kind in ("pinhole", "fisheye", "equirect"):
        rec, gt = synthetic_model(kind, n_points=300, n_images=6, seed=1)
        out = HERE / f"{kind}_model"
        out.mkdir(exist_ok=True)
        rec.write_text(str(out))
        with open(out / "ground_truth.txt", "w") as f:
            f.write("# POINT3D_ID X Y Z (true positions)\n")
            for pid, x in sorted(gt.items()):
                f.write(f"{pid} {x[0]:.12g} {x[1]:.12g} {x[2]:.12g}\n")
        print(f"{out}: {rec.num_images()} images, {rec.num_points3D()} points")


if __name__ == "__main__":
    main()
