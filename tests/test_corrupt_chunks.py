"""Corrupt chunks on both sides of the link. On the wire: a chunk reply whose bytes were altered
(hash mismatch inside MapChunk) or that carries another tile's chunk is discarded, counted, and
fetched again; the Inspector ends with exactly the Explorer's chunks. On the Explorer's disk: a
chunk file that rots is removed on read and the handover node re-creates it from its map, with
the same hash."""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np
from handover_roles import MISSION, make_bundle
from ports import free_port

from explorer.channels import Keys
from explorer.config import load_config
from explorer.handover.chunk_store import ChunkCorruptError, ChunkStore
from explorer.handover.tiles import key_to_str, split_tiles
from explorer.nodes.handover_core import HandoverCore
from explorer.transport import open_session
from inspector_stub.receiver import InspectorReceiver
from schema import codec
from schema.messages import MapChunk, MapTileEntry, MapTilePoints, MapTiles, MineNode, SceneGraph


def test_altered_and_foreign_chunk_replies_are_discarded_and_fetched_again(tmp_path):
    import zenoh.ext as ze

    keys = Keys(MISSION)
    explorer_store = ChunkStore(tmp_path / "explorer")
    bundle = make_bundle(explorer_store, 1, 4, seed=3)
    hashes = [t.content_hash for t in bundle.tiles]
    asked: Counter[str] = Counter()

    def serve(query) -> None:
        requested = h = str(query.key_expr).rsplit("/", 1)[-1]
        asked[requested] += 1
        attempt = asked[requested]
        if attempt == 2:  # second try: a valid chunk, but of another tile
            h = hashes[(hashes.index(h) + 1) % len(hashes)]
        data = explorer_store.get(h)
        blob = codec.encode(
            MapChunk(content_hash=h, data=data), mission_id=MISSION, sender=bundle.explorer_id, seq=0, stamp_ns=0
        )
        if attempt == 1:  # first try: one bit flipped in the chunk's bytes on the way
            i = blob.index(data[100:132]) + 7
            blob = blob[:i] + bytes([blob[i] ^ 0x10]) + blob[i + 1 :]
        query.reply(keys.chunk(bundle.explorer_id, requested), blob)

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    completed: list[int] = []
    stop = threading.Event()
    with open_session(listen=[endpoint]) as explorer, open_session(connect=[endpoint]) as inspector:
        publisher = ze.declare_advanced_publisher(
            explorer, keys.bundle(bundle.explorer_id), cache=ze.CacheConfig(max_samples=1), publisher_detection=True
        )
        queryable = explorer.declare_queryable(keys.chunk(bundle.explorer_id), serve, complete=True)
        publisher.put(
            codec.encode(bundle, mission_id=MISSION, sender=bundle.explorer_id, seq=1, stamp_ns=time.time_ns())
        )
        inspector_store = ChunkStore(tmp_path / "inspector")

        def on_complete(b) -> None:
            completed.append(b.bundle_version)
            stop.set()

        receiver = InspectorReceiver(inspector, keys, inspector_store, "inspector-1", on_complete, fetch_timeout_s=2.0)
        thread = threading.Thread(target=receiver.run, args=(stop,), kwargs={"retry_s": 0.05})
        thread.start()
        thread.join(timeout=60)
        stop.set()
        thread.join()
        receiver.close()
        queryable.undeclare()
        publisher.undeclare()
    assert completed == [1]
    # Each tile: one altered reply (the MapChunk decoder's hash check), one foreign chunk (the
    # receiver's check against the requested hash), then the right one.
    assert receiver.stats.errors == {"MalformedMessageError": 4, "chunk_hash_mismatch": 4}, receiver.stats.errors
    assert receiver.fetched == 4 and all(asked[h] >= 3 for h in hashes)
    assert inspector_store.list() == explorer_store.list()
    for h in hashes:
        assert inspector_store.get(h) == explorer_store.get(h)


def test_handover_node_recreates_a_chunk_that_rotted_on_its_disk(tmp_path):
    config = load_config(None, [f"nodes.state_dir={str(tmp_path)!r}".replace("'", '"')])
    node = HandoverCore(config)
    rng = np.random.default_rng(0)
    xyz = (rng.uniform([0, 0, 0], [25, 4, 3], (20_000, 3))).astype(np.float32)
    graph = SceneGraph(mine=MineNode(mine_id="m", bbox_min=[0, 0, 0], bbox_max=[25, 4, 3]))
    tiles = {key: xyz[idx] for key, idx in split_tiles(xyz, config.handover.tile_size_m).items()}
    message = MapTiles(
        stamp_ns=1,
        voxel_m=0.05,
        tile_size_m=config.handover.tile_size_m,
        frames=1,
        snapshot=True,
        manifest=[MapTileEntry(tile_key=key_to_str(k), revision=1, n_points=len(p)) for k, p in tiles.items()],
        tiles=[MapTilePoints(tile_key=key_to_str(k), revision=1, xyz=p) for k, p in tiles.items()],
    )
    node.take_tiles(message, 1)
    node.take_graph(graph, 1)
    bundle, seq = node.make_version()
    node.graph_seq = seq
    victim = bundle.tiles[1].content_hash
    path = node.store.path(victim)
    rotten = bytearray(path.read_bytes())
    rotten[50] ^= 0xFF
    path.write_bytes(bytes(rotten))
    try:
        node.store.get(victim)
        raise AssertionError("a rotten chunk was served")
    except ChunkCorruptError:
        pass
    assert not node.store.has(victim)
    assert node.repair_chunks() == 1
    assert node.store.get(victim) and node.stats.errors == {"chunk_repaired": 1}
    # Without the points it came from (nor a map node to ask), the loss is counted once, not on every check.
    node.store.remove(victim)
    for held in node.tiles.tiles.values():
        held.xyz = None
    assert node.repair_chunks() == 0 and node.repair_chunks() == 0
    assert node.stats.errors == {"chunk_repaired": 1, "chunk_lost": 1}
