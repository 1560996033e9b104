"""angtri's console script: `run` is the entry point of `angtri` and `python -m angtri`."""
import os
import signal
import sys


def run(argv=None):
    """The command line as a process, which ends here with its exit code.

    SIGINT and SIGTERM are recorded from the first line on, before the
    command line's own imports, so that a signal during start-up too ends
    in one line. The process ends with os._exit once stdout and stderr are
    flushed (every output is closed and in place by then): Python's
    teardown of numba, LLVM and pycolmap takes 0.3-0.5 s, and it puts the
    default signal handlers back first, so a signal in that time would end
    a run that succeeded with "killed by the signal"."""
    taken = []
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda signum, frame: taken.append(signum))
    from .main import main
    code = main(argv, taken=taken)
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):   # a closed or broken pipe: nothing left to say
        pass
    os._exit(code)


if __name__ == "__main__":
    run()
