"""The Inspector's plan, polygons and map as standard ROS 2 messages (pure functions, no I/O).

Every message is a `rosbags` typestore object of the ROS 2 Humble store (the store the Explorer's
bag and live readers use, explorer/datasets/rosbag.py), so `RosMessage.cdr()` is exactly what a
ROS 2 node would put on the wire. All positions are metres in the Explorer's world frame (the
frame of plan.json and map.pcd), named by `frame_id` (default "map"); quaternions are the plan's
(x, y, z, w), body x axis along the viewing direction (inspector_stub/standoff.py).

Topics (docs/ros2.md), each relative to a namespace (by default the Inspector's id as a ROS name):

- `geometry_msgs/msg/PoseArray`: one stand-off pose per target, in visit order.
- `nav_msgs/msg/Path`: the same poses as `PoseStamped`s, in visit order.
- `visualization_msgs/msg/MarkerArray`: a DELETEALL first (markers of polygons that a newer
  version dropped vanish), then per planned polygon a closed LINE_STRIP outline of its four
  corners, an ARROW along its normal from the centroid and a TEXT_VIEW_FACING label
  "<deposit_id>.<part> <mineral>" at the arrow's tip, coloured by mineral. Marker id =
  deposit_id * MARKER_PARTS + part in the namespaces of `MARKER_NAMESPACES`, so a polygon keeps
  its markers across bundle versions.
- The map, tiled (`TiledMapOutput`): one `sensor_msgs/msg/PointCloud2` topic per handover tile
  (`<tiles_topic>/t_<i>_<j>_<k>`), put only when the tile's content hash changes (an emptied
  tile gets an empty cloud), a `diagnostic_msgs/msg/DiagnosticStatus` index naming every tile
  topic and hash, and optionally a decimated whole-map overview cloud (voxel centres, bounded
  in points). The whole map as one cloud (`map_topic`) only with `whole_map`.
  Every cloud: fields x, y, z float32, little endian, height 1 (unordered), 12 bytes a point.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cache

import numpy as np
from rosbags.typesys import Stores, get_typestore

from explorer.config import Ros2OutputConfig
from schema.messages import InspectionPolygon, StandoffPlan

POSE_ARRAY = "geometry_msgs/msg/PoseArray"
PATH = "nav_msgs/msg/Path"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
DIAGNOSTIC_STATUS = "diagnostic_msgs/msg/DiagnosticStatus"

MARKER_PARTS = 100  # marker id = deposit_id * MARKER_PARTS + part
MARKER_NAMESPACES = {"outline": "deposit_outline", "normal": "deposit_normal", "label": "deposit_label"}
INT32_MAX = 2**31 - 1

# Fixed colours (RGB, 0-1): the project's two simulated minerals, then a palette (Tableau 10)
# that any other mineral name picks from by CRC-32, so a mineral has the same colour in every run.
MINERAL_COLOURS = {"magnesite": (0.30, 0.75, 0.93), "iron": (0.85, 0.33, 0.10)}
PALETTE = [
    (0.12, 0.47, 0.71),
    (1.00, 0.50, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
    (0.50, 0.50, 0.50),
    (0.74, 0.74, 0.13),
    (0.09, 0.75, 0.81),
]
_FLOAT32 = 7  # sensor_msgs/msg/PointField.FLOAT32


@cache
def typestore():
    """The ROS 2 Humble typestore (rosbags) every message here is made with."""
    return get_typestore(Stores.ROS2_HUMBLE)


def _t(name: str):
    return typestore().types[name]


@dataclass(frozen=True)
class RosMessage:
    """One ROS 2 message and where it goes: `topic` the absolute ROS 2 name, `key` the Zenoh
    key zenoh-bridge-ros2dds maps that topic to (the name without its leading slash)."""

    topic: str
    msgtype: str
    message: object

    @property
    def key(self) -> str:
        return zenoh_key(self.topic)

    def cdr(self) -> bytes:
        """The message as CDR (little endian, 4-byte encapsulation header), as on the wire."""
        return bytes(typestore().serialize_cdr(self.message, self.msgtype))


def topic_name(namespace: str, topic: str) -> str:
    """Absolute ROS 2 topic name: "/<namespace>/<topic>" ("/<topic>" without a namespace)."""
    return "/" + "/".join(p for p in (namespace.strip("/"), topic.strip("/")) if p)


def ros_namespace(inspector_id: str) -> str:
    """An Inspector id as a ROS 2 namespace token: characters outside [A-Za-z0-9_] become "_",
    and a leading digit gets a "_" before it ("inspector-1" -> "inspector_1")."""
    token = re.sub(r"[^A-Za-z0-9_]", "_", inspector_id)
    return f"_{token}" if not token or token[0].isdigit() else token


def zenoh_key(topic: str) -> str:
    """The Zenoh key of a ROS 2 topic as zenoh-bridge-ros2dds maps it: the name without its leading slash."""
    return topic.lstrip("/")


def mineral_colour(mineral: str) -> tuple[float, float, float]:
    """RGB (0-1) of a mineral: fixed for the known ones, else a palette entry by CRC-32 of the name."""
    known = MINERAL_COLOURS.get(mineral.lower())
    return known if known is not None else PALETTE[zlib.crc32(mineral.lower().encode()) % len(PALETTE)]


def marker_id(deposit_id: int, part: int) -> int:
    """The int32 marker id of polygon (deposit_id, part): the same in every bundle version."""
    if not 0 <= part < MARKER_PARTS:
        raise ValueError(
            f"polygon part {part} of deposit {deposit_id} does not fit a marker id (parts 0-{MARKER_PARTS - 1})"
        )
    ident = deposit_id * MARKER_PARTS + part
    if not 0 <= ident <= INT32_MAX:
        raise ValueError(f"deposit id {deposit_id} does not fit an int32 marker id")
    return ident


def header(frame_id: str, stamp_ns: int):
    """std_msgs/msg/Header at `stamp_ns` (nanoseconds since the epoch)."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return _t("std_msgs/msg/Header")(
        stamp=_t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec), frame_id=frame_id
    )


def _point(xyz) -> object:
    x, y, z = (float(v) for v in xyz)
    return _t("geometry_msgs/msg/Point")(x=x, y=y, z=z)


def _pose(position, orientation_xyzw) -> object:
    qx, qy, qz, qw = (float(v) for v in orientation_xyzw)
    return _t("geometry_msgs/msg/Pose")(
        position=_point(position), orientation=_t("geometry_msgs/msg/Quaternion")(x=qx, y=qy, z=qz, w=qw)
    )


def _visit_order(plan: StandoffPlan):
    return sorted(plan.targets, key=lambda t: t.order)


def pose_array(plan: StandoffPlan, frame_id: str, stamp_ns: int):
    """geometry_msgs/msg/PoseArray: the stand-off pose (position, orientation) of every target, in visit order."""
    return _t(POSE_ARRAY)(
        header=header(frame_id, stamp_ns), poses=[_pose(t.position, t.orientation_xyzw) for t in _visit_order(plan)]
    )


def standoff_path(plan: StandoffPlan, frame_id: str, stamp_ns: int):
    """nav_msgs/msg/Path: the stand-off poses in visit order, each a PoseStamped with the path's header."""
    stamped = _t("geometry_msgs/msg/PoseStamped")
    return _t(PATH)(
        header=header(frame_id, stamp_ns),
        poses=[
            stamped(header=header(frame_id, stamp_ns), pose=_pose(t.position, t.orientation_xyzw))
            for t in _visit_order(plan)
        ],
    )


def _marker(
    frame_id: str,
    stamp_ns: int,
    ns: str,
    ident: int,
    kind: int,
    action: int,
    *,
    position=(0.0, 0.0, 0.0),
    scale=(0.0, 0.0, 0.0),
    rgba=(0.0, 0.0, 0.0, 0.0),
    points: Sequence = (),
    text: str = "",
):
    m = _t("visualization_msgs/msg/Marker")
    r, g, b, a = (float(v) for v in rgba)
    sx, sy, sz = (float(v) for v in scale)
    return m(
        header=header(frame_id, stamp_ns),
        ns=ns,
        id=ident,
        type=kind,
        action=action,
        pose=_pose(position, (0.0, 0.0, 0.0, 1.0)),
        scale=_t("geometry_msgs/msg/Vector3")(x=sx, y=sy, z=sz),
        color=_t("std_msgs/msg/ColorRGBA")(r=r, g=g, b=b, a=a),
        lifetime=_t("builtin_interfaces/msg/Duration")(sec=0, nanosec=0),  # 0: until replaced or deleted
        frame_locked=False,
        points=[_point(p) for p in points],
        colors=[],
        texture_resource="",
        texture=_t("sensor_msgs/msg/CompressedImage")(header=header("", 0), format="", data=np.zeros(0, np.uint8)),
        uv_coordinates=[],
        text=text,
        mesh_resource="",
        mesh_file=_t("visualization_msgs/msg/MeshFile")(filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False,
    )


def polygon_markers(
    polygons: Sequence[InspectionPolygon],
    frame_id: str,
    stamp_ns: int,
    arrow_m: float = 0.5,
    line_width_m: float = 0.03,
    text_height_m: float = 0.25,
    ns_prefix: str = "",
    delete_all: bool = True,
):
    """visualization_msgs/msg/MarkerArray: DELETEALL, then per polygon (in the given order) its
    outline (LINE_STRIP through corners 0-1-2-3-0), normal (ARROW from the centroid to
    centroid + arrow_m * normal) and label (TEXT_VIEW_FACING at the arrow's tip), all in the
    mineral's colour (the label in white for legibility) with id `marker_id(deposit_id, part)`.
    `ns_prefix`: put before every namespace (`<prefix>/deposit_outline`: a fleet names the
    Explorer there, so two Explorers' deposit ids do not collide); `delete_all`: False leaves
    the DELETEALL out (a fleet's array has one, first)."""
    m = _t("visualization_msgs/msg/Marker")
    markers = [_marker(frame_id, stamp_ns, "", 0, m.ARROW, m.DELETEALL)] if delete_all else []
    spaces = {k: f"{ns_prefix}/{v}" if ns_prefix else v for k, v in MARKER_NAMESPACES.items()}
    for p in polygons:
        ident = marker_id(p.deposit_id, p.part)
        rgba = (*mineral_colour(p.mineral), 1.0)
        corners = np.asarray(p.corners, dtype=np.float64)
        centroid, normal = np.asarray(p.centroid, dtype=np.float64), np.asarray(p.normal, dtype=np.float64)
        tip = centroid + arrow_m * normal
        markers.append(
            _marker(
                frame_id,
                stamp_ns,
                spaces["outline"],
                ident,
                m.LINE_STRIP,
                m.ADD,
                scale=(line_width_m, 0.0, 0.0),
                rgba=rgba,
                points=[*corners, corners[0]],
            )
        )
        # ARROW by points: scale = shaft diameter, head diameter, head length.
        markers.append(
            _marker(
                frame_id,
                stamp_ns,
                spaces["normal"],
                ident,
                m.ARROW,
                m.ADD,
                scale=(0.1 * arrow_m, 0.2 * arrow_m, 0.3 * arrow_m),
                rgba=rgba,
                points=[centroid, tip],
            )
        )
        markers.append(
            _marker(
                frame_id,
                stamp_ns,
                spaces["label"],
                ident,
                m.TEXT_VIEW_FACING,
                m.ADD,
                position=tip,
                scale=(0.0, 0.0, text_height_m),
                rgba=(1.0, 1.0, 1.0, 1.0),
                text=f"{p.deposit_id}.{p.part} {p.mineral}",
            )
        )
    return _t(MARKER_ARRAY)(markers=markers)


def point_cloud(points: np.ndarray, frame_id: str, stamp_ns: int):
    """sensor_msgs/msg/PointCloud2 of `points` (N, 3) metres: fields x, y, z FLOAT32 at offsets
    0, 4, 8, little endian, height 1, width N; is_dense when every coordinate is finite."""
    xyz = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3))
    field = _t("sensor_msgs/msg/PointField")
    return _t(POINT_CLOUD2)(
        header=header(frame_id, stamp_ns),
        height=1,
        width=len(xyz),
        fields=[field(name=n, offset=4 * i, datatype=_FLOAT32, count=1) for i, n in enumerate("xyz")],
        is_bigendian=False,
        point_step=12,
        row_step=12 * len(xyz),
        data=xyz.view(np.uint8).reshape(-1),
        is_dense=bool(np.isfinite(xyz).all()),
    )


def planned_polygons(plan: StandoffPlan, polygons: Sequence[InspectionPolygon]) -> list[InspectionPolygon]:
    """The polygons the plan targets, in its visit order (those of other Inspectors' areas are left out)."""
    by_key = {(p.deposit_id, p.part): p for p in polygons}
    missing = [(t.deposit_id, t.part) for t in plan.targets if (t.deposit_id, t.part) not in by_key]
    if missing:
        raise ValueError(f"the plan targets polygons the bundle lacks: {missing}")
    return [by_key[(t.deposit_id, t.part)] for t in _visit_order(plan)]


def output_namespace(inspector_id: str, config: Ros2OutputConfig) -> str:
    """The namespace every output topic is under: `config.namespace`, or the Inspector's id as a ROS name."""
    return ros_namespace(inspector_id) if config.namespace is None else config.namespace


def _check_topics_differ(config: Ros2OutputConfig) -> None:
    topics = [config.poses_topic, config.path_topic, config.markers_topic, config.tiles_topic, config.tiles_index_topic]
    topics += [config.map_topic] if config.whole_map else []
    topics += [config.overview_topic] if config.overview else []
    if len(set(topics)) != len(topics):
        raise ValueError(f"the ROS 2 output topics must differ, got {topics}")


def plan_messages(
    plan: StandoffPlan,
    polygons: Sequence[InspectionPolygon],
    points: np.ndarray,
    config: Ros2OutputConfig,
    stamp_ns: int,
) -> list[RosMessage]:
    """The plan's output messages of one planned bundle version, all stamped `stamp_ns` (the
    bundle's creation time: a replayed or exported plan carries the same stamps as the live one):
    poses, path, markers of the planned polygons, and with `config.whole_map` the whole map
    `points` (N, 3) as one cloud. The tiled map is `TiledMapOutput`'s."""
    ns = output_namespace(plan.inspector_id, config)
    frame = config.frame_id
    _check_topics_differ(config)
    messages = [
        RosMessage(topic_name(ns, config.poses_topic), POSE_ARRAY, pose_array(plan, frame, stamp_ns)),
        RosMessage(topic_name(ns, config.path_topic), PATH, standoff_path(plan, frame, stamp_ns)),
        RosMessage(
            topic_name(ns, config.markers_topic),
            MARKER_ARRAY,
            polygon_markers(
                planned_polygons(plan, polygons),
                frame,
                stamp_ns,
                config.normal_arrow_m,
                config.outline_width_m,
                config.label_height_m,
            ),
        ),
    ]
    if config.whole_map:
        messages.append(
            RosMessage(topic_name(ns, config.map_topic), POINT_CLOUD2, point_cloud(points, frame, stamp_ns))
        )
    return messages


# --- the tiled map -------------------------------------------------------------------------


@dataclass(frozen=True)
class TileCloud:
    """One handover tile, decoded: `tile_key` "i_j_k", the `content_hash` of its chunk (sha256
    hex, what the bundle pins), `points` (N, 3) float32 metres in the world frame."""

    tile_key: str
    content_hash: str
    points: np.ndarray


def tile_token(tile_key: str) -> str:
    """A tile key as a ROS name token: "t_" + the key, each minus sign written "m"
    ("-3_4_0" -> "t_m3_4_0"): a ROS name token starts with a letter and has no "-"."""
    if not re.fullmatch(r"-?\d+_-?\d+_-?\d+", tile_key):
        raise ValueError(f"tile key {tile_key!r} is not of the form 'i_j_k' with integers i, j, k")
    return "t_" + tile_key.replace("-", "m")


def tile_key_of_token(token: str) -> str:
    """`tile_token`'s inverse: "t_m3_4_0" -> "-3_4_0"."""
    if not re.fullmatch(r"t_m?\d+_m?\d+_m?\d+", token):
        raise ValueError(f"{token!r} is not a tile topic token (t_<i>_<j>_<k>, minus written m)")
    return token[2:].replace("m", "-")


def tile_topic(ns: str, config: Ros2OutputConfig, tile_key: str) -> str:
    """The absolute topic of one tile's cloud: /<ns>/<tiles_topic>/t_<i>_<j>_<k>."""
    return topic_name(ns, f"{config.tiles_topic}/{tile_token(tile_key)}")


def voxel_centres(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(M, 3) float32 centres of the `voxel_m` cubes (grid at the world origin) that hold at
    least one of `points` (N, 3) metres, sorted by voxel index (deterministic)."""
    xyz = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(xyz):
        return np.zeros((0, 3), np.float32)
    cells = np.unique(np.floor(xyz / voxel_m).astype(np.int64), axis=0)
    return ((cells + 0.5) * voxel_m).astype(np.float32)


def overview_points(tile_voxels: Callable[[int], Sequence[np.ndarray]], voxel_m: float, max_points: int) -> np.ndarray:
    """The decimated whole map, from per-tile voxel centres: `tile_voxels(level)` gives every
    tile's `voxel_centres(points, voxel_m * 2**level)`. The level is the smallest at which the
    tiles' counts add up to at most `max_points`; the result is their union at that level (a
    voxel two tiles share, where a tile edge is off that grid, once), sorted. (M, 3) float32,
    M <= max_points. Per tile and level the centres can be cached (`TiledMapOutput` does), so a
    version costs the changed tiles and a union of at most `max_points` rows, not the map."""
    level, previous = 0, None
    while True:
        sets = list(tile_voxels(level))
        count = sum(len(v) for v in sets)
        if count <= max_points or count == previous:  # fits, or every tile is one voxel already
            break
        level, previous = level + 1, count
    if not sets:
        return np.zeros((0, 3), np.float32)
    return voxel_centres(np.concatenate(sets), voxel_m * 2**level)[:max_points]


def tile_index(tiles: Mapping[str, str], ns: str, config: Ros2OutputConfig, stamp_ns: int, version: int):
    """diagnostic_msgs/msg/DiagnosticStatus: level OK, name "<ns>/<tiles_topic>", message
    "bundle v<version>: <n> tiles", one KeyValue per tile (key: its absolute topic, value: its
    content hash), sorted by topic: what a ROS 2 node needs to subscribe to every tile."""
    status = _t(DIAGNOSTIC_STATUS)
    key_value = _t("diagnostic_msgs/msg/KeyValue")
    del stamp_ns  # DiagnosticStatus has no header; the tiles' own headers carry the stamp
    values = sorted((tile_topic(ns, config, k), h) for k, h in tiles.items())
    return status(
        level=status.OK,
        name=topic_name(ns, config.tiles_topic),
        message=f"bundle v{version}: {len(values)} tiles",
        hardware_id="",
        values=[key_value(key=k, value=v) for k, v in values],
    )


class TiledMapOutput:
    """The map as per-tile clouds that follow what changed (state: the content hash last put
    on each tile topic, and each tile's overview voxels by hash).

    `messages()` returns, for one planned version, a cloud for every tile whose hash differs
    from the one last returned for its key (all tiles the first time), an empty cloud for every
    tile the version no longer has, and, when any of those exist, the index and (with
    `config.overview`) the overview. A version in which no tile changed returns nothing.
    The state moves on at `commit()`, once the messages are out: after a failed put the same
    tiles are returned again for the next version."""

    def __init__(self, config: Ros2OutputConfig):
        self.config = config
        self.published: dict[str, str] = {}  # tile key -> content hash last put on its topic
        self._voxels: dict[str, tuple[str, dict[int, np.ndarray]]] = {}  # tile key -> (hash, level -> overview voxels)
        self._pending: dict[str, str] | None = None

    def messages(self, inspector_id: str, tiles: Sequence[TileCloud], stamp_ns: int, version: int) -> list[RosMessage]:
        config = self.config
        _check_topics_differ(config)
        ns, frame = output_namespace(inspector_id, config), config.frame_id
        current = {t.tile_key: t for t in tiles}
        if len(current) != len(tiles):
            raise ValueError("the version names a tile twice")
        changed = [t for t in tiles if self.published.get(t.tile_key) != t.content_hash]
        removed = sorted(k for k in self.published if k not in current)
        if not changed and not removed:
            return []
        out = [
            RosMessage(tile_topic(ns, config, t.tile_key), POINT_CLOUD2, point_cloud(t.points, frame, stamp_ns))
            for t in changed
        ]
        out += [
            RosMessage(tile_topic(ns, config, k), POINT_CLOUD2, point_cloud(np.zeros((0, 3)), frame, stamp_ns))
            for k in removed
        ]
        published = {k: t.content_hash for k, t in current.items()}
        out.append(
            RosMessage(
                topic_name(ns, config.tiles_index_topic),
                DIAGNOSTIC_STATUS,
                tile_index(published, ns, config, stamp_ns, version),
            )
        )
        if config.overview:
            for t in tiles:  # voxelised once per tile version (and level)
                if self._voxels.get(t.tile_key, ("", {}))[0] != t.content_hash:
                    self._voxels[t.tile_key] = (t.content_hash, {0: voxel_centres(t.points, config.overview_voxel_m)})
            for k in [k for k in self._voxels if k not in current]:
                del self._voxels[k]
            keys = sorted(current)
            overview = overview_points(
                lambda level: [self._tile_voxels(k, level) for k in keys],
                config.overview_voxel_m,
                config.overview_max_points,
            )
            out.append(
                RosMessage(topic_name(ns, config.overview_topic), POINT_CLOUD2, point_cloud(overview, frame, stamp_ns))
            )
        self._pending = published
        return out

    def _tile_voxels(self, tile_key: str, level: int) -> np.ndarray:
        """A tile's overview voxel centres at `overview_voxel_m * 2**level`, from the level below
        (the grids nest, so that is the same as from its points), cached with its hash."""
        levels = self._voxels[tile_key][1]
        if level not in levels:
            levels[level] = voxel_centres(
                self._tile_voxels(tile_key, level - 1), self.config.overview_voxel_m * 2**level
            )
        return levels[level]

    def commit(self) -> None:
        """The messages of the last `messages()` call are out: their hashes are what the topics hold."""
        if self._pending is not None:
            self.published, self._pending = self._pending, None
