"""A deposit both Explorers saw is planned once, across processes (issue 23 part 7): two real
handover nodes whose stand-in map nodes (tests/fleet_roles.py) hand over the same four deposits in
the same drift, and two `inspector listen --fleet` processes over loopback. Each Explorer splits
its areas between the two Inspectors on its own, so each deposit lies in an area of each Explorer,
possibly given to different Inspectors; both Inspectors merge the same two bundles the same way and
together plan every deposit exactly once, naming both Explorers. Waits are polls with deadlines."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from fleet_roles import running_fleet

from schema.messages import StandoffPlan

pytestmark = pytest.mark.slow

MISSION = "m-fleet-merge"
EXPLORERS = ("explorer-a", "explorer-b")  # both map the drift at y = 0: the same four deposits
INSPECTORS = ("inspector-1", "inspector-2")
DEPOSITS = (10, 20, 30, 40)


def _plans(outs: dict[str, Path]) -> dict[str, StandoffPlan] | None:
    """Every Inspector's plan once it covers both Explorers' bundles, both assigning to both Inspectors."""
    plans = {}
    for inspector, out in outs.items():
        try:
            fleet = json.loads((out / "fleet.json").read_text())
            plan = StandoffPlan.model_validate_json((out / "plan.json").read_text())
        except (FileNotFoundError, ValueError):
            return None
        if set(fleet) != set(EXPLORERS) or any(fleet[e].get("assigned_areas") is None for e in EXPLORERS):
            return None
        if [b.explorer_id for b in plan.bundles] != sorted(EXPLORERS):
            return None
        plans[inspector] = plan
    return plans


def test_a_deposit_both_explorers_saw_is_planned_once_by_the_two_inspectors(tmp_path, supervisor):
    drifts = dict.fromkeys(EXPLORERS, 0.0)  # both map the drift at y = 0
    with running_fleet(tmp_path, supervisor, MISSION, drifts, INSPECTORS) as fleet:
        procs, outs = fleet.procs, fleet.outs
        deadline = time.monotonic() + 180
        plans = None
        while time.monotonic() < deadline:
            for name, proc in procs.items():
                assert proc.poll() is None, f"{name} ended early (rc {proc.returncode})"
            plans = _plans(outs)
            fleets = {i: json.loads((outs[i] / "fleet.json").read_text()) for i in INSPECTORS} if plans else {}
            # Settled when both Explorers assign areas to both Inspectors (the live set seen by both).
            if plans and all(
                sorted(a for i in INSPECTORS for a in fleets[i][e]["assigned_areas"]) == list(DEPOSITS)
                and all(fleets[i][e]["assigned_areas"] for i in INSPECTORS)
                for e in EXPLORERS
            ):
                break
            time.sleep(0.3)
        else:
            raise AssertionError(f"the two Inspectors never planned both Explorers' split areas: {plans}")
        targets = [t for i in INSPECTORS for t in plans[i].targets]
        # Each deposit once over both Inspectors (eight polygons handed over, four planned) ...
        assert sorted(t.deposit_id for t in targets) == list(DEPOSITS), [(t.deposit_id, t.sources) for t in targets]
        for t in targets:
            # ... from the better-observed source (a tie: the lower Explorer id), naming both.
            assert [(s.explorer_id, s.deposit_id) for s in t.sources] == [(e, t.deposit_id) for e in EXPLORERS]
