"""Shared by the tests: paths, the command line in process and as a process, model copies."""
import io
import os
import shutil
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REALDATA = Path(os.environ.get("ANGTRI_REALDATA", ROOT.parent / "shared" / "realdata"))
FIXTURES = ROOT / "data_fixtures"
PY = sys.executable


class Done:
    def __init__(self, returncode, stdout, stderr):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def cli(*args):
    """The command line in this process (`angtri.cli.main.main(argv)`)."""
    from angtri.cli.main import main
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main([str(a) for a in args])
    return Done(code, out.getvalue(), err.getvalue())


def run(*args, timeout=300, **kw):
    """The command line as its own process (`python -m angtri`)."""
    return subprocess.run([PY, "-m", "angtri", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, **kw)


def one_error_line(p, code=1):
    assert p.returncode == code, (p.returncode, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("angtri: error:"), p.stderr
    return lines[0]


def binary_model(tmp_path, name="bin", source=None):
    """The pinhole fixture (or `source`) as a binary model written by pycolmap."""
    import pycolmap
    d = Path(tmp_path) / name
    d.mkdir(parents=True)
    pycolmap.Reconstruction(str(source or FIXTURES / "pinhole_model")).write_binary(str(d))
    return d


def text_model(tmp_path, name="txt", source=None):
    d = Path(tmp_path) / name
    shutil.copytree(source or FIXTURES / "pinhole_model", d)
    return d


def edit_data_line(path, index, fn):
    """Replace the index-th non-comment line of a text file by fn(line)."""
    lines = Path(path).read_text().splitlines()
    data = [i for i, ln in enumerate(lines) if ln.strip() and not ln.startswith("#")]
    lines[data[index]] = fn(lines[data[index]])
    Path(path).write_text("\n".join(lines) + "\n")


def snapshot(folder):
    return sorted((str(p.relative_to(folder)), p.read_bytes() if p.is_file() else None)
                  for p in Path(folder).rglob("*"))


def posed_scene(poses, cam=None):
    """A Scene of posed 640x480 pinhole images (cam_from_world (R, t) each), no points."""
    import numpy as np
    from angtri import synthetic
    from angtri.scene import Scene, quaternion_from_rotation
    cam = cam or synthetic.camera("PINHOLE", 640, 480, [500.0, 500.0, 320.0, 240.0])
    n = len(poses)
    return Scene.from_poses({1: cam}, np.arange(1, n + 1), [f"{k}.png" for k in range(n)], np.ones(n),
                            quaternion_from_rotation(np.array([R for R, _ in poses])), [t for _, t in poses])

