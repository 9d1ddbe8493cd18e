"""Every message the Explorer and the Inspector send or store, as pydantic v2 models.

Frames and units: positions in metres in the mission's world frame (`map`, z up) unless a
message names its own frame; stamps are int64 nanoseconds since the Unix epoch; quaternions are
(x, y, z, w), unit. Models ignore unknown fields so a newer minor version of the schema can add
fields without breaking this decoder (see docs/schema.md, versioning policy).
"""

from __future__ import annotations

import hashlib
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from schema import limits
from schema.arrays import Array

IDENTIFIER = "persephone.handover"
SCHEMA_VERSION = "1.5.0"

Vec3 = Annotated[np.ndarray, Array("<f8", (3,))]
Quat = Annotated[np.ndarray, Array("<f8", (4,))]
Int64 = Annotated[int, Field(ge=-(2**63), le=2**63 - 1)]
UInt64 = Annotated[int, Field(ge=0, le=2**64 - 1)]
Sha256Hex = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$", max_length=limits.SHA256_HEX)]
# (1.4) Every string, list and bytes field is bounded by a limit of `schema.limits`.
Name = Annotated[str, Field(max_length=limits.NAME_CHARS)]
# (1.2) What made a message's confidences and labels, so that no consumer mistakes simulated
# ground truth for a learned model's output. Empty: not stated (a sender older than 1.2).
Segmenter = Annotated[
    str,
    Field(
        max_length=limits.NAME_CHARS,
        description="what made the confidences and labels: 'oracle' (simulator ground truth degraded like CLIPSeg, no "
        "learned model) or 'clipseg-onnx ...' with its model; '' = not stated (sender older than 1.2)",
    ),
]


class Message(BaseModel):
    """Base of every payload. `KIND` names it in the envelope."""

    KIND: ClassVar[str] = ""
    # bytes fields are base64 in the JSON rendering (bin in msgpack).
    model_config = ConfigDict(
        extra="ignore", arbitrary_types_allowed=True, ser_json_bytes="base64", val_json_bytes="base64"
    )


def _unit(v: np.ndarray, name: str, tol: float = 1e-3) -> None:
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or abs(n - 1.0) > tol:
        raise ValueError(f"{name} must be a unit vector (norm {n:.6g})")


def _finite(name: str, *arrays: np.ndarray) -> None:
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} holds NaN or inf")


class AugmentedCloud(Message):
    """One LiDAR scan after Locate: its points with the confidence c of their pixel's class,
    label L (0 = background, p = prompt index), instance S (0 = none) and the pixel colour packed
    0x00RRGGBB. `in_image` is False for points that did not project into the image (their c, L,
    S, rgb are 0). Points in `frame_id`."""

    KIND: ClassVar[str] = "augmented_cloud"
    stamp_ns: Int64
    frame_id: Name = "lidar"
    prompts: list[Annotated[str, Field(max_length=limits.PROMPT_CHARS)]] = Field(
        default_factory=list, max_length=limits.PROMPTS, description="label p means prompts[p-1]"
    )
    segmenter: Segmenter = ""
    xyz: Annotated[np.ndarray, Array("<f4", (None, 3), max_len=limits.SCAN_POINTS)]
    confidence: Annotated[np.ndarray, Array("<f4", (None,), max_len=limits.SCAN_POINTS)]
    label: Annotated[np.ndarray, Array("<i4", (None,), max_len=limits.SCAN_POINTS)]
    instance: Annotated[np.ndarray, Array("<i4", (None,), max_len=limits.SCAN_POINTS)]
    rgb: Annotated[np.ndarray, Array("<u4", (None,), max_len=limits.SCAN_POINTS)]
    in_image: Annotated[np.ndarray, Array("|b1", (None,), max_len=limits.SCAN_POINTS)]

    @model_validator(mode="after")
    def _same_length(self) -> AugmentedCloud:
        n = self.xyz.shape[0]
        for name in ("confidence", "label", "instance", "rgb", "in_image"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"{name} has {getattr(self, name).shape[0]} entries for {n} points")
        return self


class Odometry(Message):
    """Pose of `child_frame_id` in `frame_id` at `stamp_ns` (T_frame_child)."""

    KIND: ClassVar[str] = "odometry"
    stamp_ns: Int64
    frame_id: Name = "map"
    child_frame_id: Name = "base_link"
    position: Vec3
    orientation_xyzw: Quat

    @model_validator(mode="after")
    def _valid(self) -> Odometry:
        _finite("odometry", self.position, self.orientation_xyzw)
        _unit(self.orientation_xyzw, "orientation_xyzw")
        return self


class MapCloud(Message):
    """A snapshot of the Explorer's accumulated map: one point per occupied voxel (centres),
    world frame. Passed from the map node to the handover node up to schema 1.2; since 1.3 the
    nodes send `MapTiles` (only the changed tiles). Kept so that 1.x recordings and peers decode."""

    KIND: ClassVar[str] = "map_cloud"
    stamp_ns: Int64
    frame_id: Name = "map"
    voxel_m: float = Field(gt=0)
    frames: int = Field(ge=0, description="scans integrated into the map so far")
    xyz: Annotated[np.ndarray, Array("<f4", (None, 3), max_len=limits.MAP_POINTS)]


# (1.3) A tile key as the handover tiling writes it (explorer/handover/tiles.py key_to_str): bounded
# integers so that a key always parses and its tile corner stays finite.
TileKeyStr = Annotated[
    str,
    Field(
        pattern=r"^-?\d{1,13}_-?\d{1,13}_-?\d{1,13}$",
        max_length=44,
        description="grid index i_j_k of the tile (tile i_j_k covers [i, j, k] * tile_size_m to + tile_size_m)",
    ),
]
_MAX_TILE_INDEX = 2**40


def _tile_index(key: str) -> tuple[int, int, int]:
    i, j, k = (int(v) for v in key.split("_"))
    if max(abs(i), abs(j), abs(k)) > _MAX_TILE_INDEX:
        raise ValueError(f"tile key {key!r} is out of range (|index| <= 2**40)")
    return i, j, k


class MapTileEntry(BaseModel):
    """(1.3) One row of a `MapTiles` manifest: a tile of the map node's map as it is now."""

    model_config = ConfigDict(extra="ignore")
    tile_key: TileKeyStr
    revision: int = Field(
        ge=0,
        description="bumped by the map node whenever a scan adds a voxel to the tile; comparable only within one map_epoch",
    )
    n_points: int = Field(ge=0, description="voxels (points) the tile holds at this revision")


class MapTilePoints(BaseModel):
    """(1.3) The points of one changed tile in a `MapTiles` message: every voxel centre of the
    tile at `revision` (not only the new ones), world frame, metres."""

    model_config = ConfigDict(extra="ignore", arbitrary_types_allowed=True)
    tile_key: TileKeyStr
    revision: int = Field(ge=0)
    xyz: Annotated[np.ndarray, Array("<f4", (None, 3), max_len=limits.MAP_POINTS)]


class MapTiles(Message):
    """(1.3) The map node's map as a tiled delta, map node -> handover node (replaces `MapCloud`
    on the `<robot>/map` key). `manifest` lists every tile of the map as it is now (key, revision,
    point count); `tiles` carries the full point set of each tile that changed since the map
    node's previous publish, or of every tile when `snapshot` is true (the first publish after a
    (re)start, and every answer of the map node's `<robot>/map/tiles` queryable when no tiles are
    named). A receiver that holds a manifest tile at an older revision missed a delta: it asks
    the queryable for that tile. Tiles are the handover grid (`tile_size_m`): a point (x, y, z)
    lies in tile floor((x, y, z) / tile_size_m)."""

    KIND: ClassVar[str] = "map_tiles"
    stamp_ns: Int64
    frame_id: Name = "map"
    voxel_m: float = Field(gt=0)
    tile_size_m: float = Field(gt=0)
    frames: int = Field(ge=0, description="scans integrated into the map so far")
    map_epoch: Int64 = Field(
        0, description="when the map node sending it started (ns): revisions of different epochs are not comparable"
    )
    snapshot: bool = Field(False, description="true: `tiles` holds every tile of the manifest")
    manifest: list[MapTileEntry] = Field(default_factory=list, max_length=limits.MAP_TILES, fail_fast=True)
    tiles: list[MapTilePoints] = Field(default_factory=list, max_length=limits.MAP_TILES, fail_fast=True)

    @model_validator(mode="after")
    def _consistent(self) -> MapTiles:
        if not np.isfinite(self.tile_size_m) or not np.isfinite(self.voxel_m):
            raise ValueError("tile_size_m and voxel_m must be finite")
        rows = {}
        for row in self.manifest:
            _tile_index(row.tile_key)
            if row.tile_key in rows:
                raise ValueError(f"tile {row.tile_key} appears twice in the manifest")
            rows[row.tile_key] = row
        sent = set()
        for tile in self.tiles:
            if tile.tile_key in sent:
                raise ValueError(f"tile {tile.tile_key} is sent twice")
            sent.add(tile.tile_key)
            row = rows.get(tile.tile_key)
            if row is None:
                raise ValueError(f"tile {tile.tile_key} is sent but not in the manifest")
            if (row.revision, row.n_points) != (tile.revision, len(tile.xyz)):
                raise ValueError(
                    f"tile {tile.tile_key}: sent at revision {tile.revision} with {len(tile.xyz)} points, the manifest says {row.revision} with {row.n_points}"
                )
            _finite(f"tile {tile.tile_key}", tile.xyz)
            if len(tile.xyz):
                inside = np.floor(tile.xyz.astype(np.float64) / self.tile_size_m) == np.asarray(
                    _tile_index(tile.tile_key), np.float64
                )
                if not np.all(inside):
                    raise ValueError(f"tile {tile.tile_key} holds points outside the tile")
        if self.snapshot and sent != set(rows):
            raise ValueError(f"a snapshot must send every manifest tile: {len(set(rows) - sent)} missing")
        return self


class InspectionPolygon(Message):
    """An oriented inspection rectangle on a deposit's fitted plane (paper eq. 5-8).

    corners: (4, 3) ordered around the rectangle; normal: unit, pointing into the free space the
    deposit was seen from; centroid: projection centroid, on the plane, of the deposit's mineral
    points the rectangle is fitted to (the Explorer: paper eq. 6 on the deposit's points, all of
    them or those near the plane as configured; a split deposit's part: the points of that face).
    A large non-planar deposit may carry several polygons, told apart by `part`.

    deposit_id is the Explorer's persistent deposit id (its Track box id): stable across bundle
    versions, so an Inspector can carry its progress from one version to the next; it
    disappears only when the deposit is merged into another (whose id, the older, survives).
    (deposit_id, part) is unique within a version."""

    KIND: ClassVar[str] = "inspection_polygon"
    deposit_id: int = Field(
        ge=0, description="persistent deposit id, stable across versions until the deposit merges into an older one"
    )
    part: int = Field(
        0, ge=0, description="index of this polygon within its deposit (a split deposit has parts 0, 1, ...)"
    )
    mineral: Name
    corners: Annotated[np.ndarray, Array("<f8", (4, 3))]
    normal: Vec3
    centroid: Vec3
    area_m2: float = Field(ge=0)
    n_points: int = Field(ge=0)
    inlier_ratio: float = Field(ge=0, le=1)
    bbox_min: Vec3
    bbox_max: Vec3
    area_id: int = Field(-1, ge=-1, description="mineral area in the scene graph, -1 = not yet assigned")

    @model_validator(mode="after")
    def _valid(self) -> InspectionPolygon:
        _finite("polygon", self.corners, self.normal, self.centroid, self.bbox_min, self.bbox_max)
        _unit(self.normal, "normal")
        if np.any(self.bbox_min > self.bbox_max):
            raise ValueError("bbox_min exceeds bbox_max")
        return self


class DepositBox(BaseModel):
    """The persistent labelled box a deposit's polygons were fitted in (axis-aligned, world)."""

    model_config = ConfigDict(extra="ignore", arbitrary_types_allowed=True)
    bbox_min: Vec3
    bbox_max: Vec3
    n_points: int = Field(ge=0)
    n_observations: int = Field(ge=0, description="frames that contributed points")


class DepositNode(BaseModel):
    """One deposit: its persistent id (stable across versions, see `InspectionPolygon`), its
    box and every polygon of it (parts 0, 1, ...)."""

    model_config = ConfigDict(extra="ignore", arbitrary_types_allowed=True)
    deposit_id: int = Field(ge=0)
    mineral: Name
    area_id: int = Field(ge=-1)
    box: DepositBox
    polygons: list[InspectionPolygon] = Field(
        default_factory=list, max_length=limits.POLYGONS_PER_DEPOSIT, fail_fast=True
    )


class AreaNode(BaseModel):
    """A spatially coherent group of deposits; `priority_rank` 0 is inspected first. The
    Explorer numbers an area by its smallest deposit id, so the id persists across versions
    while that deposit does."""

    model_config = ConfigDict(extra="ignore", arbitrary_types_allowed=True)
    area_id: int = Field(ge=0)
    deposit_ids: list[int] = Field(max_length=limits.DEPOSITS_PER_AREA, fail_fast=True)
    centroid: Vec3
    extent: Annotated[np.ndarray, Array("<f8", (3,))] = Field(description="axis-aligned size, metres")
    density: float = Field(ge=0, description="deposits per metre of area extent (docs/geometry.md)")
    priority_rank: int = Field(ge=0)
    assigned_inspector: int = Field(
        ge=0,
        description="index of the area's Inspector: since 1.3, where the bundle has `assignments`, "
        "the position of its Inspector in that list (sorted by id); else the Explorer's fixed plan.n_inspectors partition",
    )


class MineNode(BaseModel):
    model_config = ConfigDict(extra="ignore", arbitrary_types_allowed=True)
    mine_id: Name
    bbox_min: Vec3
    bbox_max: Vec3


class SceneGraph(Message):
    """Three levels: the mine (root) -> mineral areas -> deposits (polygons + parent box)."""

    KIND: ClassVar[str] = "scene_graph"
    segmenter: Segmenter = ""
    mine: MineNode
    areas: list[AreaNode] = Field(default_factory=list, max_length=limits.AREAS, fail_fast=True)
    deposits: list[DepositNode] = Field(default_factory=list, max_length=limits.DEPOSITS, fail_fast=True)

    @model_validator(mode="after")
    def _consistent(self) -> SceneGraph:
        deposit_ids = {d.deposit_id for d in self.deposits}
        if len(deposit_ids) != len(self.deposits):
            raise ValueError("deposit ids repeat in the scene graph")
        area_ids = {a.area_id for a in self.areas}
        for area in self.areas:
            missing = set(area.deposit_ids) - deposit_ids
            if missing:
                raise ValueError(f"area {area.area_id} names unknown deposits {sorted(missing)}")
        for d in self.deposits:
            if d.area_id >= 0 and d.area_id not in area_ids:
                raise ValueError(f"deposit {d.deposit_id} names unknown area {d.area_id}")
        return self


class MapTileRef(Message):
    """One map tile: an immutable content-addressed chunk fetched by its sha256 hash."""

    KIND: ClassVar[str] = "map_tile_ref"
    tile_key: str = Field(pattern=r"^-?\d+_-?\d+_-?\d+$", max_length=44, description="grid index i_j_k of the tile")
    content_hash: Sha256Hex
    codec: Name
    n_points: int = Field(ge=0)
    n_bytes: int = Field(ge=0)
    max_error_m: float = Field(gt=0)


class CodecParams(BaseModel):
    model_config = ConfigDict(extra="ignore")
    name: Name
    version: int = Field(ge=0)
    max_error_m: float = Field(gt=0)
    tile_size_m: float = Field(gt=0)


class InspectorAreas(BaseModel):
    """(1.3) The areas one Inspector is to plan first: `area_ids` sorted, possibly empty (a live
    Inspector with nothing assigned yet)."""

    model_config = ConfigDict(extra="ignore")
    inspector_id: str = Field(
        min_length=1,
        max_length=200,
        description="the Inspector's id (its liveliness token's and acks' key chunk, its certificate's CN under TLS)",
    )
    area_ids: list[int] = Field(default_factory=list, max_length=limits.AREAS, fail_fast=True)


Transform4 = Annotated[np.ndarray, Array("<f8", (4, 4))]


class FrameAlignment(BaseModel):
    """(1.5) How a bundle's map and polygons (in the Explorer's odometry frame `odom`) relate to
    the mission frame (`world`) a fleet's Inspectors plan in (docs/fleet.md, Frames).

    `world_from_odom`: (4, 4) float64 rigid transform T_world_odom (maps odom-frame points to
    world, metres), last row (0, 0, 0, 1). `status`: 'surveyed' (the Explorer's odometry starts
    from a surveyed pose, configured per Explorer), 'registered' (found by registering this
    Explorer's map to `reference_explorer`'s where they overlap), 'refused' (registration was
    tried and refused for `reason`: too little overlap, degenerate, not converged; then
    `world_from_odom` is the identity and no Inspector may plan the bundle in the common frame).
    `fitness` / `rmse_m`: the registration's inlier fraction and inlier RMS error (0 when not
    registered)."""

    model_config = ConfigDict(extra="ignore", arbitrary_types_allowed=True)
    world_from_odom: Transform4
    status: Literal["surveyed", "registered", "refused"]
    reason: Name = Field("", description="why the alignment was refused ('' unless status is 'refused')")
    reference_explorer: Name = Field(
        "", description="the Explorer whose map this one was registered to ('' when surveyed)"
    )
    fitness: float = Field(0.0, ge=0, le=1, description="inlier fraction of the registration, 0 when not registered")
    rmse_m: float = Field(0.0, ge=0, description="inlier RMS error of the registration, metres, 0 when not registered")

    @model_validator(mode="after")
    def _rigid(self) -> FrameAlignment:
        t = self.world_from_odom
        _finite("world_from_odom", t)
        if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError(f"world_from_odom's last row must be (0, 0, 0, 1), got {t[3].tolist()}")
        r = t[:3, :3]
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError("world_from_odom's rotation is not a rotation (orthonormal, det +1)")
        if self.status == "refused" and not self.reason:
            raise ValueError("a refused alignment states its reason")
        if self.status == "registered" and not self.reference_explorer:
            raise ValueError("a registered alignment names the Explorer it was registered to")
        return self


class HandoverBundle(Message):
    """What the Inspector needs: the scene graph, its polygons, the map as tile references,
    and (1.3) which Inspector plans which area: `assignments`, one entry per Inspector the
    Explorer saw alive, sorted by id, every area of the scene graph in exactly one entry. Empty:
    no assignment by id (no Inspector seen yet, or a sender older than 1.3); then the areas'
    `assigned_inspector` index is the Explorer's fixed `plan.n_inspectors` partition."""

    KIND: ClassVar[str] = "handover_bundle"
    bundle_version: int = Field(ge=1)
    mission_id: Name
    created_ns: Int64
    explorer_id: Name
    run_epoch: str = Field(
        "",
        pattern=r"^([0-9a-f]{16})?$",
        max_length=16,
        description="(1.4) random, drawn when the Explorer's handover state is created and kept across its restarts: "
        "versions are comparable only within one epoch; '' = not stated (a sender older than 1.4)",
    )
    scene_graph: SceneGraph
    polygons: list[InspectionPolygon] = Field(default_factory=list, max_length=limits.POLYGONS, fail_fast=True)
    tiles: list[MapTileRef] = Field(default_factory=list, max_length=limits.MAP_TILES, fail_fast=True)
    codec: CodecParams
    assignments: list[InspectorAreas] = Field(
        default_factory=list,
        max_length=limits.INSPECTORS,
        fail_fast=True,
        description="(1.3) areas per live Inspector, by id; empty = not assigned by id",
    )
    alignment: FrameAlignment | None = Field(
        None,
        description="(1.5) how the bundle's odometry frame maps to the mission frame; None: not stated (the "
        "Explorer's frame is the mission frame, as for a sender older than 1.5)",
    )

    @model_validator(mode="after")
    def _partition(self) -> HandoverBundle:
        if not self.assignments:
            return self
        ids = [a.inspector_id for a in self.assignments]
        if ids != sorted(set(ids)):
            raise ValueError(f"assignments must name each Inspector once, sorted by id, got {ids}")
        named = [i for a in self.assignments for i in a.area_ids]
        areas = {a.area_id for a in self.scene_graph.areas}
        if len(named) != len(set(named)) or set(named) != areas:
            raise ValueError(
                f"assignments must hold every area of the scene graph exactly once: areas {sorted(areas)}, assigned {sorted(named)}"
            )
        return self

    def areas_of(self, inspector_id: str) -> list[int] | None:
        """The areas assigned to `inspector_id` ([] if the bundle assigns by id but not to it),
        or None when the bundle assigns no area by id."""
        if not self.assignments:
            return None
        return next((list(a.area_ids) for a in self.assignments if a.inspector_id == inspector_id), [])


_BUNDLE_BYTES = limits.MaxBytes(limits.BUNDLE_BYTES)
_CHUNK_BYTES = limits.MaxBytes(limits.CHUNK_BYTES)


class SignedBundle(Message):
    """A `HandoverBundle` as the Explorer signed it (schema 1.1): `bundle` holds the complete
    encoded `handover_bundle` message (envelope and payload) byte for byte, `signature` is
    Ed25519 over `SIGNING_DOMAIN + bundle` by the key named by `key_id`. Signing the bytes, not a
    re-encoding, keeps verification independent of any encoder and of fields a newer minor adds.
    `schema/signing.py` signs and verifies; a receiver decodes `bundle` only after the check."""

    KIND: ClassVar[str] = "signed_bundle"
    bundle: Annotated[bytes, _BUNDLE_BYTES]
    algorithm: Name = "ed25519"
    key_id: str = Field(
        pattern=r"^[0-9a-f]{16}$",
        max_length=16,
        description="first 16 hex digits of sha256 of the raw 32-byte public key",
    )
    signature: Annotated[bytes, limits.MaxBytes(limits.SIGNATURE_BYTES)] = Field(description="64 bytes")

    @model_validator(mode="after")
    def _sizes(self) -> SignedBundle:
        # Checked here, not as JSON Schema lengths: those would count base64 characters.
        if not self.bundle:
            raise ValueError("signed bundle is empty")
        _BUNDLE_BYTES.check(self.bundle, "bundle")
        if len(self.signature) != 64:
            raise ValueError(f"an Ed25519 signature is 64 bytes, got {len(self.signature)}")
        return self


class MapChunk(Message):
    """A chunk's bytes as served by hash (the tile codec's output, opaque here)."""

    KIND: ClassVar[str] = "map_chunk"
    content_hash: Sha256Hex
    data: Annotated[bytes, _CHUNK_BYTES]

    @model_validator(mode="after")
    def _hash_matches(self) -> MapChunk:
        _CHUNK_BYTES.check(self.data, "data")
        actual = hashlib.sha256(self.data).hexdigest()
        if actual != self.content_hash:
            raise ValueError(
                f"chunk content hash mismatch: declared {self.content_hash[:12]}..., data hashes to {actual[:12]}..."
            )
        return self


class Ack(Message):
    """The Inspector holds (and has verified) these tiles of a bundle version."""

    KIND: ClassVar[str] = "ack"
    inspector_id: Name
    mission_id: Name
    bundle_version: int = Field(ge=1)
    tiles_held: list[Sha256Hex] = Field(default_factory=list, max_length=limits.MAP_TILES, fail_fast=True)
    complete: bool = False


class Viewpoint(BaseModel):
    model_config = ConfigDict(extra="ignore", arbitrary_types_allowed=True)
    position: Vec3
    orientation_xyzw: Quat


class DepositSource(BaseModel):
    """(1.5) One Explorer's deposit behind a planned target: the Explorer's id and its
    persistent deposit id (`InspectionPolygon.deposit_id`)."""

    model_config = ConfigDict(extra="ignore")
    explorer_id: Name
    deposit_id: int = Field(ge=0)


class StandoffTarget(BaseModel):
    """Nominal pose v = centroid + eta * n looking along -n, then coverage viewpoints.
    (1.5) `sources`: every (Explorer, deposit) the target stands for, the one whose polygon was
    planned first; a deposit two Explorers saw is planned once and names both. Empty: a sender
    older than 1.5 (the plan's one bundle's Explorer, `deposit_id`)."""

    model_config = ConfigDict(extra="ignore", arbitrary_types_allowed=True)
    deposit_id: int = Field(ge=0)
    part: int = Field(0, ge=0)
    area_id: int = Field(ge=-1)
    order: int = Field(ge=0, description="visit order across the whole plan")
    position: Vec3
    orientation_xyzw: Quat
    heading: Vec3 = Field(description="unit viewing direction, = -normal")
    standoff_m: float = Field(gt=0)
    viewpoints: list[Viewpoint] = Field(default_factory=list, max_length=limits.VIEWPOINTS_PER_TARGET, fail_fast=True)
    sources: list[DepositSource] = Field(default_factory=list, max_length=limits.SOURCES_PER_TARGET, fail_fast=True)

    @model_validator(mode="after")
    def _distinct_sources(self) -> StandoffTarget:
        named = [(s.explorer_id, s.deposit_id) for s in self.sources]
        if len(named) != len(set(named)):
            raise ValueError(f"target of deposit {self.deposit_id} names a source twice: {named}")
        return self


class ExplorerVersion(BaseModel):
    """(1.5) One Explorer's bundle version a plan was made from."""

    model_config = ConfigDict(extra="ignore")
    explorer_id: Name
    bundle_version: int = Field(ge=1)


class StandoffPlan(Message):
    """The Inspector's tour. `bundle_version`: the version planned (with several Explorers, the
    highest of `bundles`); (1.5) `bundles`: every Explorer's version the plan covers, sorted
    by Explorer id (empty: a sender older than 1.5, one Explorer)."""

    KIND: ClassVar[str] = "standoff_plan"
    mission_id: Name
    inspector_id: Name
    bundle_version: int = Field(ge=1)
    segmenter: Segmenter = ""
    targets: list[StandoffTarget] = Field(default_factory=list, max_length=limits.POLYGONS, fail_fast=True)
    bundles: list[ExplorerVersion] = Field(default_factory=list, max_length=limits.EXPLORERS, fail_fast=True)

    @model_validator(mode="after")
    def _one_version_per_explorer(self) -> StandoffPlan:
        ids = [b.explorer_id for b in self.bundles]
        if ids != sorted(set(ids)):
            raise ValueError(f"bundles must name each Explorer once, sorted by id, got {ids}")
        return self


MESSAGE_TYPES: dict[str, type[Message]] = {
    m.KIND: m
    for m in (
        AugmentedCloud,
        Odometry,
        MapCloud,
        MapTiles,
        InspectionPolygon,
        SceneGraph,
        MapTileRef,
        HandoverBundle,
        SignedBundle,
        MapChunk,
        Ack,
        StandoffPlan,
    )
}


class Envelope(BaseModel):
    """The header on every serialised message. `identifier` never changes; `schema_version`
    is semantic (a decoder accepts its own major version, any minor)."""

    # strict: a header field is taken only as the type it is (a "1", 1.0 or False seq is refused)
    model_config = ConfigDict(extra="ignore", strict=True)
    identifier: Name = IDENTIFIER
    schema_version: Name = SCHEMA_VERSION
    kind: Name
    mission_id: Name
    sender: Name
    seq: UInt64
    stamp_ns: Int64
    payload: dict[str, Any]
