"""The Inspector's ROS 2 outputs (inspector_stub/ros2_out.py, ros2_io.py): every message decodes
back with rosbags' typestore and holds the values of plan.json, bundle.json and map.pcd; the
`inspector export --ros2-bag` MCAP rosbag2 opens with rosbags' AnyReader and the mcap package's
reader. The live publishing from `inspector listen` in a real mission: tests/test_ros2_live.py."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from explorer.config import HandoverConfig, InspectorConfig, Ros2OutputConfig
from explorer.handover.bundle import make_bundle, store_map_tiles
from explorer.handover.chunk_store import ChunkStore
from inspector_stub.cli import app
from inspector_stub.node import assemble_map, plan_bundle, write_inspector_config, write_plan
from inspector_stub.ros2_io import read_output_folder
from inspector_stub.ros2_out import (
    DIAGNOSTIC_STATUS,
    MARKER_ARRAY,
    MARKER_NAMESPACES,
    MARKER_PARTS,
    PATH,
    POINT_CLOUD2,
    POSE_ARRAY,
    marker_id,
    mineral_colour,
    plan_messages,
    ros_namespace,
    tile_token,
    typestore,
)
from schema.generate import golden_messages

MISSION = "ros2-mission"
# The default plan topics of Inspector "inspector-1": its id as the namespace (the tiled map:
# tests/test_ros2_tiles.py); the whole map as one cloud only with whole_map.
TYPES = {
    "/inspector_1/standoff_poses": POSE_ARRAY,
    "/inspector_1/standoff_path": PATH,
    "/inspector_1/deposit_markers": MARKER_ARRAY,
}
WHOLE_MAP = {**TYPES, "/inspector_1/map_cloud": POINT_CLOUD2}


def inspector_folder(out: Path, config: InspectorConfig | None = None, version: int = 3) -> Path:
    """An Inspector output folder as `inspector listen` writes it, from a bundle with real map
    tiles and the golden scene graph's polygons (two minerals)."""
    config = config or InspectorConfig()
    store = ChunkStore(out / "chunks")
    points = np.random.default_rng(3).uniform([0, 0, 0], [24, 18, 4], size=(3000, 3))
    graph = golden_messages()["scene_graph"]
    polygons = [p for d in graph.deposits for p in d.polygons]
    bundle = make_bundle(
        version,
        MISSION,
        "explorer-1",
        1_765_000_000_123_456_789,
        graph,
        polygons,
        store_map_tiles(points, HandoverConfig(), store),
        HandoverConfig(),
    )
    write_inspector_config(out, config)
    write_plan(out, bundle, plan_bundle(bundle, "inspector-1", config), assemble_map(bundle, store))
    return out


def plain(output: str) -> str:
    """CLI output without rich's error box: words joined by single spaces."""
    return " ".join(output.replace("│", " ").replace("╭", " ").replace("╰", " ").split())


def decode(message_or_raw, msgtype: str | None = None):
    if msgtype is None:
        return typestore().deserialize_cdr(message_or_raw.cdr(), message_or_raw.msgtype)
    return typestore().deserialize_cdr(message_or_raw, msgtype)


def check_against_folder(decoded: dict[str, object], out: Path, config: Ros2OutputConfig | None = None) -> None:
    """Decoded messages by topic against the folder's plan.json, bundle.json and map.pcd (the
    whole-map cloud where there is one)."""
    config = config or Ros2OutputConfig()
    plan = json.loads((out / "plan.json").read_text())
    bundle = json.loads((out / "bundle.json").read_text())
    targets = sorted(plan["targets"], key=lambda t: t["order"])
    assert targets, "a plan with nothing to check"
    stamp = divmod(bundle["created_ns"], 1_000_000_000)
    ns = "/" + (ros_namespace(plan["inspector_id"]) if config.namespace is None else config.namespace)
    poses, path = decoded[f"{ns}/{config.poses_topic}"], decoded[f"{ns}/{config.path_topic}"]
    markers, cloud = decoded[f"{ns}/{config.markers_topic}"], decoded.get(f"{ns}/{config.map_topic}")
    for header in (
        poses.header,
        path.header,
        *([cloud.header] if cloud is not None else []),
        *(p.header for p in path.poses),
        *(m.header for m in markers.markers),
    ):
        assert (header.frame_id, header.stamp.sec, header.stamp.nanosec) == (config.frame_id, *stamp)

    # Poses and path: the targets' positions and orientations, in visit order.
    assert len(poses.poses) == len(path.poses) == len(targets)
    for target, pose, stamped in zip(targets, poses.poses, path.poses, strict=True):
        for p in (pose, stamped.pose):
            assert [p.position.x, p.position.y, p.position.z] == target["position"]
            assert [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w] == target["orientation_xyzw"]

    # Markers: DELETEALL first, then outline / normal / label of each planned polygon.
    marker = typestore().types["visualization_msgs/msg/Marker"]
    first, *rest = markers.markers
    assert first.action == marker.DELETEALL and first.ns == ""
    polygons = {(p["deposit_id"], p["part"]): p for p in bundle["polygons"]}
    assert len(rest) == 3 * len(targets)
    for i, target in enumerate(targets):
        polygon = polygons[(target["deposit_id"], target["part"])]
        outline, arrow, label = rest[3 * i : 3 * i + 3]
        ident = target["deposit_id"] * MARKER_PARTS + target["part"]
        assert [(m.ns, m.id, m.action) for m in (outline, arrow, label)] == [
            (MARKER_NAMESPACES[k], ident, marker.ADD) for k in ("outline", "normal", "label")
        ]
        assert (outline.type, arrow.type, label.type) == (marker.LINE_STRIP, marker.ARROW, marker.TEXT_VIEW_FACING)
        corners = np.array(polygon["corners"])
        np.testing.assert_array_equal([[q.x, q.y, q.z] for q in outline.points], np.vstack([corners, corners[:1]]))
        start, tip = ([q.x, q.y, q.z] for q in arrow.points)
        np.testing.assert_array_equal(start, polygon["centroid"])
        np.testing.assert_allclose((np.array(tip) - start) / config.normal_arrow_m, polygon["normal"], atol=1e-12)
        np.testing.assert_allclose(
            [label.pose.position.x, label.pose.position.y, label.pose.position.z], tip, atol=1e-12
        )
        assert label.text == f"{polygon['deposit_id']}.{polygon['part']} {polygon['mineral']}"
        colour = mineral_colour(polygon["mineral"])
        for m in (outline, arrow):
            assert (m.color.r, m.color.g, m.color.b, m.color.a) == pytest.approx((*colour, 1.0))

    # PointCloud2: x, y, z float32, the map's points in order.
    if cloud is None:
        return
    columns = read_output_folder(out)[2]
    assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
        ("x", 0, 7, 1),
        ("y", 4, 7, 1),
        ("z", 8, 7, 1),
    ]
    assert (cloud.height, cloud.width, cloud.point_step, cloud.row_step, cloud.is_bigendian) == (
        1,
        len(columns),
        12,
        12 * len(columns),
        False,
    )
    np.testing.assert_array_equal(np.frombuffer(cloud.data.tobytes(), "<f4").reshape(-1, 3), columns)


def test_every_message_decodes_and_matches_the_plan(tmp_path):
    out = inspector_folder(tmp_path / "out")
    plan, bundle, points = read_output_folder(out)
    assert len(points) > 1000 and len({t.area_id for t in plan.targets}) >= 1
    messages = plan_messages(plan, bundle.polygons, points, Ros2OutputConfig(), bundle.created_ns)
    assert {m.topic: m.msgtype for m in messages} == TYPES
    assert [m.key for m in messages] == [t.lstrip("/") for t in TYPES]  # zenoh-bridge-ros2dds' keys
    check_against_folder({m.topic: decode(m) for m in messages}, out)
    whole = plan_messages(plan, bundle.polygons, points, Ros2OutputConfig(whole_map=True), bundle.created_ns)
    assert {m.topic: m.msgtype for m in whole} == WHOLE_MAP
    check_against_folder({m.topic: decode(m) for m in whole}, out)


def test_settings_rename_topics_and_frame(tmp_path):
    config = Ros2OutputConfig(
        namespace="robots/insp_2", frame_id="mine", poses_topic="poses", normal_arrow_m=0.8, whole_map=True
    )
    out = inspector_folder(tmp_path / "out", InspectorConfig(ros2=config))
    plan, bundle, points = read_output_folder(out)
    messages = plan_messages(plan, bundle.polygons, points, config, bundle.created_ns)
    assert [m.key for m in messages] == [
        "robots/insp_2/poses",
        "robots/insp_2/standoff_path",
        "robots/insp_2/deposit_markers",
        "robots/insp_2/map_cloud",
    ]
    check_against_folder({m.topic: decode(m) for m in messages}, out, config)
    assert [m.topic for m in plan_messages(plan, bundle.polygons, points, Ros2OutputConfig(namespace=""), 0)][
        0
    ] == "/standoff_poses"
    with pytest.raises(ValueError, match="must differ"):
        plan_messages(plan, bundle.polygons, points, Ros2OutputConfig(path_topic="standoff_poses"), 0)
    with pytest.raises(ValueError, match="must differ"):
        plan_messages(plan, bundle.polygons, points, Ros2OutputConfig(tiles_index_topic="deposit_markers"), 0)
    with pytest.raises(ValueError):
        Ros2OutputConfig(map_topic="/absolute")


def test_an_inspector_id_becomes_a_ros_namespace():
    assert [ros_namespace(i) for i in ("inspector-1", "insp.2", "3rd", "ok_4")] == [
        "inspector_1",
        "insp_2",
        "_3rd",
        "ok_4",
    ]


def test_marker_ids_are_stable_and_bounded():
    assert marker_id(7, 2) == 702 and marker_id(7, 2) == marker_id(7, 2)
    assert len({marker_id(d, p) for d in range(50) for p in range(MARKER_PARTS)}) == 50 * MARKER_PARTS
    with pytest.raises(ValueError, match="part"):
        marker_id(1, MARKER_PARTS)
    with pytest.raises(ValueError, match="int32"):
        marker_id(2**31 // MARKER_PARTS + 1, 0)
    assert mineral_colour("magnesite") != mineral_colour("iron")
    assert mineral_colour("gold") == mineral_colour("Gold")  # any other mineral: a fixed palette entry


def test_a_newer_version_keeps_ids_and_deletes_stale_markers(tmp_path):
    """Version 4 without deposit 2: its markers are not in the array, and the DELETEALL first
    removes what version 3 showed; the other polygons keep their namespaces and ids."""
    out = inspector_folder(tmp_path / "out")
    plan, bundle, points = read_output_folder(out)
    before = decode(plan_messages(plan, bundle.polygons, points, Ros2OutputConfig(), 0)[2])
    kept = [p for p in bundle.polygons if p.deposit_id != 2]
    plan4 = plan.model_copy(update={"bundle_version": 4, "targets": [t for t in plan.targets if t.deposit_id != 2]})
    after = decode(plan_messages(plan4, kept, points, Ros2OutputConfig(), 0)[2])
    ids = lambda array: {(m.ns, m.id) for m in array.markers[1:]}  # noqa: E731
    assert ids(after) == {(ns, i) for ns, i in ids(before) if i != marker_id(2, 0)} and len(ids(after)) == 3 * len(kept)
    assert after.markers[0].action == typestore().types["visualization_msgs/msg/Marker"].DELETEALL


def test_export_writes_an_mcap_rosbag2_both_readers_open(tmp_path):
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import QosDurability

    out = inspector_folder(tmp_path / "out")
    bag = tmp_path / "plan_bag"
    result = CliRunner(env={"COLUMNS": "2000"}).invoke(app, ["export", "--from", str(out), "--ros2-bag", str(bag)])
    assert result.exit_code == 0, result.output
    [mcap_file] = bag.glob("*.mcap")
    assert (bag / "metadata.yaml").is_file() and str(mcap_file) in result.output

    # rosbags: the plan topics and the tiled map's with their types, one message each, latched QoS offered.
    created = json.loads((out / "bundle.json").read_text())["created_ns"]
    bundle = json.loads((out / "bundle.json").read_text())
    map_topics = {"/inspector_1/map_tiles_index": DIAGNOSTIC_STATUS, "/inspector_1/map_overview": POINT_CLOUD2}
    map_topics |= {f"/inspector_1/map_tiles/{tile_token(t['tile_key'])}": POINT_CLOUD2 for t in bundle["tiles"]}
    decoded = {}
    with AnyReader([bag]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TYPES | map_topics
        for c in reader.connections:
            assert c.msgcount == 1
            [qos] = c.ext.offered_qos_profiles
            assert (qos.durability, qos.depth) == (QosDurability.TRANSIENT_LOCAL, 1)
        for connection, stamp, raw in reader.messages():
            assert stamp == created
            decoded[connection.topic] = reader.deserialize(raw, connection.msgtype)
    check_against_folder(decoded, out)

    # The mcap package: ROS 2 channels (cdr, ros2msg schemas named by type), the same bytes.
    with mcap_file.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(TYPES) + len(map_topics)
        seen = {}
        for schema, channel, message in reader.iter_messages():
            assert (channel.message_encoding, schema.encoding) == ("cdr", "ros2msg")
            assert schema.name == (TYPES | map_topics)[channel.topic] and message.log_time == created
            seen[channel.topic] = decode(message.data, schema.name)
    assert set(seen) == set(TYPES) | set(map_topics)
    check_against_folder(seen, out)

    again = CliRunner(env={"COLUMNS": "2000"}).invoke(app, ["export", "--from", str(out), "--ros2-bag", str(bag)])
    assert again.exit_code != 0 and "exists already" in plain(again.output)
    empty = tmp_path / "empty"
    empty.mkdir()
    missing = CliRunner(env={"COLUMNS": "2000"}).invoke(
        app, ["export", "--from", str(empty), "--ros2-bag", str(tmp_path / "b2")]
    )
    assert missing.exit_code != 0 and "plan.json does not exist" in plain(missing.output)


def test_export_follows_the_folders_settings(tmp_path):
    """The folder's config.yaml names the topics and frame; --set overrides them."""
    from rosbags.highlevel import AnyReader

    out = inspector_folder(
        tmp_path / "out", InspectorConfig(ros2=Ros2OutputConfig(namespace="insp_a", frame_id="mine"))
    )
    bag = tmp_path / "bag"
    result = CliRunner(env={"COLUMNS": "2000"}).invoke(
        app,
        [
            *("export", "--from", str(out), "--ros2-bag", str(bag)),
            *("--set", "inspector.ros2.map_topic=cloud", "--set", "inspector.ros2.whole_map=true"),
            *("--set", "inspector.ros2.overview=false"),
        ],
    )
    assert result.exit_code == 0, result.output
    with AnyReader([bag]) as reader:
        assert sorted(c.topic for c in reader.connections if "/map_tiles/" not in c.topic) == [
            "/insp_a/cloud",
            "/insp_a/deposit_markers",
            "/insp_a/map_tiles_index",
            "/insp_a/standoff_path",
            "/insp_a/standoff_poses",
        ]
        for connection, _, raw in reader.messages():
            message = reader.deserialize(raw, connection.msgtype)
            if connection.msgtype == DIAGNOSTIC_STATUS:
                continue  # no header
            headers = [m.header for m in message.markers] if connection.msgtype == MARKER_ARRAY else [message.header]
            assert {h.frame_id for h in headers} == {"mine"}
