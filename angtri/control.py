"""How a caller follows and stops long work: progress callbacks and cooperative cancellation.

Long functions take `progress(stage, done, total)` (called as each stage
starts, `done` 0, and at its chunk boundaries) and `cancelled()` (asked at
the same places; when it returns true the work raises `Cancelled` there).
Nothing here touches signals: a console script's handler records a signal
and its `cancelled` reads that record.
"""


class Cancelled(Exception):
    """The caller's `cancelled()` said stop; nothing is half written."""


def checkpoint(cancelled):
    """Raise `Cancelled` where `cancelled()` is true (None: never)."""
    if cancelled is not None and cancelled():
        raise Cancelled


def report(progress, stage, done=0, total=0):
    """progress(stage, done, total), where there is a progress callback."""
    if progress is not None:
        progress(stage, done, total)


class Stage:
    """progress and cancellation for one stage of `total` steps:
    `step(n)` reports n more done and checks for cancellation."""

    def __init__(self, progress, cancelled, stage, total):
        self.progress, self.cancelled, self.stage, self.total, self.done = progress, cancelled, stage, total, 0
        checkpoint(cancelled)
        report(progress, stage, 0, total)

    def step(self, n=1):
        self.done += n
        report(self.progress, self.stage, self.done, self.total)
        checkpoint(self.cancelled)
