"""Building a handover bundle version: map tiles into the chunk store, tile refs + graph +
polygons into a `HandoverBundle`. Shared by `explorer run` (offline) and the handover node."""

from __future__ import annotations

import hashlib

import numpy as np

from explorer.config import HandoverConfig
from explorer.handover import map_codec
from explorer.handover.chunk_store import ChunkStore
from explorer.handover.tiles import encode_tiles, key_to_str, split_tiles
from schema import codec, signing
from schema.errors import SignatureError, UnknownKindError
from schema.messages import (
    CodecParams,
    FrameAlignment,
    HandoverBundle,
    InspectionPolygon,
    InspectorAreas,
    MapTileRef,
    SceneGraph,
    SignedBundle,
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
    alignment: FrameAlignment | None = None,
) -> HandoverBundle:
    """`assignments`: the areas per live Inspector (schema 1.3), sorted by id; None or empty:
    none by id. `run_epoch`: the Explorer's handover state's epoch (schema 1.4, 16 hex digits).
    `alignment`: the odometry frame in the mission frame (schema 1.5; None: they are one)."""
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
        alignment=alignment,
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


def tile_bounds(tile_key: str, tile_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Tile key `i_j_k` -> (min corner, max corner), metres, world frame."""
    index = np.array([int(v) for v in tile_key.split("_")], dtype=np.float64)
    return index * tile_size_m, (index + 1) * tile_size_m


def fetch_order(bundle: HandoverBundle) -> list[MapTileRef]:
    """Tiles sorted for fetching: first those overlapping the highest-priority area (rank 0),
    then the next area's, ...; ties and tiles near no area by distance to the nearest area
    centroid. Deterministic for a given bundle."""
    areas = bundle.scene_graph.areas
    size = bundle.codec.tile_size_m

    def key(tile: MapTileRef) -> tuple[float, float, str]:
        lo, hi = tile_bounds(tile.tile_key, size)
        best_rank, best_dist = float("inf"), float("inf")
        for area in areas:
            a_lo, a_hi = area.centroid - area.extent / 2, area.centroid + area.extent / 2
            # A tile holds [lo, hi) (tiles.split_tiles floors to the grid): an area that only
            # touches its upper face lies in the next tile, not this one.
            if np.all(a_lo < hi) and np.all(lo <= a_hi):
                best_rank = min(best_rank, area.priority_rank)
            best_dist = min(best_dist, float(np.linalg.norm(np.clip(area.centroid, lo, hi) - area.centroid)))
        return best_rank, best_dist, tile.tile_key

    return sorted(bundle.tiles, key=key)


def open_bundle_payload(
    payload: bytes, trusted_keys: list, mission: str, explorer_id: str | None = None, key_explorer: str | None = None
) -> tuple[codec.Decoded, str | None]:
    """A received bundle payload (a `SignedBundle`, or a `HandoverBundle` when `trusted_keys` is
    empty) -> (the decoded inner bundle, the signing key's id or None when unsigned), after the
    signature check and the bundle rule of
    `explorer.transport.IDENTITY_RULES`; `key_explorer`: the Explorer the key it came on
    names (`<explorer>/handover/bundle`, schema 1.5; None: not checked). Shared by the Inspector and the relays, so both refuse
    the same bundles. Raises `SignatureError` (its `reason` names the check) or another
    `SchemaError` for bytes that are no bundle."""
    decoded = codec.decode(payload)
    outer, outer_env = decoded.message, decoded.envelope
    if isinstance(outer, SignedBundle):
        decoded = (
            signing.verify(outer, trusted_keys)
            if trusted_keys
            else codec.decode(outer.bundle, expected_kind=HandoverBundle)
        )
    elif not isinstance(outer, HandoverBundle):
        raise UnknownKindError(f"expected a handover bundle, got {decoded.envelope.kind!r}")
    elif trusted_keys:
        raise SignatureError(
            "unsigned_bundle", f"v{outer.bundle_version} from {decoded.envelope.sender!r} carries no signature"
        )
    check_bundle_names(outer_env, decoded, mission, explorer_id if trusted_keys else None, key_explorer)
    return decoded, outer.key_id if isinstance(outer, SignedBundle) else None


def check_bundle_names(
    outer: codec.Envelope,
    inner: codec.Decoded,
    mission: str,
    explorer_id: str | None,
    key_explorer: str | None = None,
) -> None:
    """The Explorer's name is what the signed bytes say; the unsigned outer envelope, the key
    the bundle came on (`key_explorer`, since 1.5 `<explorer>/handover/bundle`: the router lets
    only that Explorer's certificate put there) and the signer's identity must agree with it.
    `explorer_id`: the Explorer the trusted keys belong to (None: any). Raises SignatureError
    with the check's reason."""
    bundle: HandoverBundle = inner.message  # type: ignore[assignment]
    for where, named in (("outer envelope", outer.mission_id), ("inner envelope", inner.envelope.mission_id)):
        if named != mission:
            raise SignatureError("mission_mismatch", f"{where} names mission {named!r}, the receiver's is {mission!r}")
    if bundle.mission_id != mission:
        raise SignatureError(
            "wrong_mission", f"v{bundle.bundle_version} is mission {bundle.mission_id!r}'s, not {mission!r}"
        )
    if outer.sender != inner.envelope.sender:
        raise SignatureError(
            "sender_mismatch", f"outer envelope from {outer.sender!r}, signed bytes from {inner.envelope.sender!r}"
        )
    if bundle.explorer_id != inner.envelope.sender:
        raise SignatureError(
            "explorer_id_mismatch",
            f"v{bundle.bundle_version} names Explorer {bundle.explorer_id!r}, its envelope {inner.envelope.sender!r}",
        )
    if key_explorer is not None and bundle.explorer_id != key_explorer:
        raise SignatureError(
            "key_explorer_mismatch",
            f"v{bundle.bundle_version} names Explorer {bundle.explorer_id!r} but came on {key_explorer!r}'s key",
        )
    if explorer_id is not None and bundle.explorer_id != explorer_id:
        raise SignatureError(
            "signer_mismatch",
            f"v{bundle.bundle_version} names Explorer {bundle.explorer_id!r}; the trusted keys are {explorer_id!r}'s",
        )


def is_newer(bundle: HandoverBundle, than: HandoverBundle | None) -> bool:
    """Whether `bundle` is newer than `than` in the order every holder keeps (the Inspector's
    rollback guard, a relay): within one `run_epoch` by version, across epochs by creation time."""
    if than is None:
        return True
    if bundle.run_epoch == than.run_epoch:
        return bundle.bundle_version > than.bundle_version
    return bundle.created_ns > than.created_ns
