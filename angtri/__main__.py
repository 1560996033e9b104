"""`python -m angtri` runs the command line."""
import sys

from angtri.cli.main import main

sys.exit(main())
