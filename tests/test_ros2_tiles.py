"""The Inspector's tiled ROS 2 map (issue 26; inspector_stub/ros2_out.py `TiledMapOutput`,
ros2_io.py `Ros2Publisher.publish_map`): one latched PointCloud2 topic per handover tile, put
only when the tile's content hash changed. Counted, not timed: the map bytes of a version are
those of its changed tiles (plus the index and the bounded overview), a version with no changed
tile puts none, a subscriber that joins after the last version (another Zenoh session) ends
with every tile and together they are OUT/map.pcd, and the exported bag holds each tile once."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from ports import free_port
from waits import wait_matched

from explorer.config import HandoverConfig, InspectorConfig, Ros2OutputConfig
from explorer.handover.bundle import make_bundle, store_map_tiles
from explorer.handover.chunk_store import ChunkStore
from explorer.transport import connect_retry, open_session
from inspector_stub.map_tiles import decode_map_tiles, join_tiles
from inspector_stub.node import plan_bundle, write_inspector_config, write_plan
from inspector_stub.ros2_out import (
    DIAGNOSTIC_STATUS,
    POINT_CLOUD2,
    TileCloud,
    TiledMapOutput,
    overview_points,
    point_cloud,
    tile_key_of_token,
    tile_token,
    typestore,
    voxel_centres,
)
from schema.generate import golden_messages
from schema.messages import HandoverBundle

MISSION = "ros2-tiles"
NS = "inspector_1"  # the default namespace of inspector-1
TILES = f"{NS}/map_tiles"


def bundle_of(points: np.ndarray, store: ChunkStore, version: int) -> HandoverBundle:
    """A bundle with the real map codec's tiles of `points` (10 m tiles) and the golden polygons."""
    graph = golden_messages()["scene_graph"]
    polygons = [p for d in graph.deposits for p in d.polygons]
    tiles = store_map_tiles(points, HandoverConfig(), store)
    return make_bundle(
        version, MISSION, "explorer-1", 1_765_000_000_000_000_000 + version, graph, polygons, tiles, HandoverConfig()
    )


def mission_maps(seed: int = 4) -> list[np.ndarray]:
    """Five versions of a growing map (x along a 40 m drift, y in [-9, 9], z in [0, 4]):
    v1 the first 15 m; v2 the same (nothing changed); v3 a little more wall in one tile;
    v4 10 m further; v5 the same as v4."""
    rng = np.random.default_rng(seed)
    first = rng.uniform([0, -9, 0], [15, 9, 4], size=(6000, 3))
    more_wall = rng.uniform([12, -9, 0], [14, -8, 4], size=(300, 3))  # within tile 1_-1_0
    further = rng.uniform([15, -9, 0], [25, 9, 4], size=(4000, 3))
    v3 = np.vstack([first, more_wall])
    v4 = np.vstack([v3, further])
    return [first, first, v3, v4, v4]


def versions(store: ChunkStore) -> list[tuple[HandoverBundle, list[TileCloud]]]:
    out = []
    for v, points in enumerate(mission_maps(), start=1):
        bundle = bundle_of(points, store, v)
        out.append((bundle, decode_map_tiles(bundle, store)))
    return out


def cloud_bytes(tile: TileCloud) -> int:
    return len(bytes(typestore().serialize_cdr(point_cloud(tile.points, "map", 0), POINT_CLOUD2)))


def test_tile_topics_are_ros_names_and_round_trip():
    assert [tile_token(k) for k in ("0_0_0", "-3_4_0", "12_-1_-20")] == ["t_0_0_0", "t_m3_4_0", "t_12_m1_m20"]
    for key in ("0_0_0", "-3_4_0", "12_-1_-20"):
        assert tile_key_of_token(tile_token(key)) == key
    for bad in ("0_0", "a_b_c", "1_2_3/x", ""):
        with pytest.raises(ValueError, match="tile key"):
            tile_token(bad)
    with pytest.raises(ValueError, match="token"):
        tile_key_of_token("0_0_0")


def test_only_changed_tiles_are_put_in_proportion_to_their_size(tmp_path):
    """Per version: exactly the tiles whose hash changed, each once; their cloud bytes are the
    map bytes apart from the index and the overview (each bounded); nothing at all when no tile
    changed; a tile the version no longer names gets an empty cloud."""
    config = Ros2OutputConfig()
    output = TiledMapOutput(config)
    seen: dict[str, str] = {}
    per_version = []
    all_versions = versions(ChunkStore(tmp_path / "chunks"))
    for bundle, tiles in all_versions:
        messages = output.messages("inspector-1", tiles, bundle.created_ns, bundle.bundle_version)
        output.commit()
        changed = [t for t in tiles if seen.get(t.tile_key) != t.content_hash]
        seen.update({t.tile_key: t.content_hash for t in tiles})
        tile_messages = [m for m in messages if m.key.startswith(TILES + "/")]
        assert sorted(m.key for m in tile_messages) == sorted(f"{TILES}/{tile_token(t.tile_key)}" for t in changed)
        tile_bytes = sum(len(m.cdr()) for m in tile_messages)
        assert tile_bytes == sum(cloud_bytes(t) for t in changed)
        others = [m for m in messages if m not in tile_messages]
        if changed:
            assert sorted(m.key for m in others) == [f"{NS}/map_overview", f"{NS}/map_tiles_index"]
            overview = next(m for m in others if m.key.endswith("map_overview")).message
            assert overview.width <= config.overview_max_points
        else:
            assert messages == []
        per_version.append((len(changed), tile_bytes, sum(len(m.cdr()) for m in messages)))
    # v1 every tile, v2 none, v3 the one tile that got more wall, v4 the new and extended tiles
    # (not the two the drive did not reach), v5 none.
    counts = [c for c, _, _ in per_version]
    assert counts[0] == 4 and counts[1] == 0 and counts[2] == 1 and 0 < counts[3] < len(all_versions[3][1])
    assert counts[4] == 0
    assert per_version[1][2] == 0 and per_version[4][2] == 0

    # A tile the next version drops: an empty cloud on its topic, so a latched viewer clears it.
    bundle, tiles = versions(ChunkStore(tmp_path / "chunks"))[3]
    messages = output.messages("inspector-1", tiles[1:], bundle.created_ns, 6)
    [emptied] = [m for m in messages if m.key.startswith(TILES + "/")]
    assert emptied.key == f"{TILES}/{tile_token(tiles[0].tile_key)}" and emptied.message.width == 0
    # Not committed (the put failed): the next call returns it again.
    assert [m.key for m in output.messages("inspector-1", tiles[1:], 0, 6)] == [m.key for m in messages]


def test_the_index_names_every_tile_topic_and_hash(tmp_path):
    bundle, tiles = versions(ChunkStore(tmp_path / "chunks"))[3]
    messages = TiledMapOutput(Ros2OutputConfig(overview=False)).messages("inspector-1", tiles, 0, 4)
    [index] = [m for m in messages if m.msgtype == DIAGNOSTIC_STATUS]
    assert index.topic == f"/{NS}/map_tiles_index"
    decoded = typestore().deserialize_cdr(index.cdr(), DIAGNOSTIC_STATUS)
    assert {kv.key: kv.value for kv in decoded.values} == {
        f"/{TILES}/{tile_token(t.tile_key)}": t.content_hash for t in tiles
    }
    assert decoded.message == f"bundle v4: {len(tiles)} tiles"
    assert not any(m.topic.endswith("map_overview") for m in messages)


def test_overview_is_bounded_and_covers_the_map():
    """Voxel centres at 0.2 m, coarsened by doubling until the tiles' counts fit the bound; every
    map point lies in a voxel of the overview; a voxel two tiles share counts once."""
    rng = np.random.default_rng(1)
    points = rng.uniform([0, 0, 0], [40, 10, 4], size=(50_000, 3)).astype(np.float32)
    centres = voxel_centres(points, 0.2)
    assert len(np.unique(np.floor(centres / 0.2), axis=0)) == len(centres)
    halves = [points[points[:, 0] < 20], points[points[:, 0] >= 20]]  # two tiles
    for limit in (10**6, 5_000, 100):
        overview = overview_points(
            lambda level: [voxel_centres(h, 0.2 * 2**level) for h in halves],
            0.2,
            limit,  # noqa: B023
        )
        assert 0 < len(overview) <= limit
        level = next(n for n in range(20) if sum(len(voxel_centres(h, 0.2 * 2**n)) for h in halves) <= limit)
        size = 0.2 * 2**level
        assert (level == 0) == (limit == 10**6)
        cells = {tuple(c) for c in np.floor(overview / size).astype(int)}
        assert {tuple(c) for c in np.floor(points / size).astype(int)} == cells  # every map point covered
    assert len(overview_points(lambda level: [centres, centres], 0.2, 10**9)) == len(centres)  # shared: once
    # more tiles than the bound, each one voxel: still bounded
    many = [np.array([[i * 10.0 + 5, 0.1, 0.1]], np.float32) for i in range(50)]
    assert len(overview_points(lambda level: many, 0.2, 20)) == 20


def test_the_cached_overview_is_the_one_from_scratch(tmp_path):
    """TiledMapOutput keeps each tile's voxels per hash and level: its overview of every
    version is what overview_points gives from all the tiles' points."""
    config = Ros2OutputConfig(overview_max_points=2_000)
    output = TiledMapOutput(config)
    for bundle, tiles in versions(ChunkStore(tmp_path / "chunks")):
        messages = output.messages("inspector-1", tiles, 0, bundle.bundle_version)
        output.commit()
        if not messages:
            continue
        [cloud] = [m.message for m in messages if m.topic.endswith("/map_overview")]
        got = np.frombuffer(cloud.data.tobytes(), "<f4").reshape(-1, 3)
        expected = overview_points(
            lambda level: [voxel_centres(t.points, 0.2 * 2**level) for t in tiles],  # noqa: B023
            0.2,
            2_000,
        )
        assert 0 < len(got) <= 2_000
        np.testing.assert_array_equal(got, expected)


def inspector_folder(out: Path, store_versions) -> Path:
    """`inspector listen`'s folder after the last version: plan, bundle, map.pcd, chunks."""
    config = InspectorConfig()
    bundle, tiles = store_versions[-1]
    write_inspector_config(out, config)
    write_plan(out, bundle, plan_bundle(bundle, "inspector-1", config), join_tiles(tiles))
    return out


def reassemble(clouds: dict[str, bytes], bundle: HandoverBundle) -> np.ndarray:
    """Tile clouds by tile topic key -> the map in bundle order (as OUT/map.pcd has it)."""
    parts = []
    for t in bundle.tiles:
        cloud = typestore().deserialize_cdr(clouds[f"{TILES}/{tile_token(t.tile_key)}"], POINT_CLOUD2)
        assert cloud.header.frame_id == "map"
        parts.append(np.frombuffer(cloud.data.tobytes(), "<f4").reshape(-1, 3))
    return np.concatenate(parts)


def test_a_late_subscriber_gets_every_tile_and_the_map_pcd(tmp_path):
    """Real Zenoh: the Inspector's publisher in its session (listening), a live subscriber in
    another counting what every version put, and after the last version a late advanced
    subscriber (history, detect_late_publishers: what zenoh-bridge-ros2dds declares for a
    TRANSIENT_LOCAL reader) on the tile topics' wildcard: one cloud per tile, the current
    ones, which together are OUT/map.pcd."""
    import zenoh.ext as ze

    from inspector_stub.ros2_io import Ros2Publisher, read_output_folder

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = Ros2OutputConfig(listen=[endpoint], connect=[])
    store_versions = versions(ChunkStore(tmp_path / "out" / "chunks"))
    out = inspector_folder(tmp_path / "out", store_versions)
    publisher = Ros2Publisher(config)
    live: list[tuple[str, int]] = []
    lock = threading.Lock()

    def on_live(sample) -> None:
        with lock:
            live.append((str(sample.key_expr), len(sample.payload.to_bytes())))

    client = connect_retry()
    try:
        with open_session(mode="client", connect=[endpoint], extra_json5=client) as watcher:
            sub = watcher.declare_subscriber(f"{NS}/**", on_live)
            probe = publisher.session.declare_publisher(f"{NS}/probe")  # sees the subscription once it arrived
            wait_matched([probe], 20, "the live subscription at the publisher's session")
            probe.undeclare()
            put_per_version = []
            for bundle, tiles in store_versions:
                put_per_version.append(
                    publisher.publish_map("inspector-1", tiles, bundle.created_ns, bundle.bundle_version)
                )
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and sum(n for _, n in live) < sum(put_per_version):
                time.sleep(0.1)
            sub.undeclare()
        stats = publisher.stats()
        assert sum(n for _, n in live) == sum(put_per_version) == stats["map_bytes_out"] == stats["bytes_out"]
        assert stats["topics"] == [f"/{NS}/map_overview", f"/{NS}/map_tiles_index"]
        assert stats["tile_topics"] == len(store_versions[-1][1])
        # every tile cloud put, per version: the changed tiles only (4, 0, 1, 4, 0 of 4, 4, 4, 6, 6)
        assert stats["tiles_published"] == 9
        assert put_per_version[1] == 0 and put_per_version[4] == 0 and put_per_version[2] < put_per_version[0]

        got: dict[str, list[bytes]] = {}
        bundle = store_versions[-1][0]
        every = threading.Event()

        def on_late(sample) -> None:
            with lock:
                got.setdefault(str(sample.key_expr), []).append(sample.payload.to_bytes())
                if len(got) == len(bundle.tiles):
                    every.set()

        with open_session(mode="client", connect=[endpoint], extra_json5=client) as late:
            late_sub = ze.declare_advanced_subscriber(
                # No max_samples: with a wildcard, zenoh-ext applies it to the whole history
                # query (max_samples=1 returned 1-4 of 6 tiles, tried here); each tile's cache
                # holds one sample anyway.
                late,
                f"{TILES}/*",
                on_late,
                history=ze.HistoryConfig(detect_late_publishers=True),
            )
            assert every.wait(20), f"the late joiner got {len(got)} of {len(bundle.tiles)} tiles"
            # a quiet second after the last tile: anything more would be a stale version (the
            # assertion below that each tile came once needs time for a second copy to show)
            time.sleep(1.0)
            late_sub.undeclare()
    finally:
        publisher.close()
    received = sum(len(p) for payloads in got.values() for p in payloads)
    print(json.dumps({"published_per_version": put_per_version, "late_joiner_bytes": received, "tiles": len(got)}))
    assert all(len(p) == 1 for p in got.values()) and len(got) == len(bundle.tiles)
    np.testing.assert_array_equal(reassemble({k: v[0] for k, v in got.items()}, bundle), read_output_folder(out)[2])
    # the late joiner got the current tiles only: the sum of their clouds
    assert received == sum(cloud_bytes(t) for t in store_versions[-1][1])


def test_export_writes_each_tile_once(tmp_path):
    """`inspector export`: one message per tile topic, the tiles together are OUT/map.pcd, and
    the bag's map bytes are at most the sum of the distinct tiles' cloud sizes (read back with
    rosbags); no whole-map cloud unless asked for."""
    from rosbags.highlevel import AnyReader
    from typer.testing import CliRunner

    from inspector_stub.cli import app
    from inspector_stub.ros2_io import read_output_folder

    store_versions = versions(ChunkStore(tmp_path / "out" / "chunks"))
    out = inspector_folder(tmp_path / "out", store_versions)
    bag = tmp_path / "bag"
    result = CliRunner(env={"COLUMNS": "2000"}).invoke(app, ["export", "--from", str(out), "--ros2-bag", str(bag)])
    assert result.exit_code == 0, result.output
    bundle, tiles = store_versions[-1]
    assert f"({len(tiles)} tiles)" in result.output
    clouds, counts = {}, {}
    with AnyReader([bag]) as reader:
        assert not any(c.topic.endswith("/map_cloud") for c in reader.connections)
        for connection, _, raw in reader.messages():
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
            if connection.topic.startswith(f"/{TILES}/"):
                clouds[connection.topic.lstrip("/")] = bytes(raw)
    assert set(counts.values()) == {1} and len(clouds) == len(tiles)
    np.testing.assert_array_equal(reassemble(clouds, bundle), read_output_folder(out)[2])
    assert sum(len(c) for c in clouds.values()) <= sum(
        cloud_bytes(t) for t in {t.content_hash: t for t in tiles}.values()
    )

    # a folder whose chunks are gone: a clear error, not a bag without its map
    for f in (out / "chunks").rglob("*"):
        if f.is_file():
            f.unlink()
    missing = CliRunner(env={"COLUMNS": "2000"}).invoke(
        app, ["export", "--from", str(out), "--ros2-bag", str(tmp_path / "b2")]
    )
    assert missing.exit_code != 0 and "lacks the chunks" in " ".join(missing.output.split())


def test_map_bytes_over_the_versions_stay_near_the_distinct_tile_versions(tmp_path):
    """The acceptance bar on this small mission: all map bytes put over the five versions are
    at most 1.3x the distinct tile versions received (12 B a decoded point). Without the
    overview: on a map this small (uniform random points, one per 0.2 m voxel) the overview is
    nearly the map itself; bench/ros2_map.py measures it on a 2.3 M-voxel drive, overview on."""
    output = TiledMapOutput(Ros2OutputConfig(overview=False))
    distinct: dict[tuple[str, str], int] = {}
    put = 0
    for bundle, tiles in versions(ChunkStore(tmp_path / "chunks")):
        put += sum(len(m.cdr()) for m in output.messages("inspector-1", tiles, 0, bundle.bundle_version))
        output.commit()
        distinct.update({(t.tile_key, t.content_hash): len(t.points) for t in tiles})
    received = 12 * sum(distinct.values())
    assert received < put <= 1.3 * received
