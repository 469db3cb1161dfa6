"""``python -m wmr_cosim``: the command line (same as ``wmr-cosim``)."""

import sys

from .cli import main

sys.exit(main())
