"""Prints the stats of a mission's nodes as one JSON line about every 0.3 s, until killed
(tests/mission.py runs it inside a network namespace the test process cannot reach)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from mission import Mission  # noqa: E402

if __name__ == "__main__":
    mission = Mission(Path("."), Path("."), sys.argv[1])
    while True:
        print(json.dumps({node: mission.query_stats(node) for node in ("map", "handover", "inspector")}), flush=True)
        time.sleep(0.3)
