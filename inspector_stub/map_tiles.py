"""The received map as tiles: each tile of a bundle decoded from the Inspector's chunk store.

Shared by the Inspector's plan (`node.py`: OUT/map.pcd) and its ROS 2 outputs and export
(`ros2_io.py`), which publish and write one cloud per tile.
"""

from __future__ import annotations

import numpy as np

from explorer.handover.chunk_store import ChunkStore
from explorer.handover.tiles import decode_tile, key_from_str
from inspector_stub.ros2_out import TileCloud
from schema.messages import HandoverBundle


def decode_map_tiles(bundle: HandoverBundle, store: ChunkStore) -> list[TileCloud]:
    """The bundle's tiles decoded, in bundle order: key, content hash and (N, 3) float32
    world-frame points of each (each hash re-checked on read)."""
    return [
        TileCloud(
            t.tile_key,
            t.content_hash,
            decode_tile(key_from_str(t.tile_key), store.get(t.content_hash), bundle.codec.tile_size_m)[0],
        )
        for t in bundle.tiles
    ]


def join_tiles(tiles: list[TileCloud]) -> np.ndarray:
    """(N, 3) float32 map: the tiles' points concatenated in order (what OUT/map.pcd holds)."""
    return np.concatenate([t.points for t in tiles]) if tiles else np.zeros((0, 3), np.float32)
