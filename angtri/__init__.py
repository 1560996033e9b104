"""angtri: closed-form optimal two-view triangulation on angular errors.

The public names load on first use (PEP 562), so `import angtri` stays
cheap; `from angtri import triangulate` works as usual. Importing angtri
changes no signal handler, environment variable or warnings filter.
"""
# pycolmap 4.2.1's wheel and Python's zlib module clash: if pycolmap loads
# before zlib, the first zlib compression aborts the process (free(): invalid
# pointer). Loading zlib first avoids it (and after pycolmap it changes
# nothing); angtri itself never compresses (its reports are SVG and JPEG),
# so a caller who imported pycolmap first is safe with angtri, but should
# import zlib (or angtri) first for their own zlib use.
import zlib  # noqa: F401  isort: skip

__version__ = "0.6.0"

_LAZY = {"METHODS": "twoview", "Status": "twoview", "Triangulation": "twoview",
         "relative_pose": "twoview", "triangulate": "twoview", "triangulate_world": "twoview",
         "Scene": "scene", "Camera": "scene", "read_model": "io.colmap", "write_model": "io.colmap",
         "cam_rays": "cameras", "project": "cameras", "Cancelled": "control"}
_COMMANDS = {"retriangulate": "retriangulate", "triangulate_images": "triangulate"}   # their compute()
__all__ = sorted(_LAZY) + sorted(_COMMANDS) + ["__version__"]


def __getattr__(name):
    import importlib
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    elif name in _COMMANDS:
        value = importlib.import_module(f".commands.{_COMMANDS[name]}", __name__).compute
    else:
        raise AttributeError(f"module 'angtri' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return __all__
