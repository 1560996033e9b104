"""The pair step (`angtri.pairs`, `angtri pairs`): the sparse rule against
the dense n x n one on captures of the kinds users bring (a forward walk, an
object ring, a 360 camera, a drone grid), the grid's neighbours, the
sequence order, and the command's file."""
import sys

import numpy as np

import pytest

from angtri import pairs, synthetic
from angtri.io.colmap import ModelError
from angtri.pairs import read_pairs, view_overlap
from tests.helpers import FIXTURES, cli, one_error_line, posed_scene

sys.path.insert(0, str(FIXTURES.parent / "benchmarks"))
from bench_pairs import drone_survey  # noqa: E402


def _same_as_dense(scene, at_least=1.0):
    new, how = pairs.select(scene)
    dense = set(pairs.dense_pairs(scene))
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
    assert pairs.read_pairs(out, scene.names)   # what `triangulate --pairs` reads
    p = cli("pairs", model, "-o", out, "-q")
    assert "exists (--overwrite replaces it)" in one_error_line(p)
    assert cli("pairs", model, "-o", out, "-q", "--overwrite").returncode == 0
    p = cli("pairs", model, "-o", tmp_path, "-q")
    assert "is a folder" in one_error_line(p)
    # any format triangulate reads: the pinhole walk's LLFF file (4 images: every pair)
    p = cli("pairs", FIXTURES / "multiview_pinhole" / "poses_bounds.npy", "-o", tmp_path / "llff.txt")
    assert p.returncode == 0 and len((tmp_path / "llff.txt").read_text().splitlines()) == 6


def test_view_overlap_any_camera_model():
    cam = synthetic.camera("PINHOLE", 640, 480, [500.0, 500.0, 320.0, 240.0])
    ahead = synthetic.look_at(np.array([0.0, 0, 0]), (0, 0, 5))
    beside = synthetic.look_at(np.array([1.0, 0, 0]), (1, 0, 5))
    behind = synthetic.look_at(np.array([0.5, 0, 0]), (0.5, 0, -5))
    ov = view_overlap([cam, cam, cam], [ahead, beside, behind])
    assert ov[0, 1] > 0.3 and ov[0, 2] == 0 and ov[1, 2] == 0
    sphere = synthetic.camera("EQUIRECTANGULAR", 1024, 512, [1024.0, 512.0])
    ov = view_overlap([cam, sphere], [ahead, behind])  # a 360 camera sees everything
    assert ov[0, 1] > 0.4


def test_pairs_file_names_are_checked(tmp_path):
    f = tmp_path / "pairs.txt"
    f.write_text("view0.jpg view1.jpg\n# comment\nview1.jpg view3.jpg\n")
    assert read_pairs(f, ["view0.jpg", "view1.jpg", "view2.jpg", "view3.jpg"]) == \
        [("view0.jpg", "view1.jpg"), ("view1.jpg", "view3.jpg")]
    f.write_text("view0.jpg nosuch.jpg\n")
    with pytest.raises(ModelError, match="nosuch.jpg"):
        read_pairs(f, ["view0.jpg"])


def test_pairs_from_poses_beyond_twenty_images():
    """30 cameras along a line, all looking ahead: every image gets partners
    (at most PAIRS_PER_IMAGE of its own choosing), its neighbours among them,
    and cameras looking away from each other are never paired."""
    from angtri.pairs import PAIRS_PER_IMAGE, select
    poses = [synthetic.look_at(np.array([0.3 * k, 0, 0]), (0.3 * k, 0, 10)) for k in range(30)]
    poses.append(synthetic.look_at(np.array([4.5, 0, 0]), (4.5, 0, -10)))   # faces the other way
    pairs, how = select(posed_scene(poses))
    assert "view overlap" in how
    partners = {i: set() for i in range(len(poses))}
    for a, b in pairs:
        partners[a].add(b)
        partners[b].add(a)
    for k in range(30):
        assert {k - 1, k + 1} & set(range(30)) <= partners[k]
    assert not partners[30]
    assert len(pairs) <= 30 * PAIRS_PER_IMAGE


@pytest.mark.parametrize("model, params", [("PINHOLE", [500.0, 480.0, 320.0, 240.0]),
                                           ("OPENCV", [500.0, 480.0, 320.0, 240.0, -0.2, 0.05, 0.001, -0.002])])
def test_view_overlap_fused_projection_is_numpy_s(model, params):
    # closed-form models count their samples in one fused kernel
    from angtri.cameras import project
    from angtri.pairs import _seen_by
    rng = np.random.default_rng(6)
    cam = synthetic.camera(model, 640, 480, params)
    R, t = synthetic.rotation([0.1, -0.2, 0.05]), np.array([0.3, -0.1, 0.5])
    samples = rng.normal(0, 1, (7 * 500, 3)) + [0.0, 0.0, 3.0]
    u, v = project(cam, samples @ R.T + t).T
    want = ((u >= 0) & (u <= 640) & (v >= 0) & (v <= 480)).reshape(7, -1).mean(1)
    got = _seen_by(cam, R, t, samples, 7)
    assert 0.1 < want.mean() < 0.9
    np.testing.assert_allclose(got, want, atol=1.5 / 500)   # a sample on the border may fall either way
