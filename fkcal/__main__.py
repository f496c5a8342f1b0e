"""``python -m fkcal``: the command line."""

from fkcal.cli import entry

entry()
