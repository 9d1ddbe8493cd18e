"""python -m explorer: the explorer command line."""

from explorer.cli import entry

entry()
