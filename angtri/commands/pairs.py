"""`angtri pairs`: which image pairs to match, from the poses alone, as hloc's pairs file.

    result = compute(scene)            # a Pairs
    write(result, "pairs.txt")         # `name0 name1` a line
or `main(model=..., output=...)` for all of it. The file goes to
`angtri triangulate --pairs`, to hloc's match_features, or to COLMAP's
matches_importer (`--match_type pairs`). See `angtri.pairs` for the rule.
"""
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

from .. import pairs as _pairs
from ..control import Stage
from ..export import OutputError
from ..io import colmap
from ..io.posed import detect, read_posed
from ..scene import Scene


@dataclass(frozen=True)
class Pairs:
    """What `compute` found: the scene's image row pairs (a < b), how they
    were chosen, seconds per stage."""
    scene: Scene
    pairs: list
    how: str
    timing_s: dict

    @property
    def partners(self):
        """(n,) partners of each image."""
        import numpy as np
        n = np.zeros(self.scene.num_images, np.int64)
        for a, b in self.pairs:
            n[a] += 1
            n[b] += 1
        return n


def compute(scene, *, per_image=_pairs.PAIRS_PER_IMAGE) -> Pairs:
    """The pairs of `scene` (a Scene, a pycolmap.Reconstruction or a COLMAP
    model folder's path) by `pairs.select`."""
    scene = colmap.as_scene(scene, points=False)
    t0 = time.perf_counter()
    pairs, how = _pairs.select(scene, per_image=per_image)
    return Pairs(scene, pairs, how, {"pairs": time.perf_counter() - t0})


def write(result: Pairs, path):
    """The pairs file at `path`, whole (written beside it, then renamed)."""
    return _pairs.write_pairs(path, result.scene.names, result.pairs)


def summary(result: Pairs):
    n = result.partners
    return [f"{result.scene.num_images} images: {result.how}; partners per image "
            f"{int(n.min()) if len(n) else 0}-{int(n.max()) if len(n) else 0} (median {int(sorted(n)[len(n) // 2]) if len(n) else 0})"]


def main(*, model, output, images=None, per_image=_pairs.PAIRS_PER_IMAGE, overwrite=False, progress=None,
         cancelled=None) -> Pairs:
    """Read the posed images of `model` (any format `triangulate` reads; a
    COLMAP model needs no images here), choose the pairs and write them to
    the file `output`: a new file, or with `overwrite` one replaced."""
    out = Path(output)
    if out.is_dir():
        raise OutputError(f"{output}: is a folder (the pairs go to a file)")
    if out.exists() and not overwrite:
        raise OutputError(f"{output}: exists (--overwrite replaces it)")
    Stage(progress, cancelled, "reading model", 1)
    t0 = time.perf_counter()
    fmt, file = detect(model)
    if os.path.realpath(out) == os.path.realpath(file):
        raise OutputError(f"{output}: is the model's own file")
    scene = colmap.read_model(file, points=False) if fmt == "colmap" else read_posed(model, images).scene
    t_read = time.perf_counter() - t0
    Stage(progress, cancelled, "choosing pairs", 1)
    result = compute(scene, per_image=per_image)
    result = replace(result, timing_s={"read": t_read, **result.timing_s})
    Stage(progress, cancelled, "writing pairs", 1)
    write(result, out)
    return result
