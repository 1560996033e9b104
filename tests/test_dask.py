"""`angtri triangulate --scheduler`: a real Dask scheduler and two workers,
each its own process (`dask scheduler`, `dask worker`, as a user starts
them), give the model of the local run; a worker killed mid-run costs only
its tasks (the scheduler runs them again on the other), the output is the
same."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from tests.helpers import FIXTURES, cli

distributed = pytest.importorskip("distributed")
BIN = Path(sys.executable).parent
FX = FIXTURES / "multiview_fisheye"


@pytest.fixture
def cluster(tmp_path):
    """(address, {worker address: process}) of a scheduler and two workers
    without nannies (a killed worker stays dead, as a lost machine), the
    second with the malloc setting Dask's nanny gives its workers."""
    if not (BIN / "dask").exists():
        pytest.skip("no dask command in the environment")
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--scheduler-file", str(sched_file), "--port", "0",
                               "--dashboard-address", ":0", "--no-show"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=env)]
    try:
        for _ in range(100):
            if sched_file.is_file() and sched_file.stat().st_size:
                break
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        for k in range(2):
            procs.append(subprocess.Popen([str(BIN / "dask"), "worker", address, "--nthreads", "1", "--no-nanny",
                                           "--no-dashboard", "--name", f"w{k}", "--local-directory",
                                           str(tmp_path / f"w{k}")], stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL,
                                          # the second as Dask's nanny would start it (its pre-spawn-environ)
                                          env=dict(env, MALLOC_TRIM_THRESHOLD_="65536") if k else env))
        with distributed.Client(address, set_as_default=False, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
            pids = c.run(os.getpid)
        by_pid = {p.pid: p for p in procs[1:]}
        yield address, {w: by_pid[pid] for w, pid in pids.items()}
    finally:
        for p in procs[::-1]:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def _points(sparse):
    rec = pycolmap.Reconstruction(str(sparse))
    return np.array([rec.points3D[i].xyz for i in sorted(rec.point3D_ids())])


def _local(tmp_path):
    out = tmp_path / "local"
    assert cli("triangulate", FX / "model", "--images", FX / "images", "-o", out, "-q").returncode == 0
    return _points(out / "sparse")


def test_cluster_gives_the_local_model(tmp_path, cluster):
    address, _ = cluster
    out = tmp_path / "dask"
    p = cli("triangulate", FX / "model", "--images", FX / "images", "-o", out, "-q", "--scheduler", address,
            "--cache", tmp_path / "cache")
    assert p.returncode == 0, p.stderr
    a, b = _local(tmp_path), _points(out / "sparse")
    assert a.shape == b.shape and np.abs(a - b).max() <= 1e-9 * np.abs(a).max()
    # the run says where a worker's environment slows the detector (the nanny's malloc setting)
    notes = json.loads((out / "report.json").read_text())["notes"]
    assert any("MALLOC_TRIM_THRESHOLD_=65536" in n for n in notes), notes
    assert not any("MALLOC" in n for n in json.loads((tmp_path / "local" / "report.json").read_text())["notes"])
    # without a shared cache folder the workers could not read features.h5: one line first
    p = cli("triangulate", FX / "model", "--images", FX / "images", "-o", tmp_path / "x", "-q", "--scheduler", address)
    assert p.returncode == 1 and "needs --cache DIR" in p.stderr and not (tmp_path / "x").exists()


def test_a_worker_killed_mid_run_costs_only_its_tasks(tmp_path, cluster):
    address, workers = cluster
    out = tmp_path / "dask"
    run = subprocess.Popen([sys.executable, "-m", "angtri", "triangulate", str(FX / "model"), "--images",
                            str(FX / "images"), "-o", str(out), "-q", "--scheduler", address, "--cache",
                            str(tmp_path / "cache")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = None
    with distributed.Client(address, set_as_default=False) as c:
        t0 = time.time()
        while killed is None and run.poll() is None and time.time() - t0 < 120:
            busy = [w for w, keys in c.processing().items() if any("run_chunk" in str(k) for k in keys)]
            if busy:
                workers[busy[0]].kill()   # SIGKILL while it holds a task of ours
                killed = busy[0]
            time.sleep(0.02)
    _, err = run.communicate(timeout=300)
    assert killed is not None, "the run ended before a worker could be killed"
    assert run.returncode == 0, err
    a, b = _local(tmp_path), _points(out / "sparse")
    assert a.shape == b.shape and np.abs(a - b).max() <= 1e-9 * np.abs(a).max()
    # the run says where a worker's environment slows the detector (the nanny's malloc setting)
    notes = json.loads((out / "report.json").read_text())["notes"]
    assert any("MALLOC_TRIM_THRESHOLD_=65536" in n for n in notes), notes
    assert not any("MALLOC" in n for n in json.loads((tmp_path / "local" / "report.json").read_text())["notes"])
