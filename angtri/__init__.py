"""angtri: closed-form optimal two-view triangulation on angular errors."""
from .triangulate import (METHODS, Status, Triangulation, relative_pose,
                          triangulate, triangulate_world)

__version__ = "0.1.0"
__all__ = ["METHODS", "Status", "Triangulation", "relative_pose", "triangulate",
           "triangulate_world", "__version__"]
