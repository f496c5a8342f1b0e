"""``python -m fkcal``: the command line."""

import sys

from fkcal.cli import main

sys.exit(main())
