"""`_pool.Workers`: worker processes answer as this process does, ignore
Ctrl-C (the parent's handlers and mask are left as they were), stop when the
work is cancelled; a script without the `__main__` guard gets one clear
error."""
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from angtri import _pool, features
from angtri.images import ImageCache
from angtri.control import Cancelled, Stage
from angtri.io import colmap, h5
from tests.helpers import FIXTURES, ROOT


def _probe(context, row):   # runs where the Workers put it
    scene, images = context
    time.sleep(0.005)   # long enough a task that a worker still starting gets some
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    return (os.getpid(), signal.getsignal(signal.SIGINT) is signal.SIG_IGN and signal.SIGINT not in blocked,
            signal.getsignal(signal.SIGTERM) is signal.SIG_IGN and signal.SIGTERM not in blocked,
            len(images.features(row)), scene.names[row])


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    fx = FIXTURES / "multiview_fisheye"
    scene = colmap.read_model(fx / "model", points=False)
    paths = {k: fx / "images" / n for k, n in enumerate(scene.names)}
    store = h5.FeatureStore(tmp_path_factory.mktemp("pool") / "features.h5", {"test": 1})
    cache = ImageCache(scene, paths, store)
    features.extract(scene, cache, store)
    store.read_only()
    yield cache
    store.close()


def _dies(context, row):   # a worker killed mid-work (as by the OOM killer)
    if row == 3:
        os._exit(9)
    return row


def _handlers():
    return (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM),
            signal.pthread_sigmask(signal.SIG_BLOCK, []))


def test_workers_answer_as_this_process_and_ignore_ctrl_c(images):
    rows = list(range(images.scene.num_images)) * 100   # 2 s of work for one worker
    assert len(rows) >= _pool.MIN_ITEMS
    before = _handlers()
    with _pool.Workers(images, 2) as pool:
        there = list(pool.map(_probe, rows, Stage(None, None, "probe", len(rows))))
        pids = {out[0] for out in there}
    here = list(_pool.Workers(images, 1).map(_probe, rows, Stage(None, None, "probe", len(rows))))
    assert _handlers() == before
    assert [o[3:] for o in there] == [o[3:] for o in here]
    assert len(pids) == 2 and os.getpid() not in pids
    assert all(o[1] and o[2] for o in there)              # SIGINT, SIGTERM ignored (not left blocked) there
    assert {o[0] for o in here} == {os.getpid()}
    deadline = time.time() + 10                            # leaving the block stops them
    while any(os.path.exists(f"/proc/{p}") for p in pids) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(os.path.exists(f"/proc/{p}") for p in pids)


def test_cancelled_work_stops_its_workers(images):
    rows = list(range(images.scene.num_images)) * 40
    seen = []
    stage = Stage(None, lambda: len(seen) >= 5, "probe", len(rows))
    with pytest.raises(Cancelled):
        with _pool.Workers(images, 2) as pool:
            for out in pool.map(_probe, rows, stage):
                seen.append(out[0])
    assert 5 <= len(seen) < len(rows)
    deadline = time.time() + 10
    while any(os.path.exists(f"/proc/{p}") for p in set(seen)) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(os.path.exists(f"/proc/{p}") for p in set(seen))


def test_script_without_the_main_guard_gets_one_clear_error(images, tmp_path):
    script = tmp_path / "unguarded.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        from angtri import _pool
        from angtri.images import ImageCache
        from angtri.control import Stage
        from angtri.io import colmap, h5
        from tests.test_pool import _probe
        scene = colmap.read_model({str(FIXTURES / "multiview_fisheye" / "model")!r}, points=False)
        cache = ImageCache(scene, {{}}, h5.FeatureStore.reader({str(images.store.path)!r}))
        with _pool.Workers(cache, 2) as pool:
            list(pool.map(_probe, [0] * 200, Stage(None, None, "probe", 200)))
    """))
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert p.returncode != 0
    assert 'if __name__ == "__main__":' in p.stderr.strip().splitlines()[-1]


def test_a_worker_that_dies_is_one_clear_error(images):
    rows = list(range(images.scene.num_images)) * 30
    with pytest.raises(RuntimeError, match="worker process ended abruptly"):
        with _pool.Workers(images, 2) as pool:
            list(pool.map(_dies, rows, Stage(None, None, "probe", len(rows))))


def _array(context, row):
    import numpy as np
    return np.full(1000, row)


def test_results_are_let_go_once_taken(images):
    # all of a stage's results held until its end took the parent 270 MB
    # over a 302-frame video's features
    import gc
    import weakref
    with _pool.Workers(images, 2, min_items=1) as pool:
        results = pool.map(_array, range(12), chunksize=1)
        first = next(results)
        gone = weakref.ref(first)
        assert first[0] == 0
        del first
        assert [int(next(results)[0]) for _ in range(3)] == [1, 2, 3]
        gc.collect()
        assert gone() is None
        assert [int(a[0]) for a in results] == list(range(4, 12))

