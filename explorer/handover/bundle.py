"""Building a handover bundle version: map tiles into the chunk store, tile refs + graph +
polygons into a `HandoverBundle`. Shared by `explorer run` (offline) and the handover node."""

from __future__ import annotations

import hashlib

import numpy as np

from explorer.config import HandoverConfig
from explorer.handover import map_codec
from explorer.handover.chunk_store import ChunkStore
from explorer.handover.tiles import encode_tiles, key_to_str, split_tiles
from schema.messages import (
    CodecParams,
    HandoverBundle,
    InspectionPolygon,
    InspectorAreas,
    MapTileRef,
    SceneGraph,
)

CODEC_NAME = "xmap"


def store_map_tiles(points: np.ndarray, config: HandoverConfig, store: ChunkStore) -> list[MapTileRef]:
    """Tile and encode a world-frame map (N, 3) metres, put each tile in the store (a tile
    already there costs nothing) and return the refs in ascending key order."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    counts = {key: len(idx) for key, idx in split_tiles(points, config.tile_size_m).items()}
    refs = []
    for key, blob in encode_tiles(points, config.tile_size_m, config.map_max_error_m).items():
        refs.append(
            MapTileRef(
                tile_key=key_to_str(key),
                content_hash=store.put(blob),
                codec=CODEC_NAME,
                n_points=counts[key],
                n_bytes=len(blob),
                max_error_m=config.map_max_error_m,
            )
        )
    return refs


def content_digest(scene_graph: SceneGraph, polygons: list[InspectionPolygon], tiles: list[MapTileRef]) -> str:
    """What a version says, without its number and stamp: equal digests = nothing new to send."""
    h = hashlib.sha256()
    h.update(scene_graph.model_dump_json().encode())
    for p in polygons:
        h.update(p.model_dump_json().encode())
    for t in tiles:
        h.update(f"{t.tile_key}:{t.content_hash}".encode())
    return h.hexdigest()


def make_bundle(
    version: int,
    mission_id: str,
    explorer_id: str,
    created_ns: int,
    scene_graph: SceneGraph,
    polygons: list[InspectionPolygon],
    tiles: list[MapTileRef],
    config: HandoverConfig,
    assignments: list[InspectorAreas] | None = None,
    run_epoch: str = "",
) -> HandoverBundle:
    """`assignments`: the areas per live Inspector (schema 1.3), sorted by id; None or empty:
    none by id. `run_epoch`: the Explorer's handover state's epoch (schema 1.4, 16 hex digits)."""
    return HandoverBundle(
        bundle_version=version,
        mission_id=mission_id,
        created_ns=created_ns,
        explorer_id=explorer_id,
        run_epoch=run_epoch,
        scene_graph=scene_graph,
        polygons=polygons,
        tiles=tiles,
        assignments=list(assignments or []),
        codec=CodecParams(
            name=CODEC_NAME,
            version=map_codec.VERSION_MAJOR,
            max_error_m=config.map_max_error_m,
            tile_size_m=config.tile_size_m,
        ),
    )


def assignment_digest(content: str, assignments: list[InspectorAreas]) -> str:
    """A version's content digest with its assignment of areas to Inspectors: a change of the
    live Inspectors alone is a new version (same graph, polygons and tiles otherwise)."""
    if not assignments:
        return content  # as before 1.3: a bundle without assignment keeps its old digest
    h = hashlib.sha256(content.encode())
    for a in assignments:
        h.update(f"|{a.inspector_id}:{','.join(map(str, a.area_ids))}".encode())
    return h.hexdigest()
