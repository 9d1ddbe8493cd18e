"""python -m inspector_stub: the inspector command line."""

from inspector_stub.cli import entry

entry()
