"""The Inspector's ROS 2 outputs at the edges: latched Zenoh publishers and an MCAP rosbag2 export.

`Ros2Publisher` puts each message's CDR bytes on the key zenoh-bridge-ros2dds maps its topic to
(`inspector/standoff_poses` for `/inspector/standoff_poses`), from a Zenoh session of its own
(`inspector.ros2.connect` / `listen`; never the handover link to the Explorer). Each key, each
map tile's included, has an advanced publisher with a cache of one sample and publisher
detection: a subscriber that joins late with history (an advanced subscriber, as the bridge
declares for a TRANSIENT_LOCAL reader) gets the latest message of each, like a latched topic;
so a late joiner gets the current map tile by tile while nothing is put again. The map goes
through `publish_map`, which puts only the tiles whose content hash changed.

`export_bag` writes the plan, markers and map of an Inspector's output folder (plan.json,
bundle.json, map.pcd, chunks/, config.yaml) as a rosbag2 in MCAP storage (the map as the live
output has it: each tile's cloud once, the index, the overview): one message per topic, stamped
with the bundle's creation time, each topic offering TRANSIENT_LOCAL / KEEP_LAST 1 / RELIABLE
QoS, so `ros2 bag play` republishes them latched; Foxglove opens the .mcap file directly.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import numpy as np

from explorer import channels
from explorer.config import Ros2OutputConfig, load_config
from explorer.pcd import read_pcd
from explorer.transport import connect_retry, open_session
from inspector_stub.ros2_out import RosMessage, TileCloud, TiledMapOutput, plan_messages, typestore
from schema.messages import HandoverBundle, StandoffPlan

log = logging.getLogger(__name__)


class Ros2Publisher:
    """Latched publishers of the Inspector's ROS 2 outputs on their own Zenoh session (peer)."""

    def __init__(self, config: Ros2OutputConfig):
        self.config = config
        self.session = open_session(
            mode="peer",
            connect=list(config.connect),
            listen=list(config.listen),
            extra_json5=connect_retry(),
        )
        self._publishers: dict[str, object] = {}
        self._lock = threading.Lock()
        self.published = 0
        self.bytes_out = 0
        self.tiled_map = TiledMapOutput(config)
        self.map_bytes_out = 0  # tile clouds, index and overview
        self.tiles_published = 0
        log.info("ROS 2 outputs on Zenoh (connect %s, listen %s)", config.connect, config.listen)

    def _publisher(self, key: str):
        # latched (cache 1) and BLOCK: a latched message is never dropped for speed (the channel table)
        if key not in self._publishers:
            self._publishers[key] = channels.publisher(self.session, channels.channel("ros_output"), key=key)
        return self._publishers[key]

    def publish(self, messages: list[RosMessage]) -> int:
        """Put every message (CDR) on its key; returns the bytes put."""
        total = 0
        with self._lock:
            for message in messages:
                blob = message.cdr()
                self._publisher(message.key).put(blob)
                total += len(blob)
                self.published += 1
                self.bytes_out += len(blob)
        return total

    def publish_map(self, inspector_id: str, tiles: list[TileCloud], stamp_ns: int, version: int) -> int:
        """Put the tile clouds that changed since the last call (and the index and overview when
        any did; nothing when none did). Returns the bytes put; counted as map bytes."""
        messages = self.tiled_map.messages(inspector_id, tiles, stamp_ns, version)
        total = self.publish_map_messages(messages)
        self.tiled_map.commit()
        return total

    def publish_map_messages(self, messages: list[RosMessage]) -> int:
        """Put map messages (tile clouds, index, overview; a fleet's per Explorer), counted as map bytes."""
        total = self.publish(messages)
        with self._lock:
            self.map_bytes_out += total
            self.tiles_published += sum(1 for m in messages if self._is_tile(m.key))
        return total

    def _is_tile(self, key: str) -> bool:
        # `<tiles_topic>/t_*`, or a fleet's `<tiles_topic>/<explorer>/t_*` (inspector_stub/fleet_ros2.py)
        head, _, tail = ("/" + key).partition(f"/{self.config.tiles_topic}/")
        return bool(_) and (tail.startswith("t_") or "/t_" in tail)

    def stats(self) -> dict:
        with self._lock:
            return {
                "published": self.published,
                "bytes_out": self.bytes_out,
                "map_bytes_out": self.map_bytes_out,
                "tiles_published": self.tiles_published,
                # the tile topics by count: a list of them would grow the stats with the map
                "topics": sorted("/" + k for k in self._publishers if not self._is_tile(k)),
                "tile_topics": sum(1 for k in self._publishers if self._is_tile(k)),
            }

    def close(self) -> None:
        with self._lock:
            for publisher in self._publishers.values():
                publisher.undeclare()
            self._publishers.clear()
            self.session.close()


def read_output_folder(out: Path) -> tuple[StandoffPlan, HandoverBundle, np.ndarray]:
    """An Inspector's output folder -> (plan, bundle it was made from, map (N, 3) float32)."""
    out = Path(out)
    for name in ("plan.json", "bundle.json", "map.pcd"):
        if not (out / name).is_file():
            raise FileNotFoundError(
                f"{out / name} does not exist: not an `inspector listen` output folder, or no version planned yet"
            )
    plan = StandoffPlan.model_validate_json((out / "plan.json").read_text())
    bundle = HandoverBundle.model_validate_json((out / "bundle.json").read_text())
    if plan.bundle_version != bundle.bundle_version:
        raise ValueError(
            f"{out}: plan.json is of version {plan.bundle_version}, bundle.json of {bundle.bundle_version}"
        )
    columns = read_pcd(out / "map.pcd")
    points = np.stack([columns["x"], columns["y"], columns["z"]], axis=1).astype(np.float32)
    return plan, bundle, points


def output_config(out: Path, overrides: list[str] | None = None) -> Ros2OutputConfig:
    """The ROS 2 settings the folder's plan was published with (OUT/config.yaml), with overrides."""
    path = Path(out) / "config.yaml"
    return load_config(path if path.is_file() else None, overrides).inspector.ros2


def latched_qos():
    """TRANSIENT_LOCAL, KEEP_LAST 1, RELIABLE: what a latched publisher offers."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    never = QosTime(sec=0, nsec=0)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=1,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL,
        deadline=never,
        lifespan=never,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=never,
        avoid_ros_namespace_conventions=False,
    )


def write_bag(messages: list[RosMessage], bag: Path, stamp_ns: int) -> Path:
    """A rosbag2 folder at `bag` (must not exist) in MCAP storage, metadata version 8, one
    connection per message with latched QoS, each message logged at `stamp_ns`. Returns the
    .mcap file's path."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    writer = Writer(Path(bag), version=8, storage_plugin=StoragePlugin.MCAP)
    with writer:
        for message in messages:
            connection = writer.add_connection(
                message.topic, message.msgtype, typestore=typestore(), offered_qos_profiles=[latched_qos()]
            )
            writer.write(connection, int(stamp_ns), message.cdr())
    return writer.storage.path if writer.storage is not None else Path(bag) / f"{Path(bag).name}.mcap"


def output_tiles(out: Path, bundle: HandoverBundle, points: np.ndarray) -> list[TileCloud]:
    """The folder's map as the bundle's tiles: decoded from OUT/chunks (each hash re-checked),
    and checked against OUT/map.pcd, which is those tiles concatenated in bundle order."""
    from explorer.handover.chunk_store import ChunkStore
    from inspector_stub.map_tiles import decode_map_tiles, join_tiles

    store = ChunkStore(Path(out) / "chunks")
    missing = [t.tile_key for t in bundle.tiles if not store.has(t.content_hash)]
    if missing:
        raise FileNotFoundError(f"{out}/chunks lacks the chunks of tiles {missing[:5]} ({len(missing)} in all)")
    tiles = decode_map_tiles(bundle, store)
    if not np.array_equal(join_tiles(tiles), points):
        raise ValueError(f"{out}: map.pcd is not the bundle's tiles (another version's map?)")
    return tiles


def export_bag(out: Path, bag: Path, overrides: list[str] | None = None) -> dict:
    """`inspector export --ros2-bag`: the folder's plan and markers, and its map as the tiled
    output (each tile's cloud once, the index, the overview; the whole map as one cloud too
    only with `whole_map`), as an MCAP rosbag2."""
    plan, bundle, points = read_output_folder(out)
    config = output_config(out, overrides)
    tiles = output_tiles(out, bundle, points)
    messages = plan_messages(plan, bundle.polygons, points, config, bundle.created_ns)
    map_messages = TiledMapOutput(config).messages(plan.inspector_id, tiles, bundle.created_ns, bundle.bundle_version)
    mcap = write_bag(messages + map_messages, bag, bundle.created_ns)
    return {
        "bag": str(bag),
        "mcap": str(mcap),
        "bundle_version": plan.bundle_version,
        "topics": {m.topic: m.msgtype for m in messages + map_messages},
        "targets": len(plan.targets),
        "map_points": len(points),
        "tiles": len(tiles),
    }
