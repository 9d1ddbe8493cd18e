"""A fleet Inspector registering a not-surveyed Explorer's map itself (inspector_stub/fleet_register.py):
what it registers and when, against which reference, a refusal kept unplanned with its reason, and
an accepted registration planned in the mission frame. Pure: bundles and synthetic maps in memory
(the live, multi-process case is in tests/test_fleet.py)."""

from __future__ import annotations

import hashlib

import numpy as np
from test_fleet_plan import _bundle

from explorer.config import FleetRegisterConfig, InspectorConfig
from inspector_stub.fleet_plan import plan_fleet
from inspector_stub.fleet_register import (
    REGISTRATION_FILE,
    Registration,
    apply_registrations,
    read_registration,
    reference_for,
    register,
    registrations_due,
    tiles_changed,
)
from schema.messages import FrameAlignment, MapTileRef

NOT_SURVEYED = FrameAlignment(world_from_odom=np.eye(4), status="refused", reason="not_registered")
SHIFT = np.array([[1.0, 0.0, 0.0, 3.0], [0.0, 1.0, 0.0, -2.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
SURVEYED = FrameAlignment(world_from_odom=SHIFT, status="surveyed")


def _tiles(bundle, contents: dict[str, str]):
    refs = [
        MapTileRef(
            tile_key=k,
            content_hash=hashlib.sha256(c.encode()).hexdigest(),
            codec="t",
            n_points=1,
            n_bytes=1,
            max_error_m=0.01,
        )
        for k, c in contents.items()
    ]
    return bundle.model_copy(update={"tiles": refs})


def _fleet(b_tiles=None):
    a = _tiles(_bundle("explorer-a", 0.0, alignment=SURVEYED), {"0_0_0": "a0", "1_0_0": "a1"})
    b = _tiles(_bundle("explorer-b", 0.0, alignment=NOT_SURVEYED), b_tiles or {"0_0_0": "b0", "1_0_0": "b1"})
    c = _bundle("explorer-c", 0.0)  # no alignment: its frame is the mission's
    return {"explorer-a": a, "explorer-b": b, "explorer-c": c}


def _record(bundles, explorer="explorer-b", reference="explorer-a", status="registered", **kw):
    from inspector_stub.fleet_register import tile_hashes

    return Registration(
        explorer,
        reference,
        status,
        "inspector-1",
        tiles=tile_hashes(bundles[explorer]),
        reference_tiles=tile_hashes(bundles[reference]),
        **kw,
    )


def test_the_reference_is_the_configured_explorer_or_the_lowest_id_in_the_mission_frame():
    bundles = _fleet()
    assert reference_for(bundles, FleetRegisterConfig()) == "explorer-a"
    assert reference_for(bundles, FleetRegisterConfig(reference_explorer="explorer-c")) == "explorer-c"
    # a configured reference that is itself not surveyed is none at all (no fallback to another)
    assert reference_for(bundles, FleetRegisterConfig(reference_explorer="explorer-b")) is None
    assert reference_for({"explorer-b": bundles["explorer-b"]}, FleetRegisterConfig()) is None


def test_a_not_surveyed_explorer_is_registered_once_then_again_only_when_its_tiles_changed_enough():
    config = FleetRegisterConfig(min_changed_tiles=2)
    bundles = _fleet()
    assert registrations_due(bundles, {}, config) == [("explorer-b", "explorer-a")]
    assert registrations_due(bundles, {}, FleetRegisterConfig(enabled=False)) == []
    done = {"explorer-b": _record(bundles)}
    assert registrations_due(bundles, done, config) == []
    one = _fleet({"0_0_0": "b0", "1_0_0": "b1-changed"})
    assert tiles_changed(done["explorer-b"].tiles, {t.tile_key: t.content_hash for t in one["explorer-b"].tiles}) == 1
    assert registrations_due(one, done, config) == []  # 1 tile changed < 2
    two = _fleet({"0_0_0": "b0", "1_0_0": "b1-changed", "2_0_0": "b2"})
    assert registrations_due(two, done, config) == [("explorer-b", "explorer-a")]
    gone = _fleet({"0_0_0": "b0"})
    assert registrations_due(gone, done, FleetRegisterConfig(min_changed_tiles=1)) == [("explorer-b", "explorer-a")]
    # registered to another reference than the one now chosen: registered again
    other = FleetRegisterConfig(reference_explorer="explorer-c")
    assert registrations_due(bundles, done, other) == [("explorer-b", "explorer-c")]


def test_a_refused_registration_keeps_the_explorer_unplanned_with_its_reason():
    # Two straight parallel walls: the drift is pinned across but not along it (a degenerate
    # overlap), or RANSAC's match fits poorly; either way refused by name, not planned.
    rng = np.random.default_rng(0)
    x = rng.uniform(0.0, 30.0, 20000)
    wall = np.column_stack([x, np.where(rng.random(len(x)) < 0.5, -2.0, 2.0), rng.uniform(0.0, 3.0, len(x))])
    bundles = _fleet()
    config = FleetRegisterConfig(align={"ransac_iterations": 5000})
    record = register(
        "explorer-b",
        bundles["explorer-b"],
        wall,
        "explorer-a",
        bundles["explorer-a"],
        wall - SHIFT[:3, 3],
        config,
        "inspector-1",
    )
    assert record.status == "refused" and record.reason in ("degenerate", "poor_fit", "too_little_overlap"), record
    assert record.world_from_odom == np.eye(4).tolist() and record.by == "inspector-1"
    planned = apply_registrations(bundles, {"explorer-b": record})
    assert planned["explorer-b"].alignment.reason == record.reason
    fleet = plan_fleet(planned, "inspector-1", InspectorConfig())
    assert fleet.shares["explorer-b"].planned_areas == [] and fleet.shares["explorer-b"].refused == record.reason
    assert {s.explorer_id for t in fleet.plan.targets for s in t.sources} == {"explorer-a", "explorer-c"}


def test_an_accepted_registration_plans_the_explorer_in_the_mission_frame():
    bundles = _fleet()
    quarter = np.array([[0.0, -1.0, 0.0, 5.0], [1.0, 0.0, 0.0, -2.0], [0.0, 0.0, 1.0, 0.5], [0.0, 0.0, 0.0, 1.0]])
    done = {"explorer-b": _record(bundles, world_from_odom=quarter.tolist(), fitness=0.9, rmse_m=0.05)}
    planned = apply_registrations(bundles, done)
    a = planned["explorer-b"].alignment
    assert a.status == "registered" and a.reference_explorer == "explorer-a" and np.allclose(a.world_from_odom, quarter)
    assert planned["explorer-a"] is bundles["explorer-a"] and planned["explorer-c"] is bundles["explorer-c"]
    fleet = plan_fleet(planned, "inspector-1", InspectorConfig(merge={"enabled": False}))
    assert fleet.shares["explorer-b"].planned_areas == [10, 30] and not fleet.shares["explorer-b"].refused
    polygon = next(p for p in bundles["explorer-b"].polygons if p.deposit_id == 10)
    target = next(t for t in fleet.plan.targets if t.sources[0].explorer_id == "explorer-b" and t.deposit_id == 10)
    centroid = quarter[:3, :3] @ polygon.centroid + quarter[:3, 3]
    assert np.linalg.norm(target.position - centroid) < 2.0  # the stand-off in front of the moved polygon


def test_a_registration_is_kept_across_a_restart_and_a_bad_record_is_none(tmp_path):
    bundles = _fleet()
    record = _record(bundles, world_from_odom=SHIFT.tolist(), fitness=0.9, attempts=2)
    path = tmp_path / REGISTRATION_FILE
    path.write_bytes(record.to_json())
    back = read_registration(path)
    assert back == record
    assert registrations_due(bundles, {"explorer-b": back}, FleetRegisterConfig()) == []  # not registered again
    assert back.summary()["tiles"] == 2 and back.summary()["world_from_odom"] == SHIFT.tolist()
    path.write_text('{"explorer": "explorer-b"}')
    assert read_registration(path) is None and read_registration(tmp_path / "none.json") is None
