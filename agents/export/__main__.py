"""``python -m agents.export``: see :mod:`agents.export.cli`."""

import sys

from .cli import main

sys.exit(main())
