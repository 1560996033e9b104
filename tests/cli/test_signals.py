"""Real signals to the command as its own process: a recorded flag, work stopped at its next
checkpoint, one line, the exit code, nothing written; never a crash, a traceback or a hang."""
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import FIXTURES, PY, ROOT

WORDS = {signal.SIGINT: ("interrupted", 130), signal.SIGTERM: ("terminated", 143)}
SOURCES = [str(ROOT / d) + "/" for d in ("angtri", "cli")]


def start(out, *extra, entry=(PY, "-m", "angtri")):
    return subprocess.Popen([*entry, "retriangulate", str(FIXTURES / "pinhole_model"), "-o", str(out), "-q",
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def check_ending(proc, err, out, sig):
    """Either the run ended first (exit 0, whole outputs) or the signal
    stopped it: one line, its code, no output and no temporary folder."""
    assert "Traceback" not in err and "Fatal" not in err, err
    word, code = WORDS[sig]
    if proc.returncode == 0:
        assert {"points.ply", "report.json", "report.html", "sparse", ".angtri-output"} <= \
            {e.name for e in out.iterdir()}
        assert err == ""
    else:
        assert proc.returncode == code, (proc.returncode, err)
        assert err.strip().splitlines() == [f"angtri: {word}"], err
        assert not out.exists()
    assert not [e for e in out.parent.iterdir() if e.name.startswith(".")], list(out.parent.iterdir())


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_mid_run_stops_at_the_next_checkpoint_and_leaves_nothing(tmp_path, sig):
    out = tmp_path / "out"
    # a long stand-in: the evaluation protocol (120 clouds, a checkpoint each)
    proc = subprocess.Popen([PY, "-m", "angtri", "evaluate", "-o", str(out), "-q", "--realdata", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    t = time.perf_counter()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert time.perf_counter() - t < 5   # stopped at a checkpoint, not at the end
    word, code = WORDS[sig]
    assert proc.returncode == code and err.strip().splitlines() == [f"angtri: {word}"], err
    assert sorted(e.name for e in tmp_path.iterdir()) == []


@pytest.mark.parametrize("entry", [(PY, "-m", "angtri"), (str(Path(PY).parent / "angtri"),)],
                         ids=["python -m angtri", "console script"])
def test_signals_at_random_moments(tmp_path, entry):
    """SIGINT and SIGTERM at random moments of a whole run (start-up
    included): every run ends in one of the two clean ways. A signal inside
    the interpreter's own start-up, before any of angtri runs, is CPython's
    to report: a traceback is tolerated only when none of its frames is angtri's."""
    if not Path(entry[0]).exists():
        pytest.skip("console script not installed")
    # CPython's own start-up, up to where angtri's handlers go in (`angtri.cli.run`'s first line)
    bare = max(_wall([PY, "-c", "import angtri.cli"]) for _ in range(3))
    t = time.perf_counter()
    warm = start(tmp_path / "warm", entry=entry)
    warm.communicate(timeout=120)
    length = time.perf_counter() - t
    rng = np.random.default_rng(0)
    for k in range(10):
        sig = (signal.SIGINT, signal.SIGTERM)[k % 2]
        out = tmp_path / f"run{k}" / "out"
        out.parent.mkdir()
        proc = start(out, entry=entry)
        delay = float(rng.uniform(0.02, length))
        time.sleep(delay)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
        if proc.returncode == -sig and err == "" and delay < bare:
            continue   # the default action, before CPython ran any of angtri
        if "Traceback" in err:   # only inside CPython's own start-up
            frames = [ln for ln in err.splitlines() if ln.strip().startswith('File "')]
            assert not [ln for ln in frames if any(f'"{d}' in ln for d in SOURCES)], err
            continue
        check_ending(proc, err, out, sig)


def _wall(cmd):
    t = time.perf_counter()
    subprocess.run(cmd, capture_output=True)
    return time.perf_counter() - t


def test_sigterm_while_pycolmap_loads_is_ours_not_glogs(tmp_path):
    """pycolmap's import installs glog's SIGTERM handler (a native stack dump,
    exit -15): the command imports it with the signal blocked and its own
    handler put back, so a SIGTERM sent right as pycolmap loads ends the
    run in one line with 143."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(
        "import importlib.abc, os, signal, sys\n"
        "class Hook(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path, target=None):\n"
        "        if name == 'pycolmap' and not getattr(self, 'done', False):\n"
        "            self.done = True\n"
        "            import importlib.util\n"
        "            spec = importlib.util.find_spec(name)\n"
        "            loader = spec.loader\n"
        "            run = loader.exec_module\n"
        "            def exec_module(module):\n"
        "                run(module)\n"
        "                os.kill(os.getpid(), signal.SIGTERM)\n"
        "            loader.exec_module = exec_module\n"
        "            return spec\n"
        "sys.meta_path.insert(0, Hook())\n")
    out = tmp_path / "out"
    import os
    env = dict(os.environ, PYTHONPATH=str(hook))
    p = subprocess.run([PY, "-m", "angtri", "retriangulate", str(FIXTURES / "pinhole_model"), "-o", str(out), "-q"],
                       capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 143 and p.stderr.strip().splitlines() == ["angtri: terminated"], (p.returncode, p.stderr)
    assert not out.exists()


def test_the_library_leaves_the_process_as_it_found_it():
    """import angtri (and its command line module) plus API calls change no
    signal handler, signal mask, environment variable or warnings filter.
    (numpy and scipy add warning filters of their own when first imported,
    by anyone: they are imported before the first look.)"""
    code = (
        "import numpy, scipy.spatial, numba, cv2, h5py, tqdm, zlib, pycolmap\n"
        "import os, signal, sys, warnings\n"
        "def state():\n"
        "    return (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM),\n"
        "            sorted(signal.pthread_sigmask(signal.SIG_BLOCK, [])), dict(os.environ),\n"
        "            list(warnings.filters), sys.excepthook, sys.unraisablehook)\n"
        "before = state()\n"
        "import angtri, angtri.cli\n"
        f"scene = angtri.read_model({str(FIXTURES / 'pinhole_model')!r})\n"
        "res = angtri.retriangulate(scene)\n"
        "import numpy as np\n"
        "angtri.triangulate(np.ones((3, 3)), np.ones((3, 3)) + [0.1, 0, 0], np.eye(3), [0.1, 0, 0]).errors\n"
        "after = state()\n"
        "assert res.scene.num_points > 0\n"
        "print('same' if before == after else [(a, b) for a, b in zip(before, after) if a != b])\n")
    p = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and p.stdout.strip() == "same", (p.stdout, p.stderr[-500:])
