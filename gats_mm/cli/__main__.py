"""``python -m gats_mm.cli``: the ``gats-mm`` command line (``torchrun -m gats_mm.cli`` too)."""

import sys

from gats_mm.cli import main

sys.exit(main())
