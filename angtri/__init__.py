"""angtri: closed-form optimal two-view triangulation on angular errors."""
# pycolmap's wheel carries its own libz under the system soname: if it loads
# first, Python's zlib module binds to it and crashes (free(): invalid
# pointer) on the first compressobj().flush(). Load the real one first.
import zlib  # noqa: F401  isort: skip
import os

# Prefer OpenMP over a too-old TBB (numba warns at every first parallel call).
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp workqueue tbb")
from .triangulate import (METHODS, Status, Triangulation, relative_pose,
                          triangulate, triangulate_world)

from .tracks import Retriangulation, retriangulate  # noqa: E402

__version__ = "0.1.0"
__all__ = ["METHODS", "Status", "Triangulation", "relative_pose", "triangulate",
           "triangulate_world", "retriangulate", "Retriangulation", "__version__"]
