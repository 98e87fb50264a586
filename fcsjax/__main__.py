"""``python -m fcsjax``: the same as the ``fcsjax`` command."""

import sys

from .cli import main

sys.exit(main())
