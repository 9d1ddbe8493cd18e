"""Incremental publish (issue 12, part 3), counted in-process: the map node's `MapTiles` deltas
carry only the tiles a scan changed, and the handover node encodes exactly those and reuses the
chunk of every other tile. Drives the node cores (`MapCore.publish`, `HandoverCore.make_version`)
directly, each message through the codec as it would cross the wire (no zenoh), over a synthetic
mission of several minutes along a drift with stops, a revisit, a missed delta and restarts."""

from __future__ import annotations

import numpy as np
import pytest

from explorer.config import load_config
from explorer.handover.bundle import content_digest, store_map_tiles
from explorer.handover.chunk_store import ChunkStore
from explorer.locate.project import AUGMENTED_CLOUD_DTYPE
from explorer.nodes.handover_core import HandoverCore
from explorer.nodes.map_core import MapCore
from explorer.nodes.outputs import Ask
from explorer.pipeline import PerceivedScan
from schema import codec
from schema.messages import MapTiles, SceneGraph

RATE_HZ = 5  # scans per second (half a real LiDAR's, to keep the test short)
PUBLISH_EVERY = 25  # nodes.publish_every_frames: a version every 5 s of mission, as by default
SPEED_M_S = 0.5
RANGE_M = 4.0


class Wire:
    """What the map core put on one channel, encoded as its shell would."""

    def __init__(self):
        self.blobs: list[bytes] = []


def publish(mapper: MapCore, maps: Wire, graphs: Wire) -> None:
    for out in mapper.publish():
        blob = codec.encode(out.message, mission_id="m", sender="r", seq=out.seq, stamp_ns=1)
        (maps if out.channel == "map" else graphs).blobs.append(blob)


def drift_points() -> np.ndarray:
    """A straight drift along +x, 4 m wide, 3 m high: walls, floor and roof on a 0.1 m grid
    (world frame, metres, sorted by x), so a voxel once seen is seen again and a robot that stops
    adds nothing."""
    xs = np.arange(-4.0, 90.0, 0.25)
    ys = np.arange(-2.0, 2.0, 0.25)
    zs = np.arange(0.0, 3.0, 0.25)
    walls = [np.stack(np.meshgrid(xs, [y], zs, indexing="ij"), -1).reshape(-1, 3) for y in (-2.0, 2.0)]
    slabs = [np.stack(np.meshgrid(xs, ys, [z], indexing="ij"), -1).reshape(-1, 3) for z in (0.0, 3.0)]
    points = np.concatenate(walls + slabs) + 0.013  # off the voxel boundaries
    return points[np.argsort(points[:, 0], kind="stable")]


def trajectory(seconds: float = 240) -> np.ndarray:
    """Robot x per scan: drive, stop 20 s, drive on, turn back through what it mapped, drive on."""
    t = np.arange(int(max(seconds, 240) * RATE_HZ)) / RATE_HZ
    x = np.minimum(t, 40) * SPEED_M_S + np.clip(t - 60, 0, 60) * SPEED_M_S  # stop from 40 s to 60 s
    back = (t > 120) & (t <= 150)
    x[back] = x[t <= 120][-1] - (t[back] - 120) * SPEED_M_S  # 15 m back through mapped tiles
    after = t > 150
    x[after] = x[back][-1] + (t[after] - 150) * SPEED_M_S
    return x[: int(seconds * RATE_HZ)]


def scan_at(world: np.ndarray, x: float, index: int) -> PerceivedScan:
    near = world[np.searchsorted(world[:, 0], x - RANGE_M) : np.searchsorted(world[:, 0], x + RANGE_M)]
    cloud = np.zeros(len(near), AUGMENTED_CLOUD_DTYPE)
    cloud["x"], cloud["y"], cloud["z"] = near[:, 0] - x, near[:, 1], near[:, 2]
    T = np.eye(4)
    T[0, 3] = x
    return PerceivedScan(
        index, 1_000_000 + index * 100_000_000, T, cloud, np.zeros(len(near), bool), np.zeros((0, 2)), {}
    )


@pytest.fixture()
def config(tmp_path):
    return load_config(
        None,
        [
            f'nodes.state_dir="{tmp_path / "state"}"',
            f"nodes.publish_every_frames={PUBLISH_EVERY}",
            "model.ransac_backend=numpy",
        ],
    )


def with_state(config, path):
    return config.model_copy(update={"nodes": config.nodes.model_copy(update={"state_dir": path})})


def deliver(handover: HandoverCore, map_wire: Wire, graph_wire: Wire, start: int = 0) -> None:
    for blob in map_wire.blobs[start:]:
        handover.take_tiles(codec.decode_as(blob, MapTiles), codec.decode(blob).envelope.seq)
    for blob in graph_wire.blobs[start:]:
        deliver_graph(handover, blob)


def deliver_graph(handover: HandoverCore, blob: bytes) -> None:
    handover.take_graph(codec.decode_as(blob, SceneGraph), codec.decode(blob).envelope.seq)


def answer(mapper: MapCore, handover: HandoverCore, ask: Ask | None) -> None:
    """The map core answers the handover core's question for tiles, through the codec."""
    assert ask is not None and ask.channel == "map_tiles"
    blob = codec.encode(
        mapper.answer_tiles(ask.payload), mission_id="m", sender="r", seq=mapper.graph_version, stamp_ns=1
    )
    handover.take_tiles(codec.decode_as(blob, MapTiles), None)


def test_every_version_after_the_first_encodes_exactly_its_changed_tiles(config, tmp_path):
    """A 4-minute mission (1,200 scans, 48 versions): each delta carries exactly the tiles whose
    revision changed, the handover node encodes exactly those and reuses every other tile's
    chunk, and the bundle's tiles are byte for byte those of a whole-map encode."""
    world = drift_points()
    xs = trajectory(240)
    mapper = MapCore(config)
    handover = HandoverCore(config)
    maps, graphs = Wire(), Wire()
    previous: dict[str, int] = {}
    versions = encoded_total = 0
    for index, x in enumerate(xs):
        mapper.mapping.integrate(scan_at(world, float(x), index))
        if (index + 1) % PUBLISH_EVERY:
            continue
        publish(mapper, maps, graphs)
        message = codec.decode_as(maps.blobs[-1], MapTiles)
        manifest = {row.tile_key: row.revision for row in message.manifest}
        changed = {k for k, r in manifest.items() if previous.get(k) != r}
        assert {t.tile_key for t in message.tiles} == changed, (
            f"delta {len(maps.blobs)} sent other tiles than the changed ones"
        )
        assert message.snapshot == (len(maps.blobs) == 1)
        encoded, reused = handover.tiles.tiles_encoded, handover.tiles.tiles_reused
        deliver(handover, maps, graphs, start=len(maps.blobs) - 1)
        bundle, seq = handover.make_version()
        assert seq == mapper.graph_version and handover.wanted == []
        assert handover.tiles.tiles_encoded - encoded == len(changed), (
            f"version {seq}: encoded {handover.tiles.tiles_encoded - encoded} tiles, {len(changed)} changed"
        )
        assert handover.tiles.tiles_reused - reused == len(manifest) - len(changed)
        encoded_total += len(changed)
        versions += bundle is not None
        if len(maps.blobs) in (1, 12, 24, len(xs) // PUBLISH_EVERY):  # the bundle is the whole-map encode
            whole = store_map_tiles(
                mapper.mapping.world_map.points(), config.handover, ChunkStore(tmp_path / f"whole{len(maps.blobs)}")
            )
            assert [(t.tile_key, t.content_hash, t.n_points) for t in handover.latest.tiles] == [
                (t.tile_key, t.content_hash, t.n_points) for t in whole
            ]
        previous = manifest
    n_tiles = len(previous)
    n_publishes = len(xs) // PUBLISH_EVERY
    assert n_publishes == 48 and n_tiles >= 16
    # Stops and the drive back through mapped tiles published deltas with no tile at all.
    quiet = sum(1 for b in maps.blobs[1:] if not codec.decode_as(b, MapTiles).tiles)
    assert quiet >= 4
    assert encoded_total < n_publishes * n_tiles / 4, "a version should cost its changed tiles, not the map"
    assert handover.tiles.tiles_encoded == encoded_total and versions >= n_publishes - quiet


def _mission(config, world, xs, drop: set[int] = frozenset()):
    """Run the map node over `xs`, publishing every PUBLISH_EVERY scans; yields per publish."""
    mapper = MapCore(config)
    maps, graphs = Wire(), Wire()
    for index, x in enumerate(xs):
        mapper.mapping.integrate(scan_at(world, float(x), index))
        if (index + 1) % PUBLISH_EVERY == 0:
            publish(mapper, maps, graphs)
            yield mapper, maps, graphs


def test_a_missed_delta_is_asked_for_and_ends_with_the_undisturbed_bundle(config, tmp_path):
    world = drift_points()
    xs = trajectory(90)
    steady = HandoverCore(with_state(config, tmp_path / "steady"))
    lossy = HandoverCore(with_state(config, tmp_path / "lossy"))
    # The 3rd delta never reaches the lossy node: the scans' leading edge crossed from tile x=0
    # into x=1 then, so tile 0's last change is in it alone (checked below).
    dropped = 3
    asked: list[list[str]] = []
    sent = lambda blob: {t.tile_key for t in codec.decode_as(blob, MapTiles).tiles}  # noqa: E731
    for mapper, maps, graphs in _mission(config, world, xs):
        n = len(maps.blobs)
        deliver(steady, maps, graphs, start=n - 1)
        steady.make_version()
        if n == dropped:
            deliver_graph(lossy, graphs.blobs[-1])  # the graph came, its tiles did not
            assert codec.decode_as(maps.blobs[-1], MapTiles).tiles, (
                "the dropped delta must carry tiles for the test to mean anything"
            )
        else:
            deliver(lossy, maps, graphs, start=n - 1)
        bundle, seq = lossy.make_version()
        if n == dropped + 1:
            assert sent(maps.blobs[dropped - 1]) - sent(maps.blobs[dropped]), (
                "the dropped delta must hold a tile the next one does not"
            )
            assert bundle is None and seq == -1 and lossy.wanted, (
                "a manifest naming tiles at revisions not held must not make a version"
            )
            question = lossy.ask_for_wanted(now=0.0)
            assert question is not None and lossy.ask_for_wanted(now=0.5) is None  # asked once a second
            asked.append(question.payload.decode().split(","))
            answer(mapper, lossy, question)
            bundle, seq = lossy.make_version()
            assert bundle is not None and seq == mapper.graph_version and lossy.wanted == []
    assert len(asked) == 1 and set(asked[0]) == sent(maps.blobs[dropped - 1]) - sent(maps.blobs[dropped])
    final = lambda h: content_digest(h.latest.scene_graph, h.latest.polygons, h.latest.tiles)  # noqa: E731
    assert final(lossy) == final(steady)
    assert [t.content_hash for t in lossy.latest.tiles] == [t.content_hash for t in steady.latest.tiles]


def test_restarts_reuse_chunks_and_end_with_the_undisturbed_bundle(config, tmp_path):
    """A handover node restarted from its state dir, and a map node restarted from its
    checkpoint (whose first publish is a snapshot of a new epoch), cost hashes, not encodes, for
    the tiles that did not change; both end with the undisturbed bundle."""
    world = drift_points()
    xs = trajectory(90)
    steady = HandoverCore(with_state(config, tmp_path / "steady"))
    handover_cfg = with_state(config, tmp_path / "restarted")
    handover = HandoverCore(handover_cfg)
    for step in _mission(config, world, xs[:350]):
        mapper, maps, graphs = step  # the map node goes on after the loop
        n = len(maps.blobs)
        for node in (steady, handover):
            deliver(node, maps, graphs, start=n - 1)
            node.make_version()
    mapper.save()
    held = handover.latest
    # The handover node restarts while the map node publishes two more deltas it never sees.
    for index in range(350, 400):
        mapper.mapping.integrate(scan_at(world, float(xs[index]), index))
        if (index + 1) % PUBLISH_EVERY == 0:
            publish(mapper, maps, graphs)
            deliver(steady, maps, graphs, start=len(maps.blobs) - 1)
            steady.make_version()
    restarted = HandoverCore(handover_cfg)
    assert restarted.latest.bundle_version == held.bundle_version and len(restarted.tiles.tiles) == len(held.tiles)
    deliver(restarted, maps, graphs, start=len(maps.blobs) - 1)  # the cached latest delta
    assert restarted.make_version() == (None, -1)
    sent = lambda blob: {t.tile_key for t in codec.decode_as(blob, MapTiles).tiles}  # noqa: E731
    missed = sent(maps.blobs[-2]) - sent(maps.blobs[-1])
    assert missed and set(restarted.wanted) == missed, "only the tiles changed in the delta it missed are asked for"
    answer(mapper, restarted, restarted.ask_for_wanted(now=0.0))
    bundle, _ = restarted.make_version()
    assert bundle is not None and restarted.tiles.tiles_encoded == len(sent(maps.blobs[-1])) + len(missed)
    assert [t.content_hash for t in bundle.tiles] == [t.content_hash for t in steady.latest.tiles]
    # The map node restarts from its checkpoint (scan 350) and integrates scans 350.. again:
    # its first publish is a snapshot of a new epoch; only the tiles whose points differ from
    # the held ones (those changed after scan 350) are encoded for it.
    again = MapCore(config)
    assert again.mapping.frames_done == 350 and again.map_epoch != mapper.map_epoch
    changed_since_checkpoint = sent(maps.blobs[-2]) | sent(maps.blobs[-1])
    maps2, graphs2 = Wire(), Wire()
    for index in range(350, 450):
        again.mapping.integrate(scan_at(world, float(xs[index]), index))
        if (index + 1) % PUBLISH_EVERY == 0:
            publish(again, maps2, graphs2)
            encoded = restarted.tiles.tiles_encoded
            for node in (steady, restarted):
                deliver(node, maps2, graphs2, start=len(maps2.blobs) - 1)
                node.make_version()
            if len(maps2.blobs) == 1:
                snapshot = codec.decode_as(maps2.blobs[0], MapTiles)
                assert snapshot.snapshot and len(snapshot.tiles) == len(snapshot.manifest) > len(
                    changed_since_checkpoint
                )
                assert restarted.tiles.tiles_encoded - encoded <= len(
                    changed_since_checkpoint | sent(maps2.blobs[0]) - {t.tile_key for t in held.tiles}
                )
                assert restarted.tiles.tiles_encoded - encoded < len(snapshot.tiles)
    assert [t.content_hash for t in restarted.latest.tiles] == [t.content_hash for t in steady.latest.tiles]


def test_repair_re_encodes_a_lost_chunk_from_the_points_held(config):
    world = drift_points()
    handover = HandoverCore(config)
    for step in _mission(config, world, trajectory(40)):
        mapper, maps, graphs = step  # asked after the loop
        deliver(handover, maps, graphs, start=len(maps.blobs) - 1)
        handover.make_version()
    victim = handover.latest.tiles[0].content_hash
    handover.store.remove(victim)
    assert handover.repair_chunks() == 1 and handover.store.has(victim)
    # After a restart the points are not held: the tile is asked of the map node, then re-made.
    restarted = HandoverCore(config)
    restarted.store.remove(victim)
    assert restarted.repair_chunks() == 0 and restarted.wanted == [handover.latest.tiles[0].tile_key]
    answer(mapper, restarted, restarted.ask_for_wanted(now=0.0))
    restarted.make_version()
    assert restarted.store.has(victim) and restarted.stats.errors == {
        "chunk_lost": 1
    }  # counted when found, then re-made


def test_a_version_never_names_a_chunk_the_store_lost(config, tmp_path):
    """A tile whose chunk vanished is re-encoded from its held points before a version names it,
    or asked for when its points are not held (a restarted node)."""
    from explorer.handover.tile_table import TileTable
    from schema.messages import MapTileEntry

    store = ChunkStore(tmp_path / "chunks")
    table = TileTable(config.handover, store, tmp_path / "tiles.json")
    xyz = (np.random.default_rng(0).uniform(0.1, 9.9, (500, 3))).astype(np.float32)
    assert table.apply("0_0_0", 3, 7, xyz) and not table.apply(
        "0_0_0", 3, 7, xyz[::-1]
    )  # same set, other order: no encode
    manifest = [MapTileEntry(tile_key="0_0_0", revision=3, n_points=500)]
    ref = table.refs(manifest)[0]
    table.save()
    store.remove(ref.content_hash)
    assert table.stale(manifest, 7) == [] and store.has(ref.content_hash) and table.chunks_remade == 1
    restarted = TileTable(config.handover, store, tmp_path / "tiles.json")
    assert restarted.tiles["0_0_0"].ref == ref and restarted.tiles["0_0_0"].xyz is None
    assert restarted.stale(manifest, 7) == [] and restarted.stale(manifest, 8) == ["0_0_0"]  # another epoch: ask
    store.remove(ref.content_hash)
    assert restarted.stale(manifest, 7) == ["0_0_0"]
    assert restarted.apply("0_0_0", 3, 7, xyz) and restarted.refs(manifest)[0] == ref  # the same bytes again
