"""Garbage on the keys of running nodes (handover router, map node, Inspector: separate
processes, tests/mission.py): random bytes, truncated and foreign envelopes, a future major
version, the wrong message kind, well-formed scans with NaN points or impossible labels,
stamps going backwards, a NaN map, a foreign bundle. Every node stays up, counts each fault in
its stats (Keys.stats), and the map it checkpoints holds exactly the good scans."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mission import INSPECTOR, MISSION, ROBOT, Mission
from ports import free_port
from test_hostile_input import ConstantSegmenter, frame, wall
from waits import wait_matched

from explorer.config import load_config
from explorer.map_checkpoint import config_digest, load
from explorer.nodes.perceive_core import scan_messages
from explorer.pipeline import Mapping, Perception
from schema import codec
from schema.generate import golden_messages
from schema.messages import MapCloud, MapTileEntry, MapTilePoints, MapTiles

# Separate processes over Zenoh for a whole mission: minutes on 2 cores.
pytestmark = pytest.mark.slow

CONFIG = load_config(
    None,
    [
        "model.ransac_backend=numpy",
        "track.checkpoint_every_frames=5",
        "nodes.publish_every_frames=10",
        "nodes.idle_flush_s=1.5",
    ],
)


def _scan(stamp_ns: int, x: float):
    return Perception(CONFIG, ConstantSegmenter(1.0)).perceive(frame(stamp_ns=stamp_ns, points=wall(x=x)), 0)


def _encode(message, seq: int = 0, **envelope) -> bytes:
    blob = codec.encode(
        message, mission_id=MISSION, sender=ROBOT, seq=seq, stamp_ns=time.time_ns()
    )  # the garbage claims no other identity: that is tests/test_security.py
    if not envelope:
        return blob
    tree = codec.unpack_tree(blob)
    tree.update(envelope)
    return codec.pack_tree(tree)


def assert_garbage_counted(hurt: dict, handover: dict, inspector: dict) -> None:
    """Every piece of the test's garbage counted once, under its reason, by the node it reached."""
    assert hurt["errors"] == {
        "MalformedMessageError": 4,
        "WrongIdentifierError": 1,
        "UnsupportedVersionError": 2,
        "UnknownKindError": 1,
        "stale_scan": 1,
        "PipelineError": 2,
    }, hurt["errors"]
    assert handover["errors"] == {"MalformedMessageError": 3, "UnknownKindError": 3}, handover["errors"]
    assert inspector["errors"] == {"wrong_mission": 1, "MalformedMessageError": 1}, inspector["errors"]


def test_garbage_on_running_nodes_is_counted_and_the_map_stays_correct(tmp_path):
    mission = Mission(Path("."), tmp_path, f"tcp/127.0.0.1:{free_port()}")
    good = [_scan(1_000_000, 5.0), _scan(2_000_000, 6.0)]
    try:
        mission.start("handover")
        mission.start("inspector")
        mission.start("map")
        session = mission.session
        mission.wait_for(
            lambda: mission.stats("map") and mission.stats("inspector"), 60, "the map node and the Inspector"
        )
        block = zenoh.CongestionControl.BLOCK
        pubs = {
            name: session.declare_publisher(key, congestion_control=block)
            for name, key in (
                ("cloud", mission.keys.cloud(ROBOT)),
                ("odom", mission.keys.odometry(ROBOT)),
                ("map", mission.keys.map(ROBOT)),
                ("scene_graph", mission.keys.scene_graph(ROBOT)),
                ("bundle", mission.keys.bundle(ROBOT)),
                ("ack", mission.keys.ack(ROBOT, "intruder")),
            )
        }
        # The nodes' subscriptions have reached this session: what it puts now is routed to them.
        wait_matched(pubs.values(), 30, "the nodes' subscriptions to every key this test puts")

        def put_scan(scan, seq: int, **cloud_updates) -> None:
            cloud, odom = scan_messages(scan, list(CONFIG.see.prompts))
            pubs["odom"].put(_encode(odom, seq))
            pubs["cloud"].put(_encode(cloud.model_copy(update=cloud_updates), seq))

        put_scan(good[0], 0)
        first = mission.wait_for(
            lambda: (s := mission.stats("handover")) and s["bundle_version"] >= 1 and s,
            60,
            "bundle v1 from the first scan",
        )
        mapper = mission.stats("map")
        assert mapper["frames"] == 1

        cloud, odom = scan_messages(good[1], list(CONFIG.see.prompts))
        blob = _encode(cloud, 1)
        nan_xyz = cloud.xyz.copy()
        nan_xyz[::3] = np.nan
        garbage = {
            "cloud": [
                np.random.default_rng(0).bytes(300),
                blob[: len(blob) // 2],
                _encode(cloud, 1, identifier="ros2.pointcloud"),
                _encode(cloud, 1, schema_version="2.0.0"),
                _encode(odom, 1),
                b"",
            ],
            "odom": [b"\x93\x01\x02", _encode(odom, 1, schema_version="9.1.0")],
            # Random bytes, a map as a pre-1.3 sender put it, a tiled delta with NaN points.
            "map": [
                np.random.default_rng(1).bytes(64),
                _encode(
                    MapCloud(stamp_ns=1, voxel_m=0.05, frames=1, xyz=np.zeros((10, 3), np.float32)), first["graph_seq"]
                ),
                _encode(
                    MapTiles.model_construct(
                        stamp_ns=1,
                        frame_id="map",
                        voxel_m=0.05,
                        tile_size_m=10.0,
                        frames=1,
                        map_epoch=0,
                        snapshot=False,
                        manifest=[MapTileEntry(tile_key="0_0_0", revision=99, n_points=10)],
                        tiles=[
                            MapTilePoints.model_construct(
                                tile_key="0_0_0", revision=99, xyz=np.full((10, 3), np.nan, np.float32)
                            )
                        ],
                    ),
                    first["graph_seq"],
                ),
            ],
            "scene_graph": [_encode(odom)],
            "bundle": [
                _encode(golden_messages()["handover_bundle"]),
                b"\xc1",
            ],  # another mission's bundle; a reserved msgpack byte
            "ack": [_encode(odom), b"\x00" * 10],
        }
        for name, blobs in garbage.items():
            for b in blobs:
                pubs[name].put(b)
        put_scan(_scan(500_000, 9.0), 1)  # stamp going backwards
        put_scan(_scan(1_500_000, 7.0), 2, xyz=nan_xyz)  # schema-valid, NaN points
        put_scan(_scan(1_700_000, 8.0), 3, label=np.full(len(cloud.xyz), 42, np.int32))  # labels no prompt has
        counted = lambda node, n: (s := mission.stats(node)) and sum(s["errors"].values()) >= n and s  # noqa: E731
        hurt = mission.wait_for(lambda: counted("map", 11), 30, "the map node's error counts")
        handover = mission.wait_for(lambda: counted("handover", 6), 30, "the handover node's error counts")
        inspector = mission.wait_for(lambda: counted("inspector", 2), 30, "the Inspector's error counts")
        assert all(p.poll() is None for p in mission.procs.values()), "a node died of garbage"
        assert (
            hurt["frames"] == 1 and hurt["map_points"] == mapper["map_points"] and hurt["boxes"] == mapper["boxes"]
        ), hurt
        assert_garbage_counted(hurt, handover, inspector)
        assert handover["bundle_version"] == first["bundle_version"], "garbage made a bundle version"

        put_scan(good[1], 4)  # and the map goes on with the next good scan
        mission.wait_for(lambda: mission.stats("map")["frames"] == 2, 30, "the second good scan")
        later = mission.wait_for(
            lambda: (s := mission.stats("handover")) and s["acked"].get(INSPECTOR, 0) > first["bundle_version"] and s,
            60,
            "a new version from the good scan, acked",
        )
        assert later["bundle_version"] == first["bundle_version"] + 1
        # Nothing more came late: the good scan and the version it made went through every node
        # after the garbage (one session, one link), and the counts have not moved.
        assert_garbage_counted(mission.stats("map"), mission.stats("handover"), mission.stats("inspector"))
    finally:
        mission.stop_all()
    # What the map node checkpointed at its stop is exactly the two good scans.
    expected = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    for scan in good:
        expected.integrate(scan)
    restored = Mapping(CONFIG, CONFIG.nodes.map_voxel_m)
    meta = load(mission.state / "map" / "checkpoint", restored, config_digest(CONFIG))
    assert meta["last_seq"] == 4 and restored.frames_done == 2
    np.testing.assert_array_equal(restored.world_map.points(), expected.world_map.points())
    assert len(restored.deposit_map) == len(expected.deposit_map)
