"""angtri's command line. `run` is the entry point of `angtri` and
`python -m angtri`: it takes SIGINT and SIGTERM before the command line's
imports (angtri/__init__ already did, when it started the process), so a
signal during start-up ends the process with one line and the usual exit code
(nothing is written yet), never a traceback. When the command is done it
ends the process at once: its outputs are closed and in place by then, and
Python's own teardown of numba, LLVM and pycolmap took 0.4-0.5 s more.
"""
import os
import sys

from .. import _take_signals


def run(argv=None):
    _take_signals()
    from .main import main  # main() replaces both handlers with its own
    code = main(argv)
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):   # a closed or broken pipe: nothing left to say
        pass
    os._exit(code)


if __name__ == "__main__":
    sys.exit(run())
