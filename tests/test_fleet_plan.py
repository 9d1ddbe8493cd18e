"""One Inspector's tour over several Explorers' bundles (inspector_stub/fleet_plan.py) and the
`--explorer-key NAME=PATH` parsing of `inspector listen`, and each Explorer taken only with
its own keys (issue 23 parts 1-2)."""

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


def test_each_explorer_is_taken_only_with_its_own_keys(tmp_path):
    """FleetReceiver over real Zenoh sessions (one process): explorer-a signs with the key the
    Inspector trusts for it and is planned; explorer-b signs with a key the Inspector does not
    hold for explorer-b and is refused; explorer-c, alive but named by no key, is not taken."""
    import threading
    import time

    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from ports import free_port

    from explorer.channels import Keys
    from explorer.handover.bundle import store_map_tiles
    from explorer.handover.chunk_store import ChunkStore
    from explorer.handover.service import HandoverService
    from explorer.transport import open_session
    from inspector_stub.fleet import FleetReceiver

    keys = Keys("m")
    key_a, key_b = Ed25519PrivateKey.generate(), Ed25519PrivateKey.generate()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    with open_session(mode="router", listen=[endpoint]) as explorer, open_session(connect=[endpoint]) as inspector:
        services = {}
        for name, key, y in (("explorer-a", key_a, 0.0), ("explorer-b", key_b, 40.0), ("explorer-c", None, 80.0)):
            store = ChunkStore(tmp_path / name)
            graph, _ = scene(y)
            tiles = store_map_tiles(np.array([[1.0, y + 2, 0.5], [13.0, y + 2, 0.5]]), HandoverConfig(), store)
            polygons = [p for d in graph.deposits for p in d.polygons]
            services[name] = HandoverService(explorer, keys, store, name, signing_key=key)
            services[name].publish(make_bundle(1, "m", name, time.time_ns(), graph, polygons, tiles, HandoverConfig()))
        trusted = {"explorer-a": [key_a.public_key()], "explorer-b": [key_a.public_key()]}
        fleet = FleetReceiver(inspector, keys, tmp_path / "out", "inspector-1", InspectorConfig(), trusted)
        thread = threading.Thread(target=fleet.run, args=(stop,))
        thread.start()
        try:
            deadline = time.monotonic() + 60
            while not (
                fleet.latest_plan is not None
                and fleet.receivers["explorer-b"].stats.errors.get("unknown_signing_key")
                and fleet.stats.errors.get("untrusted_explorer")
            ):
                assert time.monotonic() < deadline, (fleet.latest_plan, fleet.status_fields())
                time.sleep(0.1)
        finally:
            stop.set()
            thread.join(timeout=30)
            fleet.close()
            for service in services.values():
                service.close()
    assert sorted(fleet.receivers) == ["explorer-a", "explorer-b"]  # explorer-c: alive, but no key names it
    assert sorted(fleet.complete) == ["explorer-a"]
    plan = fleet.latest_plan.plan
    assert {s.explorer_id for t in plan.targets for s in t.sources} == {"explorer-a"} and len(plan.targets) == 4
    assert (tmp_path / "out" / "explorers" / "explorer-a" / "bundle.json").is_file()
    assert not (tmp_path / "out" / "explorers" / "explorer-b" / "bundle.json").exists()
