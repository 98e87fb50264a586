"""``python -m fcsjax``: the same as the ``fcsjax`` command."""

import sys

from fcsjax.cli import main

sys.exit(main())
