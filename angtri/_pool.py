"""Per-image and per-pair work on worker processes: the map steps' executor (`features.extract`,
`matches.run`) on this machine, or on a Dask cluster (`executor`, `_dask.DaskWorkers`).

Matching a pair is a few numba kernels between many short numpy steps
that hold the GIL, so threads do not scale it (two threads ran the phone
video's 806 pairs in the time of one); processes do. Each worker is
spawned, not forked (numba's and OpenCV's thread pools are not fork-safe),
runs its numba kernels on one thread, opens features.h5 read-only and keeps
its own small `ImageCache`. Feature detection runs on threads in a worker
of its own, which ends with it: the memory OpenCV's SIFT took (glibc keeps
a thread's heap for reuse, 450 MB after the phone video's 71 frames) goes
with it, before the pair stages. Workers ignore SIGINT and SIGTERM from their
start (`_children_start_blocked`), so a Ctrl-C acts only through the
parent, whose `cancelled()` stops the work between pairs; the workers then
finish the chunk in hand and exit.
"""
import multiprocessing
import signal
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager

import numpy as np

from .control import Stage
from .images import ImageCache

MIN_ITEMS = 100   # fewer pairs run in the calling process: a worker costs ~1 s to start, and for
                  # so few the kernels (numba threads) already fill the cores (Lund door, Fountain-P11)

_context = None            # in a worker: (scene, ImageCache)


def _start(scene, paths, features_path):
    global _context
    import cv2
    import numba
    for s in (signal.SIGINT, signal.SIGTERM):   # the parent stops us; they came blocked
        signal.signal(s, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    from .io.h5 import FeatureStore
    numba.set_num_threads(1)   # the workers are the parallelism
    cv2.setNumThreads(1)
    store = FeatureStore.reader(features_path) if features_path is not None else None
    _context = (scene, ImageCache.worker(scene, paths, store))


@contextmanager
def _children_start_blocked():
    """While the workers are spawned: SIGINT and SIGTERM blocked in this
    thread's signal mask (put back afterwards), which a spawned child
    inherits; each worker ignores both before it unblocks them (`_start`),
    so the workers never act on a Ctrl-C, from their very start, and the
    parent's handlers see it and stop them. No handler is changed, and a
    signal that arrives meanwhile is not lost: it waits in this process
    until the mask is put back."""
    sigs = {signal.SIGINT, signal.SIGTERM}
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def executor(images, workers=1, *, client=None, features=True, min_items=None, here=None):
    """The one executor of the map steps: `Workers` (`workers` processes on
    this machine) or, with `client` (a `distributed.Client`), its Dask
    cluster's workers (`_dask.DaskWorkers`, the same interface). images: an
    `images.ImageCache` of the scene."""
    if client is not None:
        from ._dask import DaskWorkers
        return DaskWorkers(images, None, features=features, client=client)
    return Workers(images, workers, features=features, min_items=min_items, here=here)


class Workers:
    """Where `map` runs per-image or per-pair work: on `n` worker processes,
    started at the first `map` of at least `min_items` (default MIN_ITEMS)
    items and kept for the later ones (their caches stay warm), or, with
    `here` (default: n < 2) or fewer items, in this process on `images` (an
    ImageCache; with features=True the workers open its feature store too,
    read-only by then: `FeatureStore.read_only`). A context manager:
    leaving it (or `close`) stops the workers, and the memory they took
    goes back to the system; a later `map` starts new ones."""

    def __init__(self, images, n, *, features=True, min_items=None, here=None):
        self.images, self.n, self.pool = images, int(n), None
        self.features, self.min_items = features, MIN_ITEMS if min_items is None else min_items
        self.here = self.n < 2 if here is None else here

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)
            self.pool = None

    def _start(self):
        ctx = multiprocessing.get_context("spawn")
        scene = self.images.scene   # its cameras, poses and names: the model's own keypoints stay here
        scene = scene.with_keypoints([np.empty((0, 2))] * scene.num_images)   # (1.4 MB of the phone video's
        # 113 k, which the spawn's pipe took 0.23 s a worker to pass)
        args = (scene, self.images.paths, str(self.images.store.path) if self.features else None)
        with _children_start_blocked():
            self.pool = ProcessPoolExecutor(self.n, mp_context=ctx, initializer=_start, initargs=args)
            futures = [self.pool.submit(_ready) for _ in range(self.n)]   # spawns them all
        try:
            for f in futures:
                f.result()
        except BrokenProcessPool:
            self.close()
            raise RuntimeError("the worker processes did not start (a script that asks for workers > 1 needs "
                               "the `if __name__ == \"__main__\":` guard of Python's multiprocessing)") from None

    def map(self, fn, items, stage: Stage = None, chunksize=4):
        """fn(context, item) for each of `items`, yielded in order; context
        is (scene, ImageCache): this process's `images`, or a worker's own
        over the same scene, paths and features.h5. fn: a module-level
        function (the workers import it by name). Each result steps `stage`
        (progress and cancellation), where there is one."""
        items = list(items)
        if self.pool is None and (self.here or len(items) < self.min_items):
            for item in items:
                yield fn((self.images.scene, self.images), item)
                if stage is not None:
                    stage.step()
            return
        if self.pool is None:
            self._start()
        futures = deque(self.pool.submit(_run_chunk, fn, items[k:k + chunksize])
                        for k in range(0, len(items), chunksize))
        try:
            while futures:
                f = futures.popleft()   # a future holds its result: each let go once taken
                try:
                    outs = f.result()
                except BrokenProcessPool:
                    self.close()
                    raise RuntimeError("a worker process ended abruptly (out of memory?); with one worker "
                                       "(--workers 1) the work stays in this process") from None
                for out in outs:
                    yield out
                    if stage is not None:
                        stage.step()
        finally:
            for f in futures:
                f.cancel()


def _ready():
    return True


def _run_chunk(fn, items):
    return [fn(_context, item) for item in items]
