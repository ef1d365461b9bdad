"""``python -m quadflow ...``: the same command line as ``quadflow ...``."""

import sys

from .cli import main

sys.exit(main())
