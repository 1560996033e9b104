"""angtri's command line. `run` is the entry point of `angtri` and
`python -m angtri`: it takes SIGINT and SIGTERM before the command line's
imports (angtri/__init__ already did, when it started the process), so a
signal during start-up ends the process with one line and the usual exit code
(nothing is written yet), never a traceback."""
import sys

from .. import _take_signals


def run(argv=None):
    _take_signals()
    from .main import main  # main() replaces both handlers with its own
    return main(argv)


if __name__ == "__main__":
    sys.exit(run())
