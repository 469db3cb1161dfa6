"""``python -m controller_service``: run the controller service (same as ``wmr-controller``)."""

import sys

from .cli import main

sys.exit(main())
