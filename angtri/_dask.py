"""The map steps on a Dask cluster (`dask.distributed`): `_pool.Workers`' interface over a Client.

    with DaskWorkers(images, "tcp://10.0.0.1:8786") as pool:
        for out in pool.map(fn, items, stage): ...

Dask is the engine: its scheduler places the tasks, a worker that dies
costs only the tasks it held (the scheduler runs them again elsewhere),
and its security (`tls://` addresses, its configuration) is as Dask
documents it; angtri opens no port and takes no credentials of its own.

Each task is a chunk of items run by fn(context, item) as on a local
worker: context is (scene, ImageCache) made once per worker process and
run (the scene's cameras, poses and names travel to every worker once,
as the result of a task that a lost worker's death makes again;
the images and features.h5 are read from the paths the client gives, so
every worker must see them at the same paths: a shared file system). The
client gets the results back in order, so a run gives the same model on a
cluster as here.
"""
import os
import threading
import uuid
from collections import deque
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .images import ImageCache

_contexts = {}             # in a worker process: run token -> (scene, ImageCache)
_lock = threading.Lock()   # one task at a time in a worker process: numba's
                           # default threading layer takes one caller at a time


def _context(token, scene, paths, features_path):
    from .io.h5 import FeatureStore
    with _lock:
        if token not in _contexts:
            for old in list(_contexts):   # one run's context kept: an earlier run's store closed
                store = _contexts.pop(old)[1].store
                if store is not None:
                    store.close()
            store = FeatureStore.reader(features_path) if features_path is not None else None
            _contexts[token] = (scene, ImageCache.worker(scene, paths, store))
        return _contexts[token]


def _run_chunk(fn, token, scene, paths, features_path, items):
    """fn(context, item) of each item, on one thread (numba's and OpenCV's
    threads set to one while it runs, and put back: the workers are the
    parallelism, as `_pool`'s)."""
    import cv2
    import numba
    ctx = _context(token, scene, paths, features_path)
    with _lock:
        threads, cv_threads = numba.get_num_threads(), cv2.getNumThreads()
        numba.set_num_threads(1)
        cv2.setNumThreads(1)
        try:
            return [fn(ctx, item) for item in items]
        finally:
            numba.set_num_threads(threads)
            cv2.setNumThreads(cv_threads)


@contextmanager
def client(scheduler):
    """A `distributed.Client` of the Dask scheduler at `scheduler` (an
    address: tcp://host:8786, tls://..., as Dask takes it) for the block;
    None without one; a one-line ModelError where distributed is missing
    or the scheduler cannot be reached."""
    from .io.colmap import ModelError
    if scheduler is None:
        yield None
        return
    try:
        from distributed import Client
    except ImportError:
        raise ModelError("--scheduler needs Dask's distributed (make install installs it; or pip install "
                         "'angtri[dask]')") from None
    try:
        c = Client(scheduler, set_as_default=False, timeout="20s")
    except (OSError, TimeoutError, ValueError) as e:
        raise ModelError(f"{scheduler}: no Dask scheduler there ({e.__class__.__name__}: {e})") from None
    try:
        yield c
    finally:
        c.close()


def _malloc_trim():
    return os.environ.get("MALLOC_TRIM_THRESHOLD_")


def worker_notes(client):
    """What the run should tell the user of the cluster's workers: a worker
    started by Dask's nanny gets MALLOC_TRIM_THRESHOLD_=65536 (its
    `distributed.nanny.pre-spawn-environ` default), which turns off glibc's
    adaptive mmap threshold, and OpenCV's SIFT then runs about 1.2-1.5x
    slower there (each image's pyramids mapped and faulted in again)."""
    try:
        set_ = sorted({v for v in client.run(_malloc_trim).values() if v is not None})
    except Exception:   # a worker gone meanwhile: nothing to say
        return []
    if not set_:
        return []
    return [f"the Dask workers run with MALLOC_TRIM_THRESHOLD_={','.join(set_)} (Dask's nanny sets it): feature "
            "detection is slower there; start them with --no-nanny, or with distributed.nanny.pre-spawn-environ."
            "MALLOC_TRIM_THRESHOLD_: null in Dask's configuration (README, Many machines)"]


def _identity(x):
    return x


class DaskWorkers:
    """`_pool.Workers`' interface on the Dask cluster at `address` (a
    scheduler's address, e.g. tcp://host:8786 or tls://...), over `images`
    (an ImageCache whose paths, and with features=True its feature store's
    file, the workers can read). Leaving it closes the client (the cluster
    stays up)."""

    def __init__(self, images, address, *, features=True, client=None):
        from distributed import Client
        self.images, self.features = images, features
        self.client = client if client is not None else Client(address, set_as_default=False)
        self.own = client is None
        self.token = uuid.uuid4().hex
        self.here = False
        scene = images.scene
        scene = scene.with_keypoints([np.empty((0, 2))] * scene.num_images)
        # the scene and the paths (absolute: a worker runs in a folder of its own) as tasks, not scattered
        # data: a task's result that a dead worker held is made again (scattered data would be lost, its
        # replicas being Dask's to reduce), and the tasks that need it wait for it
        self.scene = self.client.submit(_identity, scene, key=f"angtri-scene-{self.token}")
        self.paths = self.client.submit(_identity, {k: Path(os.path.abspath(p)) for k, p in images.paths.items()},
                                        key=f"angtri-paths-{self.token}")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        """The client closed where this made it; the cluster's workers are
        the user's and stay (so a `close` between stages, which lets local
        workers go, changes nothing here)."""
        if self.own and self.client is not None:
            self.client.close()
            self.client = None

    def map(self, fn, items, stage=None, chunksize=4):
        """fn(context, item) for each of `items`, yielded in order, each
        result stepping `stage`; as `_pool.Workers.map`."""
        items = list(items)
        store = (os.path.abspath(self.images.store.path) if self.features and self.images.store is not None
                 else None)
        futures = deque(self.client.submit(_run_chunk, fn, self.token, self.scene, self.paths, store,
                                           items[k:k + chunksize], pure=False)
                        for k in range(0, len(items), chunksize))
        try:
            while futures:
                f = futures.popleft()
                outs = f.result()
                f.release()
                for out in outs:
                    yield out
                    if stage is not None:
                        stage.step()
        finally:
            if futures and self.client is not None:
                self.client.cancel(list(futures))
