"""The pair step (`angtri.pairs`, `angtri pairs`): the sparse rule against
the dense n x n one on captures of the kinds users bring (a forward walk, an
object ring, a 360 camera, a drone grid), the grid's neighbours, the
sequence order, and the command's file."""
import sys

import numpy as np

from angtri import multiview, pairs, synthetic
from tests.helpers import FIXTURES, cli, one_error_line
from tests.test_multiview import posed_scene

sys.path.insert(0, str(FIXTURES.parent / "benchmarks"))
from bench_pairs import drone_survey  # noqa: E402


def _same_as_dense(scene, at_least=1.0):
    new, how = pairs.select(scene)
    dense = set(multiview.dense_pairs(scene))
    assert "view overlap" in how
    assert len(set(new) & dense) >= at_least * len(dense)
    return new


def test_forward_walk_and_object_ring_give_the_dense_rules_pairs():
    rng = np.random.default_rng(0)
    walk = [synthetic.look_at(np.array([0.05 * rng.normal(), 0, 0.1 * k]), np.array([0, 0, 0.1 * k + 10.0]))
            for k in range(150)]
    _same_as_dense(posed_scene(walk))
    ring = [synthetic.look_at(np.array([4 * np.cos(a), 0.3 * np.sin(3 * a), 4 * np.sin(a)]), np.zeros(3))
            for a in np.linspace(0, 2 * np.pi, 90, endpoint=False)]
    _same_as_dense(posed_scene(ring))


def test_a_360_camera_walk_gives_the_dense_rules_pairs():
    """Equirectangular frames (no closed-form projection: each camera as the
    viewer of its candidates' samples)."""
    sphere = synthetic.camera("EQUIRECTANGULAR", 1024, 512, [1024.0, 512.0])
    walk = [synthetic.look_at(np.array([0.2 * k, 0, 0]), np.array([0.2 * k + 5, 0, 1.0])) for k in range(40)]
    _same_as_dense(posed_scene(walk, cam=sphere))


def test_drone_grid_neighbours_and_partners(tmp_path):
    """A 300-image survey (80 % along, 70 % across): every grid neighbour
    paired, at most 40 partners an image, 98 % of the dense rule's pairs."""
    from angtri.io import colmap
    model, neighbours = drone_survey(tmp_path / "survey", 300)
    scene = colmap.read_model(model, points=False)
    new = _same_as_dense(scene, at_least=0.98)   # its lower-ranked partners may differ: the neighbours may not
    names = scene.names
    got = {tuple(sorted((names[a], names[b]))) for a, b in new}
    assert neighbours <= got
    count = np.bincount(np.array(new).ravel(), minlength=scene.num_images)
    assert count.max() <= 40 and count.min() >= 4


def test_sequence_order():
    assert pairs.sequence_order(["f10.jpg", "f2.jpg", "f1.jpg"]) == [2, 1, 0]
    assert pairs.sequence_order(["a/frame_00003.png", "b/frame_00001.png"]) == [1, 0]
    assert pairs.sequence_order(["left.jpg", "right.jpg", "top.jpg"]) is None
    assert pairs.sequence_order(["1.jpg", "01.jpg"]) is None   # two frames share a number


def test_command_writes_hlocs_pairs_file(tmp_path):
    from angtri.io import colmap
    model, neighbours = drone_survey(tmp_path / "survey", 120)
    out = tmp_path / "pairs.txt"
    p = cli("pairs", model, "-o", out)
    assert p.returncode == 0, p.stderr
    assert "120 images" in p.stdout and f"wrote {out}" in p.stdout
    lines = out.read_text().splitlines()
    scene = colmap.read_model(model, points=False)
    assert sorted(tuple(ln.split()) for ln in lines) == sorted(
        (scene.names[a], scene.names[b]) for a, b in pairs.select(scene)[0])
    assert multiview.read_pairs(out, scene.names)   # what `triangulate --pairs` reads
    p = cli("pairs", model, "-o", out, "-q")
    assert "exists (--overwrite replaces it)" in one_error_line(p)
    assert cli("pairs", model, "-o", out, "-q", "--overwrite").returncode == 0
    p = cli("pairs", model, "-o", tmp_path, "-q")
    assert "is a folder" in one_error_line(p)
    # any format triangulate reads: the pinhole walk's LLFF file (4 images: every pair)
    p = cli("pairs", FIXTURES / "multiview_pinhole" / "poses_bounds.npy", "-o", tmp_path / "llff.txt")
    assert p.returncode == 0 and len((tmp_path / "llff.txt").read_text().splitlines()) == 6
