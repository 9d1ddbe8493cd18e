"""One Inspector's tour over several Explorers' bundles (inspector_stub/fleet_plan.py) and the
`--explorer-key NAME=PATH` parsing of `inspector listen` (issue 23 part 2)."""

from __future__ import annotations

import numpy as np
import pytest
from fleet_roles import scene

from explorer.config import HandoverConfig, InspectorConfig
from explorer.handover.bundle import make_bundle
from inspector_stub.cli import parse_explorer_keys
from inspector_stub.fleet_plan import plan_fleet, polygon_in_world
from schema.messages import FrameAlignment, InspectorAreas

ASSIGNED = {"inspector-1": [10, 30], "inspector-2": [20, 40]}


def _bundle(explorer: str, y: float, version: int = 1, alignment=None, assignments=ASSIGNED):
    graph, _ = scene(y)
    polygons = [p for d in graph.deposits for p in d.polygons]
    areas = [InspectorAreas(inspector_id=i, area_ids=a) for i, a in sorted(assignments.items())]
    bundle = make_bundle(version, "m", explorer, 1, graph, polygons, [], HandoverConfig(), areas)
    return bundle.model_copy(update={"alignment": alignment})


def test_one_tour_over_the_areas_each_explorer_assigned_to_this_inspector():
    bundles = {"explorer-b": _bundle("explorer-b", 40.0, 3), "explorer-a": _bundle("explorer-a", 0.0, 5)}
    fleet = plan_fleet(bundles, "inspector-1", InspectorConfig())
    plan = fleet.plan
    assert [(b.explorer_id, b.bundle_version) for b in plan.bundles] == [("explorer-a", 5), ("explorer-b", 3)]
    assert plan.bundle_version == 5
    assert {(s.explorer_id, s.deposit_id) for t in plan.targets for s in t.sources} == {
        (e, d) for e in bundles for d in (10, 30)
    }
    assert sorted(t.order for t in plan.targets) == list(range(4))
    # own areas by rank across Explorers: both rank-0 areas (deposit 10) before both rank-2 ones (30)
    visit = [t.deposit_id for t in sorted(plan.targets, key=lambda t: t.order)]
    assert visit[:2] == [10, 10] and visit[2:] == [30, 30]
    assert {e: (s.assigned_areas, s.planned_areas) for e, s in fleet.shares.items()} == {
        e: ([10, 30], [10, 30]) for e in bundles
    }
    other = plan_fleet(bundles, "inspector-2", InspectorConfig()).plan
    mine = {(s.explorer_id, s.deposit_id) for t in plan.targets for s in t.sources}
    theirs = {(s.explorer_id, s.deposit_id) for t in other.targets for s in t.sources}
    assert not mine & theirs and len(mine | theirs) == 8  # every deposit of both planned once


def test_a_bundle_is_planned_in_the_mission_frame_or_not_at_all():
    quarter = np.array([[0.0, -1.0, 0.0, 5.0], [1.0, 0.0, 0.0, -2.0], [0.0, 0.0, 1.0, 0.5], [0.0, 0.0, 0.0, 1.0]])
    turned = FrameAlignment(world_from_odom=quarter, status="registered", reference_explorer="explorer-a")
    refused = FrameAlignment(world_from_odom=np.eye(4), status="refused", reason="overlap 3.1 m < 20 m")
    bundles = {"explorer-a": _bundle("explorer-a", 0.0), "explorer-b": _bundle("explorer-b", 40.0, alignment=turned)}
    plan = plan_fleet(bundles, "inspector-1", InspectorConfig()).plan
    polygon = next(p for p in bundles["explorer-b"].polygons if p.deposit_id == 10)
    moved = polygon_in_world(polygon, quarter)
    assert np.allclose(moved.centroid, quarter[:3, :3] @ polygon.centroid + quarter[:3, 3])
    assert np.allclose(moved.normal, [1.0, 0.0, 0.0]) and np.all(moved.bbox_min <= moved.bbox_max)
    target = next(t for t in plan.targets if t.sources[0].explorer_id == "explorer-b" and t.deposit_id == 10)
    assert np.allclose(target.position, moved.centroid + InspectorConfig().eta_m * moved.normal)
    bundles["explorer-b"] = _bundle("explorer-b", 40.0, alignment=refused)
    fleet = plan_fleet(bundles, "inspector-1", InspectorConfig())
    assert {t.sources[0].explorer_id for t in fleet.plan.targets} == {"explorer-a"}
    assert (
        fleet.shares["explorer-b"].refused == "overlap 3.1 m < 20 m" and fleet.shares["explorer-b"].planned_areas == []
    )


def test_explorer_keys_name_their_explorer(tmp_path):
    a, b = tmp_path / "a.pub", tmp_path / "b.pub"
    a.touch()
    b.touch()
    assert parse_explorer_keys([f"explorer-1={a}", f"explorer-2={b}", f"explorer-2={a}"]) == (
        {"explorer-1": [a], "explorer-2": [b, a]},
        [],
    )
    assert parse_explorer_keys([str(a), str(b)]) == ({}, [a, b])  # the one Explorer's keys (a rotation)
    with pytest.raises(ValueError, match="not both"):
        parse_explorer_keys([str(a), f"explorer-2={b}"])
    with pytest.raises(ValueError, match="no such key file"):
        parse_explorer_keys([f"explorer-1={tmp_path / 'missing.pub'}"])
    with pytest.raises(ValueError, match="free of"):
        parse_explorer_keys([f"explorer/1={a}"])
