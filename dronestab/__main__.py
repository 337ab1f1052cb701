"""`python -m dronestab` runs the command line."""

import sys

from dronestab.cli import main

sys.exit(main())
