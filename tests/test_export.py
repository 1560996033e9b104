"""Outputs appear whole or not at all, and nothing of a user's is deleted; PLY files other tools read."""
import json
import subprocess

import numpy as np
import pytest

from angtri import export
from angtri.control import Cancelled
from tests.helpers import FIXTURES, PY, binary_model, cli, one_error_line, snapshot


def workspace(tmp_path):
    """A COLMAP-style workspace: ws/sparse/0 (binary) and ws/images."""
    ws = tmp_path / "ws"
    binary_model(ws / "sparse", "0")
    (ws / "images").mkdir()
    (ws / "images" / "keep.jpg").write_bytes(b"user data")
    return ws


@pytest.mark.parametrize("target", ["ws", "ws/sparse/0", "ws/sparse", "ws/images", "ws/sparse/0/out"])
def test_overwrite_never_touches_an_input(tmp_path, target):
    ws = workspace(tmp_path)
    before = snapshot(ws)
    p = cli("retriangulate", ws / "sparse" / "0", "-o", tmp_path / target, "--overwrite",
            "--images", ws / "images", "-q")
    assert "input" in one_error_line(p)
    assert snapshot(ws) == before


def test_overwrite_refuses_a_foreign_folder_and_keeps_it(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    p = cli("retriangulate", FIXTURES / "pinhole_model", "-o", out, "-q")
    assert "--overwrite" in one_error_line(p)
    p = cli("retriangulate", FIXTURES / "pinhole_model", "-o", out, "--overwrite", "-q")
    assert "not an angtri output" in one_error_line(p)
    assert (out / "notes.txt").read_text() == "mine"


def test_overwrite_replaces_its_own_output_but_not_a_file_added_to_it(tmp_path):
    out = tmp_path / "out"
    assert cli("retriangulate", FIXTURES / "pinhole_model", "-o", out, "-q").returncode == 0
    assert (out / ".angtri-output").is_file()
    p = cli("retriangulate", FIXTURES / "pinhole_model", "-o", out, "--overwrite", "-q", "--method", "l2")
    assert p.returncode == 0, p.stderr
    assert json.loads((out / "report.json").read_text())["method"] == "l2"
    (out / "mine.txt").write_text("added by the user")
    p = cli("retriangulate", FIXTURES / "pinhole_model", "-o", out, "--overwrite", "-q")
    assert "mine.txt" in one_error_line(p)
    assert (out / "mine.txt").read_text() == "added by the user"
    assert not [e for e in tmp_path.iterdir() if e.name.startswith(".")]


def test_symlinked_output_is_written_through_the_link(tmp_path):
    real, link = tmp_path / "real", tmp_path / "link"
    link.symlink_to(real, target_is_directory=True)
    assert cli("retriangulate", FIXTURES / "pinhole_model", "-o", link, "-q").returncode == 0
    p = cli("retriangulate", FIXTURES / "pinhole_model", "-o", link, "-q", "--overwrite")
    assert p.returncode == 0, p.stderr
    assert link.is_symlink() and (real / "points.ply").is_file()
    assert sorted(e.name for e in tmp_path.iterdir()) == ["link", "real"]


def test_output_folder_follows_the_umask(tmp_path):
    out = tmp_path / "out"
    p = subprocess.run(["sh", "-c", f"umask 022 && {PY} -m angtri retriangulate "
                        f"{FIXTURES / 'pinhole_model'} -o {out} -q"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert (out.stat().st_mode & 0o777) == 0o755


def test_output_that_cannot_be_created_names_no_temporary(tmp_path):
    p = cli("retriangulate", FIXTURES / "pinhole_model", "-o", "/proc/angtri-out", "-q")
    line = one_error_line(p)
    assert ".angtri-" not in line and "/proc/angtri-out" in line


def test_an_error_or_a_cancellation_inside_leaves_nothing(tmp_path):
    for exc, cancelled in ((OSError(28, "No space left on device"), None), (None, lambda: True)):
        with pytest.raises(Cancelled if exc is None else OSError):
            with export.atomic_dir(tmp_path / "out", cancelled=cancelled) as tmp:
                (tmp / "points.ply").write_text("half")
                if exc is not None:
                    raise exc
        assert sorted(tmp_path.iterdir()) == []


def test_ply_is_read_by_open3d_and_trimesh_with_64_bit_ids_exact(tmp_path):
    import open3d as o3d
    import trimesh
    from trimesh.exchange.ply import load_ply
    rng = np.random.default_rng(0)
    X, rgb = rng.normal(size=(4, 3)), rng.integers(0, 255, (4, 3)).astype(np.uint8)
    ids = np.array([1, 2**31, 2**63 + 1, 2**64 - 2], np.uint64)
    export.write_ply(tmp_path / "p.ply", X, rgb, error=np.arange(4.0), **export.split_id(ids))
    with open(tmp_path / "p.ply", "rb") as f:
        v = load_ply(f)["metadata"]["_ply_raw"]["vertex"]["data"]
    back = (v["point3D_id_hi"].astype(np.uint64) << np.uint64(32)) | v["point3D_id_lo"].astype(np.uint64)
    assert back.tolist() == ids.tolist()
    np.testing.assert_array_equal(trimesh.load(tmp_path / "p.ply").vertices, X)
    pcd = o3d.t.io.read_point_cloud(str(tmp_path / "p.ply"))
    np.testing.assert_array_equal(pcd.point.positions.numpy(), X)
    np.testing.assert_array_equal(pcd.point.error.numpy().ravel(), np.arange(4.0))
    assert list(export.split_id(ids[:2])) == ["point3D_id"]
    with pytest.raises(ValueError, match="no points"):
        export.write_ply(tmp_path / "e.ply", np.empty((0, 3)), np.empty((0, 3)))
