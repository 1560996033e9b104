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
    _native_stderr_to_null()
    from .main import main
    code = main(argv, taken=taken)
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):   # a closed or broken pipe: nothing left to say
        pass
    os._exit(code)


def _native_stderr_to_null():
    """The process's file descriptor 2 goes to /dev/null for the rest of
    the run, and Python's sys.stderr to a copy of what it was: the
    command's one error line, its progress bars and Python's own messages
    reach the terminal as before, the lines native libraries print straight
    to the descriptor do not (libjpeg's "Premature end of JPEG file",
    COLMAP's log), in every thread and worker process alike. The process
    ends with the command, so nothing is put back."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
        null = os.open(os.devnull, os.O_WRONLY)
    except (OSError, ValueError, AttributeError):   # no stderr to speak of
        return
    os.dup2(null, 2)
    os.close(null)
    sys.stderr = open(saved, "w", buffering=1, encoding=getattr(sys.stderr, "encoding", None) or "utf-8",
                      errors="backslashreplace")


if __name__ == "__main__":
    run()
