"""``python -m controller_service.native``: build the C library into the package (at installation)."""

import sys

from . import main

sys.exit(main())
