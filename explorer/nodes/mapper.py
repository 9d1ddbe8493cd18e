"""`explorer node map`: the Zenoh shell of the map node's core (`explorer.nodes.map_core`,
Track + Model + Plan on the scans the perceive node puts).

Subscribes to `.../cloud` and `.../odom` (advanced subscribers with history and heartbeat
recovery: perceive caches its last `nodes.scan_cache_frames` scans, so a restarted map node gets
back the scans after its checkpoint and those put while it was down; anything older than the
cache is lost, counted `scans_lost` from the gap in seq), decodes them (a broken or forged
message is counted and dropped, `decode_counted`) into a bounded inbox, and hands each to
`MapCore.take` on its own loop; the core's `Put`s go out on the map and scene-graph publishers
(advanced, cache of one), its `Ask`s to perceive's scan archive. A handover node that missed a
delta, or restarted, asks the `<robot>/map/tiles` queryable for the tiles it lacks (or for all of
them): `MapCore.answer_tiles`. The stats queryable serves `MapCore.status()`.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

from explorer import channels
from explorer.config import MissionConfig
from explorer.handover.tiles import TileError
from explorer.node_stats import decode_counted
from explorer.nodes.common import node_session
from explorer.nodes.map_core import MapCore
from explorer.nodes.outputs import Ask, Output
from schema import codec
from schema.messages import AugmentedCloud, Odometry

log = logging.getLogger(__name__)


def _envelope_seq(blob: bytes) -> int:
    """The seq an AugmentedCloud's envelope claims, without decoding it (-1 when unreadable)."""
    try:
        tree = codec.unpack_tree(blob)
        seq = tree.get("seq") if isinstance(tree, dict) and tree.get("kind") == AugmentedCloud.KIND else None
    except Exception:  # noqa: BLE001 - whatever the bytes are, they are only not a seq
        return -1
    return seq if isinstance(seq, int) and 0 <= seq < 2**63 else -1


class MapNode:
    def __init__(self, config: MissionConfig):
        self.config = config
        self.core = MapCore(config)
        self.stats = self.core.stats
        # (seq, message, envelope stamp) decoded on zenoh's threads, taken by the loop in run().
        self.inbox: queue.Queue = queue.Queue()
        # Clouds in the inbox, bounded: a map node that falls behind must not queue scans (and
        # memory, and latency) without end; odometry (~330 B) is not counted.
        self.inbox_room = threading.Semaphore(config.nodes.map_inbox_scans)

    def on_cloud(self, key: str, blob: bytes) -> None:
        if not self.inbox_room.acquire(blocking=False):
            # Dropped undecoded; its seq (read from the envelope alone) marks a gap to ask
            # perceive's archive for once there is room, even when no later scan comes.
            self.stats.count_error("inbox_full")
            self.core.saw(_envelope_seq(blob))
            return
        decoded = decode_counted(blob, AugmentedCloud, self.stats, key=key)
        if decoded is None:
            self.inbox_room.release()
            return
        # perceive stamps a scan's envelope with the frame's arrival there (wall clock)
        self.inbox.put((decoded.envelope.seq, decoded.message, decoded.envelope.stamp_ns))

    def on_odom(self, key: str, blob: bytes) -> None:
        decoded = decode_counted(blob, Odometry, self.stats, key=key)
        if decoded is not None:
            self.inbox.put((decoded.envelope.seq, decoded.message, None))

    def on_archived(self, reply) -> None:
        """An answer of perceive's ScanArchive: `.../scans/<seq>/cloud` or `/odom`."""
        if reply.ok is not None:
            key = str(reply.ok.key_expr)
            (self.on_cloud if key.endswith("/cloud") else self.on_odom)(key, reply.ok.payload.to_bytes())

    def on_tiles_query(self, query, key: str) -> None:
        try:
            message = self.core.answer_tiles(query.payload.to_bytes() if query.payload is not None else b"")
            blob = codec.encode(
                message,
                mission_id=self.config.mission_id,
                sender=self.config.robot_id,
                seq=self.core.graph_version,
                stamp_ns=time.time_ns(),
            )
        except (TileError, ValueError) as exc:  # a bad question must not stop the node
            self.stats.count_error(f"tiles_query_{type(exc).__name__}")
            query.reply_err(str(exc).encode())
            return
        channels.reply(query, channels.channel("map_tiles"), key, blob)
        self.stats.count_out(len(blob))

    def run(self, stop: threading.Event) -> None:
        core = self.core
        status = lambda: core.status(inbox=self.inbox.qsize())  # noqa: E731
        with node_session(self.config, "map", "client", self.stats, status) as (session, keys):
            robot = self.config.robot_id
            # Map and graph BLOCK and keep their last sample in a cache; scans are recovered from
            # perceive's cache by periodic queries (QoS and why: the channel table).
            publishers = {
                name: channels.publisher(session, channels.channel(name), keys, robot=robot)
                for name in ("map", "scene_graph")
            }
            tiles_key = keys.map_tiles(robot)
            tiles_queryable = channels.queryable(
                session,
                channels.channel("map_tiles"),
                keys,
                lambda query: self.on_tiles_query(query, tiles_key),
                robot=robot,
            )
            subs = [
                channels.subscriber(
                    session,
                    channels.channel(name),
                    keys,
                    lambda sample, on=on: on(str(sample.key_expr), sample.payload.to_bytes()),
                    config=self.config,
                    robot=robot,
                )
                for name, on in (("cloud", self.on_cloud), ("odom", self.on_odom))
            ]

            def send(outputs: list[Output]) -> None:
                for out in outputs:
                    if isinstance(out, Ask):
                        channels.get(
                            session,
                            channels.channel(out.channel),
                            keys,
                            handler=self.on_archived,
                            robot=robot,
                            **out.fields,
                        )
                        continue
                    blob = codec.encode(
                        out.message,
                        mission_id=self.config.mission_id,
                        sender=robot,
                        seq=out.seq,
                        stamp_ns=time.time_ns(),
                    )
                    publishers[out.channel].put(blob)
                    self.stats.count_out(len(blob))

            send(core.start())
            while not stop.is_set():
                try:
                    seq, message, sent_ns = self.inbox.get(timeout=0.2)
                except queue.Empty:
                    send(core.tick())  # a gap that waited long enough, an idle flush
                    continue
                if isinstance(message, AugmentedCloud):
                    self.inbox_room.release()
                send(core.take(seq, message, sent_ns=sent_ns, more_waiting=not self.inbox.empty()))
            core.save()
            for declaration in (*subs, tiles_queryable, *publishers.values()):
                declaration.undeclare()
