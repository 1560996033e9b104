"""`python -m angtri` runs the command line."""
import sys

from angtri.cli import run

sys.exit(run())
