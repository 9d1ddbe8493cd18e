"""The node cores driven directly (issue 21): decoded messages and clock ticks in, typed outputs
(`Put`, `Ask`) and typed status out, no Zenoh. Bad input is counted under its reason, and
nothing good that came with it is lost. The shells' decode step is driven with real encoded
bytes (no session, no fake Zenoh objects)."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from explorer.channels import Keys  # the key table (generated from the channel rows)
from explorer.config import load_config
from explorer.locate.project import AUGMENTED_CLOUD_DTYPE
from explorer.nodes.handover import HandoverNode
from explorer.nodes.handover_core import HandoverCore
from explorer.nodes.map_core import MapCore
from explorer.nodes.mapper import MapNode
from explorer.nodes.outputs import Ask, Put
from explorer.nodes.perceive_core import PerceiveCore, scan_messages
from explorer.pipeline import PerceivedScan
from explorer.status import COUNTERS, HandoverStatus, MapStatus, NodeStats, PerceiveStatus, ProcessStatus
from schema import codec
from schema.messages import AugmentedCloud, MapTiles, Odometry, SceneGraph

ROOT = Path(__file__).resolve().parents[1]
PROMPTS = list(load_config(None, []).see.prompts)


@pytest.fixture()
def config(tmp_path):
    return load_config(
        None,
        [
            f'nodes.state_dir="{tmp_path / "state"}"',
            "nodes.publish_every_frames=3",
            "track.checkpoint_every_frames=2",
            "model.ransac_backend=numpy",
        ],
    )


def scan(index: int, x: float = 0.0) -> PerceivedScan:
    """A scan of a 30 m side wall 2 m to the left (LiDAR frame, metres; several map tiles), the
    robot at (x, 0, 0)."""
    x_wall, z = np.meshgrid(np.arange(-15.0, 15.0, 0.1), np.arange(0.0, 3.0, 0.1))
    cloud = np.zeros(z.size, AUGMENTED_CLOUD_DTYPE)
    cloud["x"], cloud["y"], cloud["z"] = x_wall.ravel() + 0.013, 2.013, z.ravel() + 0.013
    T = np.eye(4)
    T[0, 3] = x
    return PerceivedScan(index, 1_000_000 + index * 100_000_000, T, cloud, np.zeros(z.size, bool), np.zeros((0, 2)), {})


def pair(index: int, x: float = 0.0) -> tuple[AugmentedCloud, Odometry]:
    return scan_messages(scan(index, x), PROMPTS, "constant")


def feed(core: MapCore, seq: int, cloud, odom, now: float = 0.0) -> list:
    return core.take(seq, odom, now=now) + core.take(seq, cloud, now=now, sent_ns=1)


def stopped(config) -> MapCore:
    return MapCore(config, clock=lambda: 0.0)  # nothing published for being idle


# --- the map core --------------------------------------------------------------------------------


def test_map_core_latency_split_by_labelled_keyframes_and_geometry_only_scans(config):
    """bench/live.py grades the two kinds against their own budgets: a cloud with points in the
    image is a labelled keyframe, one without is geometry only."""
    core = stopped(config)
    for i in range(4):
        cloud, odom = pair(i, x=0.2 * i)
        if i % 2:
            cloud = cloud.model_copy(update={"in_image": np.ones(len(cloud.in_image), bool)})
        feed(core, i, cloud, odom)
    status = core.status()
    assert status.latency["n"] == 4
    assert status.latency_labelled["n"] == 2 and status.latency_geometry["n"] == 2


def test_map_core_publishes_the_map_and_graph_every_n_scans_with_one_seq(config):
    core = stopped(config)
    assert core.start() == []  # nothing held: nothing to re-announce
    outputs = [out for i in range(3) for out in feed(core, i, *pair(i, x=0.2 * i))]
    assert [(o.channel, o.seq) for o in outputs] == [("map", 1), ("scene_graph", 1)]
    tiles, graph = (o.message for o in outputs)
    assert isinstance(tiles, MapTiles) and tiles.snapshot and tiles.frames == 3
    assert {t.tile_key for t in tiles.tiles} == {row.tile_key for row in tiles.manifest}
    assert isinstance(graph, SceneGraph)
    status = core.status(inbox=4)
    assert isinstance(status, MapStatus) and status.node == "map" and status.robot == config.robot_id
    assert (status.frames, status.graph_version, status.published_at_frame, status.inbox) == (3, 1, 3, 4)
    assert status.all_published() and status.checkpoint_saves == 1 and status.errors == {}
    assert status.latency["n"] == 3 and status.map_points > 0 and status.map_tiles == len(tiles.manifest)
    # The next delta carries only changed tiles: the same wall again changes none.
    outputs = [out for i in range(3, 6) for out in feed(core, i, *pair(i, x=0.4))]
    assert [(o.channel, o.seq) for o in outputs] == [("map", 2), ("scene_graph", 2)]
    assert not outputs[0].message.snapshot and outputs[0].message.tiles == []
    # A restarted core re-announces what it holds from its checkpoint, under a new version.
    again = stopped(config)
    assert again.mapping.frames_done == 6 and [(o.channel, o.seq) for o in again.start()] == [
        ("map", 3),
        ("scene_graph", 3),
    ]


def test_map_core_idle_flush_on_its_clock(config):
    clock = [0.0]
    core = MapCore(config, clock=lambda: clock[0])
    assert feed(core, 0, *pair(0)) == []
    assert core.tick() == []  # not idle long enough
    clock[0] = config.nodes.idle_flush_s + 0.1
    assert [o.channel for o in core.tick()] == ["map", "scene_graph"]
    assert core.tick() == []  # published: nothing changed since


def test_map_core_counts_bad_input_and_loses_nothing_good(config):
    core = stopped(config)
    feed(core, 0, *pair(0))
    cloud, odom = pair(1, x=0.1)
    bad = cloud.model_copy(update={"prompts": ["gold"]})  # labels that would mean another mineral
    feed(core, 1, bad, odom)
    core.take(2, _graph(), now=0.0)  # not a scan at all
    feed(core, 3, *pair(0))  # a repeat of scan 0 (same stamp): stale, never integrated twice
    feed(core, 4, *pair(4, x=0.4))
    status = core.status()
    assert status.errors == {"PipelineError": 1, "unexpected_message": 1, "stale_scan": 1}
    # seq 1 refused and 3 a repeat: dealt with, so no gap; seq 2 was no scan (not counted lost)
    assert status.frames == 2 and status.last_seq == 4 and status.scans_lost == 0
    assert status.pending == 0


def _graph() -> SceneGraph:
    from schema.messages import MineNode

    return SceneGraph(mine=MineNode(mine_id="m", bbox_min=[0, 0, 0], bbox_max=[1, 1, 1]))


def test_map_core_asks_perceives_archive_for_a_gap_then_goes_on(config):
    core = stopped(config)
    feed(core, 0, *pair(0))
    asks = feed(core, 3, *pair(3, x=0.3), now=1.0)
    assert asks == [Ask("scan_archive", {"seq": 1}), Ask("scan_archive", {"seq": 2})]
    assert core.tick(now=1.5) == [] and core.status().pending == 1  # asked once a second, still waiting
    feed(core, 1, *pair(1, x=0.1), now=1.6)  # the archive's answer for 1; 2 never comes
    assert core.status().frames == 2
    core.tick(now=1.6 + config.nodes.gap_wait_s)
    status = core.status()
    assert status.frames == 3 and status.scans_lost == 1 and status.last_seq == 3 and status.pending == 0


def test_map_shell_counts_what_does_not_decode_and_queues_the_rest(config):
    node = MapNode(config)  # no session: its decode step only
    key = Keys(config.mission_id).cloud(config.robot_id)
    cloud, odom = pair(0)
    node.on_cloud(key, b"\x93not msgpack")
    node.on_cloud(key, codec.encode(odom, mission_id=config.mission_id, sender=config.robot_id, seq=0, stamp_ns=1))
    node.on_cloud(key, codec.encode(cloud, mission_id=config.mission_id, sender="explorer-9", seq=0, stamp_ns=1))
    node.on_cloud(key, codec.encode(cloud, mission_id=config.mission_id, sender=config.robot_id, seq=0, stamp_ns=7))
    assert node.inbox.qsize() == 1 and sum(node.stats.errors.values()) == 3
    seq, message, sent_ns = node.inbox.get_nowait()
    assert (seq, sent_ns) == (0, 7) and isinstance(message, AugmentedCloud)


# --- the handover core ---------------------------------------------------------------------------


def through_codec(out: Put):
    blob = codec.encode(out.message, mission_id="m", sender="r", seq=out.seq, stamp_ns=1)
    decoded = codec.decode(blob)
    return decoded.message, decoded.envelope.seq


def test_handover_core_makes_a_version_from_a_map_and_graph_of_one_seq(config):
    mapper, core = stopped(config), HandoverCore(config)
    outputs = [out for i in range(3) for out in feed(mapper, i, *pair(i, x=0.2 * i))]
    tiles, graph = (through_codec(o) for o in outputs)
    core.take_graph(*graph)
    assert core.next_version() is None  # its tiles are still to come
    core.take_tiles(*tiles)
    bundle = core.next_version()
    assert bundle is not None and bundle.bundle_version == 1 and len(bundle.tiles) == len(tiles[0].manifest)
    assert core.next_version() is None  # nothing changed
    status = core.status(acked={"inspector-1": 1})
    assert isinstance(status, HandoverStatus) and status.robot == config.robot_id
    assert (status.bundle_version, status.graph_seq, status.tiles_wanted) == (1, 1, 0)
    assert status.tiles_encoded == len(bundle.tiles) and status.chunks == len(bundle.tiles)
    assert status.acked == {"inspector-1": 1} and status.bundle_for(mapper.status())


def test_handover_core_asks_for_tiles_it_lacks_and_the_answer_completes_the_version(config, tmp_path):
    mapper, core = stopped(config), HandoverCore(config)
    outputs = [out for i in range(3) for out in feed(mapper, i, *pair(i, x=0.2 * i))]
    (tiles, seq), graph = (through_codec(o) for o in outputs)
    core.take_tiles(tiles.model_copy(update={"tiles": tiles.tiles[1:]}), seq)  # one tile lost on the way
    core.take_graph(*graph)
    assert core.next_version() is None and core.wanted == [tiles.tiles[0].tile_key]
    ask = core.ask_for_wanted(now=0.0)
    assert ask == Ask("map_tiles", payload=tiles.tiles[0].tile_key.encode()) and core.ask_for_wanted(now=0.5) is None
    core.take_tiles(mapper.answer_tiles(ask.payload), None)
    bundle = core.next_version()
    assert bundle is not None and len(bundle.tiles) == len(tiles.manifest) and core.wanted == []


def test_handover_core_counts_a_version_it_cannot_make(config):
    core = HandoverCore(config)
    tiles = MapTiles(stamp_ns=1, voxel_m=0.05, tile_size_m=10.0, frames=1, snapshot=True, manifest=[], tiles=[])
    core.take_tiles(tiles, 1)
    core.take_graph(_graph(), 1)
    core.tiles = None  # a broken table: make_version raises
    assert core.next_version() is None and core.stats.errors == {"AttributeError": 1}


def test_handover_shell_counts_what_does_not_decode_or_claims_another_robot(config):
    node = HandoverNode(config)  # no session: its decode step only
    keys = Keys(config.mission_id)
    graph = codec.encode(_graph(), mission_id=config.mission_id, sender=config.robot_id, seq=1, stamp_ns=1)
    node.on_map(keys.map(config.robot_id), graph)  # a graph on the map key
    node.on_graph(keys.scene_graph(config.robot_id), b"garbage")
    node.on_graph(keys.scene_graph(config.robot_id), graph.replace(config.robot_id.encode(), b"explorer-9"))
    assert sum(node.stats.errors.values()) == 3 and node.core._graph is None and node.core._manifest is None
    node.on_graph(keys.scene_graph(config.robot_id), graph)
    assert node.core._graph is not None and node.stats.received == 1


# --- the perceive core ---------------------------------------------------------------------------


def test_perceive_core_numbers_what_it_sends_and_counts_it():
    core = PerceiveCore(online=True, prompts=PROMPTS, segmenter="constant")
    first = core.scan_out(scan(0), segmented=True)
    assert [(o.channel, o.seq, type(o.message)) for o in first] == [("odom", 0, Odometry), ("cloud", 0, AugmentedCloud)]
    assert first[1].message.prompts == PROMPTS and first[1].message.segmenter == "constant"
    second = core.scan_out(scan(5), segmented=False)
    assert [o.seq for o in second] == [1, 1] and (core.last_sent, core.last_stamp) == (1, scan(5).stamp_ns)
    core.sent(0.25)
    core.counts["segmenter_busy"] += 1
    core.stats.count_error("frames_overflow")
    status = core.status(buffered=2, waiting=1)
    assert isinstance(status, PerceiveStatus) and status.policy == "live"
    assert (status.segmented, status.geometry_only, status.buffered, status.waiting) == (1, 1, 2, 1)
    assert status.not_segmented["segmenter_busy"] == 1 and status.dropped == {"overflow": 1}
    assert status.latency_to_put["n"] == 1


# --- typed status and the cores' imports ---------------------------------------------------------


def test_node_stats_counts_exactly_the_process_status_fields():
    stats = NodeStats("map")
    stats.count_in(10, lag_s=0.5)
    stats.count_out(7)
    stats.count_error("x")
    assert set(COUNTERS) == set(ProcessStatus.model_fields) - {"node", "robot"}
    assert stats.as_dict() == {
        "node": "map",
        "received": 1,
        "sent": 1,
        "bytes_in": 10,
        "bytes_out": 7,
        "errors": {"x": 1},
        "max_lag_s": 0.5,
    }
    assert stats.received == 1 and stats.errors == {"x": 1}
    typed = stats.status(robot="explorer-1")
    assert isinstance(typed, ProcessStatus) and typed.robot == "explorer-1" and typed.bytes_out == 7
    with pytest.raises(AttributeError):
        stats.no_such_counter  # noqa: B018


@pytest.mark.parametrize("core", ["map_core", "handover_core", "perceive_core", "outputs"])
def test_the_cores_import_no_zenoh_and_no_transport(core):
    tree = ast.parse((ROOT / "explorer" / "nodes" / f"{core}.py").read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    forbidden = (
        "zenoh",
        "explorer.transport",
        "explorer.channels",
        "explorer.handover.service",
        "explorer.nodes.common",
    )
    assert [n for n in names if any(n == f or n.startswith(f + ".") for f in forbidden)] == []
