"""``python -m fkcal``: the command line."""

import sys

try:
    from fkcal.cli import entry
except KeyboardInterrupt:  # a Ctrl-C while the command line's first modules load: no traceback
    print("fkcal: interrupted", file=sys.stderr)
    sys.exit(130)

entry()
