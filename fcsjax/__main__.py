"""``python -m fcsjax``: the same as the ``fcsjax`` command."""

import sys

from fcsjax.cli import console

sys.exit(console())
