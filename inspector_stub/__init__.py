"""Inspector robot stub: receives the handover and plans stand-off and coverage poses."""

__version__ = "0.1.0"
