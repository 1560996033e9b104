"""angtri: closed-form optimal two-view triangulation on angular errors.

The public names load on first use (PEP 562), so `import angtri` and the
command line's start-up stay cheap and interruptible; `from angtri import
triangulate` works as usual.
"""
import os
import sys


def _early_exit(signum, frame):
    """SIGINT/SIGTERM before the command line's own handlers (cli.main):
    nothing is written yet, so one line and the usual exit code."""
    word, code = ("interrupted", 130) if signum == 2 else ("terminated", 143)
    os.write(2, f"angtri: {word}\n".encode())
    os._exit(code)


def _take_signals():
    import _signal  # built in: no file to look up, unlike `signal`
    _signal.signal(_signal.SIGINT, _early_exit)
    _signal.signal(_signal.SIGTERM, _early_exit)
    # pycolmap's import installs glog's own SIGTERM handler (a native stack
    # dump) until the command line puts its own back: SIGTERM waits, blocked
    # in this thread and so in every thread started from it (numpy's
    # OpenBLAS pool), and cli.main delivers it after that import.
    _signal.pthread_sigmask(_signal.SIG_BLOCK, [_signal.SIGTERM])
    global SIGTERM_HELD
    SIGTERM_HELD = True


SIGTERM_HELD = False   # whether the command line's start blocked SIGTERM (see _take_signals)


def _starts_command_line():
    """Whether this import is the command line's start: the `angtri` script,
    or `python -m angtri` (argv[0] is "-m" while the package is located)."""
    if sys.argv and sys.argv[0] != "-m":
        return os.path.basename(sys.argv[0]) == "angtri"
    argv = getattr(sys, "orig_argv", [])
    return "-m" in argv[:-1] and argv[argv.index("-m") + 1] in ("angtri", "angtri.cli", "angtri.cli.main")


# Take the signals first there, so that a Ctrl-C during start-up never prints
# a traceback.
if _starts_command_line():
    _take_signals()

# pycolmap 4.2.1's wheel and Python's zlib module clash: if pycolmap loads
# before zlib, the first zlib compression aborts the process (free(): invalid
# pointer). Loading zlib first avoids it; when a caller imported pycolmap
# first it is too late, and angtri itself then never compresses (its reports
# are SVG and JPEG), but the caller's own zlib use would still crash.
if "pycolmap" not in sys.modules:
    import zlib  # noqa: F401  isort: skip
    ZLIB_SAFE = True
else:
    ZLIB_SAFE = "zlib" in sys.modules and (
        list(sys.modules).index("zlib") < list(sys.modules).index("pycolmap"))

# Prefer OpenMP over a too-old TBB (numba warns at every first parallel call).
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp workqueue tbb")

__version__ = "0.3.0"

_LAZY = {"METHODS": "twoview", "Status": "twoview", "Triangulation": "twoview",
         "relative_pose": "twoview", "triangulate": "twoview",
         "triangulate_world": "twoview", "retriangulate": "tracks",
         "Retriangulation": "tracks", "cam_rays": "cameras", "project": "cameras",
         "to_reconstruction": "colmap", "triangulate_images": "multiview"}
__all__ = sorted(_LAZY) + ["__version__"]


def __getattr__(name):
    if name in _LAZY:
        import importlib
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'angtri' has no attribute {name!r}")


def __dir__():
    return __all__
