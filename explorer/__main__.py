"""python -m explorer: the explorer command line."""

from explorer.cli import app

app()
