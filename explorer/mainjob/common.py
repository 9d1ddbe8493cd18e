"""What every part of the main job shares: its error, the Inspector's id, the repository root."""

from __future__ import annotations

from pathlib import Path

INSPECTOR_ID = "inspector-1"
ROOT = Path(__file__).resolve().parents[2]


class MainJobError(RuntimeError):
    """A process of the mission failed or the mission did not finish in time."""
