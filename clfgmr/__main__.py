"""``python -m clfgmr`` = the ``clfgmr`` command."""

import sys

from .cli import main

sys.exit(main())
