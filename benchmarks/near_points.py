"""Floaters of a sparse model: points much nearer a camera that sees them
than the scene is (issue 34's measure of a splatting initialisation).

For each point, over the images that observe it: its distance from the
camera centre, against an absolute bound (--within, metres: "points within
0.5 m of a camera that sees them") and against that camera's median
distance over all the points it sees (--fraction: "nearer than 5 % of the
median depth of a camera that sees them").

Run: python benchmarks/near_points.py SPARSE [--within 0.5] [--fraction 0.05]
"""
import argparse

import numpy as np
import pycolmap


def near_points(sparse, within=0.5, fraction=0.05):
    """(points, within `within` m of an observing camera, nearer than
    `fraction` of an observing camera's median distance)."""
    rec = pycolmap.Reconstruction(str(sparse))
    ids = np.array(sorted(rec.point3D_ids()), np.int64)
    X = np.array([rec.points3D[i].xyz for i in ids])
    pt, img = [], []
    for k, i in enumerate(ids):
        for el in rec.points3D[i].track.elements:
            pt.append(k)
            img.append(el.image_id)
    pt, img = np.array(pt), np.array(img)
    centre = {i: im.projection_center() for i, im in rec.images.items()}
    C = np.array([centre[i] for i in img])
    d = np.linalg.norm(X[pt] - C, axis=1)
    med = {i: np.median(d[img == i]) for i in np.unique(img)}
    rel = d / np.array([med[i] for i in img])
    near_abs = np.zeros(len(ids), bool)
    near_rel = np.zeros(len(ids), bool)
    np.logical_or.at(near_abs, pt, d < within)
    np.logical_or.at(near_rel, pt, rel < fraction)
    return len(ids), int(near_abs.sum()), int(near_rel.sum())


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sparse")
    ap.add_argument("--within", type=float, default=0.5)
    ap.add_argument("--fraction", type=float, default=0.05)
    a = ap.parse_args()
    n, na, nr = near_points(a.sparse, a.within, a.fraction)
    print(f"{a.sparse}: {n} points; within {a.within:g} m of a camera that sees them: {na}; "
          f"nearer than {a.fraction:.0%} of such a camera's median distance: {nr} ({nr / max(n, 1):.2%})")
