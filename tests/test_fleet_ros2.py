"""A fleet Inspector's ROS 2 outputs and MCAP export (inspector_stub/fleet_ros2.py, issue 23 part 2):
every Explorer's map and polygons in one frame, the Explorer named in each marker namespace,
map topic and map frame id, its frame tied to the mission frame on /tf_static."""

from __future__ import annotations

import json

import numpy as np
from fleet_roles import scene
from rosbags.highlevel import AnyReader
from typer.testing import CliRunner

from explorer.config import HandoverConfig, InspectorConfig
from explorer.handover.bundle import make_bundle, store_map_tiles
from explorer.handover.chunk_store import ChunkStore
from inspector_stub.cli import app
from inspector_stub.fleet_plan import plan_fleet
from inspector_stub.node import write_inspector_config
from schema.messages import FrameAlignment, InspectorAreas

TURN = np.array([[0.0, -1.0, 0.0, 5.0], [1.0, 0.0, 0.0, -2.0], [0.0, 0.0, 1.0, 0.5], [0.0, 0.0, 0.0, 1.0]])


def fleet_folder(out):
    """What `inspector listen --fleet` leaves for inspector-1 of two Explorers, explorer-b
    registered to explorer-a by a quarter turn."""
    bundles = {}
    for explorer, y in (("explorer-a", 0.0), ("explorer-b", 40.0)):
        graph, _ = scene(y)
        polygons = [p for d in graph.deposits for p in d.polygons]
        points = np.random.default_rng(len(explorer)).uniform([0, y, 0], [40, y + 3, 3], size=(2000, 3))
        folder = out / "explorers" / explorer
        tiles = store_map_tiles(points, HandoverConfig(), ChunkStore(folder / "chunks"))
        areas = [InspectorAreas(inspector_id="inspector-1", area_ids=[10, 20, 30, 40])]
        bundle = make_bundle(
            2, "m", explorer, 1_700_000_000_000_000_000, graph, polygons, tiles, HandoverConfig(), areas
        )
        if explorer == "explorer-b":
            alignment = FrameAlignment(world_from_odom=TURN, status="registered", reference_explorer="explorer-a")
            bundle = bundle.model_copy(update={"alignment": alignment})
        bundles[explorer] = bundle
        (folder / "bundle.json").write_text(bundle.model_dump_json())
    plan = plan_fleet(bundles, "inspector-1", InspectorConfig()).plan
    (out / "plan.json").write_text(plan.model_dump_json())
    (out / "fleet.json").write_text(json.dumps({e: {"bundle_version": 2} for e in bundles}))
    write_inspector_config(out, InspectorConfig())
    return bundles


def test_the_fleet_export_names_every_explorer_in_one_frame(tmp_path):
    out = tmp_path / "out"
    bundles = fleet_folder(out)
    bag = tmp_path / "bag"
    result = CliRunner(env={"COLUMNS": "2000"}).invoke(app, ["export", "--from", str(out), "--ros2-bag", str(bag)])
    assert result.exit_code == 0, result.output
    decoded = {}
    with AnyReader([bag]) as reader:
        for connection, _, raw in reader.messages():
            decoded[connection.topic] = reader.deserialize(raw, connection.msgtype)
    # markers: one DELETEALL, then each Explorer's polygons under its own namespaces, mission frame
    markers = decoded["/inspector_1/deposit_markers"].markers
    assert markers[0].action == 3 and all(m.header.frame_id == "map" for m in markers)
    spaces = {m.ns for m in markers[1:]}
    assert spaces == {f"explorer_{x}/deposit_{k}" for x in "ab" for k in ("outline", "normal", "label")}
    b_outline = [m for m in markers if m.ns == "explorer_b/deposit_outline"]
    corner = bundles["explorer-b"].polygons[0].corners[0]
    assert any(
        np.allclose([m.points[0].x, m.points[0].y, m.points[0].z], TURN[:3, :3] @ corner + TURN[:3, 3])
        for m in b_outline
    )
    # maps: each Explorer's tiles on its own topics, in its own frame, tied to the mission frame
    for explorer, token in (("explorer-a", "explorer_a"), ("explorer-b", "explorer_b")):
        clouds = [t for t in decoded if t.startswith(f"/inspector_1/map_tiles/{token}/t_")]
        assert len(clouds) == len(bundles[explorer].tiles)
        assert all(decoded[t].header.frame_id == f"{token}/odom" for t in clouds)
        index = decoded[f"/inspector_1/map_tiles_index/{token}"]
        assert sorted(v.key for v in index.values) == sorted(clouds)
    transforms = {t.child_frame_id: t for t in decoded["/tf_static"].transforms}
    assert set(transforms) == {"explorer_a/odom", "explorer_b/odom"}
    b = transforms["explorer_b/odom"].transform
    assert transforms["explorer_b/odom"].header.frame_id == "map"
    assert (b.translation.x, b.translation.y, b.translation.z) == (5.0, -2.0, 0.5)
    assert np.allclose([b.rotation.x, b.rotation.y, b.rotation.z, b.rotation.w], [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    a = transforms["explorer_a/odom"].transform
    assert (a.translation.x, a.rotation.w) == (0.0, 1.0)  # no alignment stated: the mission frame itself
