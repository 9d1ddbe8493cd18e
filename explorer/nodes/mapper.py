"""`explorer node map`: Track + Model + Plan on the scans the perceive node puts.

Subscribes to `.../cloud` and `.../odom`, pairs them by stamp, integrates each scan once (a
scan no newer than the last one integrated is a repeat, counted and skipped), checkpoints the
persistent map every `track.checkpoint_every_frames` scans to `nodes.state_dir/map/checkpoint/`
(incrementally: the tiles and deposit boxes changed since the last save, `explorer.map_checkpoint`) and
restores it on start. Clouds and odometry come through advanced subscribers with history and
heartbeat recovery: perceive caches its last `nodes.scan_cache_frames` scans, so a restarted map
node gets back the scans after its checkpoint and those put while it was down (the cache is the
loss bound; anything older than the cache is lost, counted as `scans_lost` from the gap in seq).
Every scan is validated before it touches the map (`Mapping.check_scan`): a broken one is
counted under its error and skipped, the map unchanged. After `nodes.publish_every_frames` new scans, or `nodes.idle_flush_s`
after the last one when something changed, it puts the map's tiles changed since its previous
publish (`MapTiles`: the manifest of every tile with its revision, the points of the changed
ones; the first publish after a (re)start is a full snapshot) and then the scene graph
(`SceneGraph`, polygons inside), both with the same seq, on advanced publishers with a cache of
one. A handover node that missed a delta, or restarted, asks the `<robot>/map/tiles` queryable
for the tiles it lacks (or for all of them).
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from explorer import channels, map_checkpoint
from explorer.config import MissionConfig
from explorer.files import write_atomic
from explorer.handover.tiles import TileError, TileKey, key_from_str, key_to_str
from explorer.keyframes import LatencyWindow
from explorer.locate.project import AUGMENTED_CLOUD_DTYPE
from explorer.map_checkpoint import CHECKPOINT_DIR, config_digest
from explorer.node_stats import NodeStats, decode_counted
from explorer.nodes.common import node_session
from explorer.pipeline import Mapping, PerceivedScan, PipelineError, to_schema
from schema import codec
from schema.messages import AugmentedCloud, MapTileEntry, MapTilePoints, MapTiles, Odometry

log = logging.getLogger(__name__)


def _envelope_seq(blob: bytes) -> int:
    """The seq an AugmentedCloud's envelope claims, without decoding it (-1 when unreadable)."""
    try:
        tree = codec.unpack_tree(blob)
        seq = tree.get("seq") if isinstance(tree, dict) and tree.get("kind") == AugmentedCloud.KIND else None
    except Exception:  # noqa: BLE001 - whatever the bytes are, they are only not a seq
        return -1
    return seq if isinstance(seq, int) and 0 <= seq < 2**63 else -1


def scan_from_messages(cloud: AugmentedCloud, odom: Odometry, index: int) -> PerceivedScan:
    full = np.zeros(len(cloud.xyz), AUGMENTED_CLOUD_DTYPE)
    full["x"], full["y"], full["z"] = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
    full["c"], full["L"], full["S"], full["rgb"] = cloud.confidence, cloud.label, cloud.instance, cloud.rgb
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(odom.orientation_xyzw).as_matrix()
    T[:3, 3] = odom.position
    # Fig. 5a samples: no ground truth reaches the map node, so "mineral" means labelled here.
    samples = np.stack([cloud.confidence, cloud.label > 0], axis=1).astype(np.float64)[cloud.in_image]
    return PerceivedScan(
        index, cloud.stamp_ns, T, full, cloud.in_image.copy(), samples[:: max(1, len(samples) // 2000)], {}
    )


class MapNode:
    def __init__(self, config: MissionConfig):
        self.config = config
        self.stats = NodeStats("map")
        self.mapping = Mapping(config, config.nodes.map_voxel_m)
        self.state_dir = config.nodes.state_dir / "map"
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.checkpoint = self.state_dir / CHECKPOINT_DIR
        self.checkpoint_bytes = 0  # written by this process's saves (incremental: new voxels, changed boxes)
        self.last_checkpoint = None  # the last save's map_checkpoint.CheckpointWrite
        self.checkpoint_saves = 0
        self.digest = config_digest(config)
        self.last_stamp = -1
        # Graph versions keep counting across restarts, so the handover node's view stays monotonic.
        self.graph_version = 0
        self.published_at_frame = -1
        self.last_seq = -1  # perceive's envelope seq (its frame index) of the last scan integrated
        self.version_file = self.state_dir / "graph_version"
        restored = map_checkpoint.load(self.checkpoint, self.mapping, self.digest)
        if restored is not None:
            self.last_stamp = int(restored.get("last_stamp_ns", -1))
            self.last_seq = int(restored.get("last_seq", -1))
            self.graph_version = int(restored.get("graph_version", 0))
            log.info(
                "map restored from %s: %d scans, %d boxes",
                self.checkpoint,
                self.mapping.frames_done,
                len(self.mapping.deposit_map),
            )
        # Versions published after the last checkpoint must not be reused (the handover node pairs
        # a graph with the map of the same version), so the counter has its own file.
        if self.version_file.exists():
            try:
                self.graph_version = max(self.graph_version, int(self.version_file.read_text()))
            except ValueError:
                log.warning("ignoring unreadable %s", self.version_file)
        self.scans_lost = 0
        # Sensor-to-map latency: a scan's arrival at perceive to its integration here, seconds.
        self.latency = LatencyWindow()
        self.scan_seconds = LatencyWindow()  # Track + geometry map per integrated scan (bench/scale.py)
        self._arrived_ns: dict[int, int] = {}  # scan stamp -> arrival at perceive, until integrated
        self.seen_seq = -1  # newest cloud seq received, integrated or not (perceive lingers on it)
        self.inbox: queue.Queue = queue.Queue()
        # Clouds in the inbox, bounded: a map node that falls behind must not queue scans (and
        # memory, and latency) without end; odometry (~330 B) is not counted.
        self.inbox_room = threading.Semaphore(config.nodes.map_inbox_scans)
        # stamp -> (arrival, seq, message, arrival on the idle clock)
        self._clouds: dict[int, tuple[float, int, AugmentedCloud, float]] = {}
        self._odoms: dict[int, tuple[float, int, Odometry, float]] = {}
        # Seconds spent integrating: a half waiting for its partner is late only by the time the
        # node was free to receive it (after a restart the cache's clouds can arrive a minute
        # before their odometry, queued behind a slow catch-up: not lost, just not taken yet).
        self._busy_s = 0.0
        self._ready: dict[int, tuple[float, AugmentedCloud, Odometry]] = {}  # seq -> paired scan
        self.unpaired_s = max(5.0, 2 * config.nodes.gap_wait_s)
        self.ask_archive: Callable[[int], None] | None = None  # set by run(): query perceive's ScanArchive
        self._asked_at = -1e9
        # Tile revisions as of the last publish: None until the first one, which is then a full
        # snapshot (a restarted map node does not know what the handover node holds). Revisions
        # restored from the checkpoint may repeat ones a crashed run published for other points,
        # so every start is a new epoch.
        self._published_revisions: dict[TileKey, int] | None = None
        self.map_epoch = time.time_ns()
        self.tiles_sent = 0  # tiles whose points went out in deltas (the queryable's answers apart)
        # The tiles queryable answers on a zenoh thread: integration and answers take turns.
        self._map_lock = threading.Lock()

    def on_cloud(self, sample) -> None:
        blob = sample.payload.to_bytes()
        if not self.inbox_room.acquire(blocking=False):
            # Dropped undecoded; its seq (read from the envelope alone) marks a gap to ask
            # perceive's archive for once there is room, even when no later scan comes.
            self.stats.count_error("inbox_full")
            self.seen_seq = max(self.seen_seq, _envelope_seq(blob))
            return
        decoded = decode_counted(blob, AugmentedCloud, self.stats, key=str(sample.key_expr))
        if decoded is None:
            self.inbox_room.release()
            return
        # perceive stamps a scan's envelope with the frame's arrival there (wall clock)
        self._arrived_ns[decoded.message.stamp_ns] = decoded.envelope.stamp_ns
        self.inbox.put((decoded.envelope.seq, decoded.message))

    def on_odom(self, sample) -> None:
        decoded = decode_counted(sample.payload.to_bytes(), Odometry, self.stats, key=str(sample.key_expr))
        if decoded is not None:
            self.inbox.put((decoded.envelope.seq, decoded.message))

    def offer(
        self,
        item: tuple[int, AugmentedCloud | Odometry],
        now: float | None = None,
        after: Callable[[], None] | None = None,
    ) -> int:
        """One decoded (seq, cloud or odometry) message in; integrates what is ready, in
        perceive's order, calling `after()` after each scan. Returns how many were integrated."""
        now = time.monotonic() if now is None else now
        self._take(item, now)
        return self.drain(now, after)

    def _take(self, item, now: float) -> None:
        """Pair clouds and odometry by stamp into the ready buffer (keyed by perceive's seq)."""
        seq, message = item
        is_cloud = isinstance(message, AugmentedCloud)
        if is_cloud:
            self.seen_seq = max(self.seen_seq, seq)
        if message.stamp_ns <= self.last_stamp:
            # A scan the map already holds (replayed from perceive's cache after a restart) or a
            # stamp going backwards: never integrated twice, never out of order.
            if is_cloud:
                self.stats.count_error("stale_scan")
                if seq > self.last_seq and self.last_seq >= 0:
                    self.last_seq = seq  # seen and refused: not a gap to wait for
            return
        table = self._clouds if is_cloud else self._odoms
        idle_clock = now - self._busy_s
        table[message.stamp_ns] = (now, seq, message, idle_clock)
        stamp = message.stamp_ns
        if stamp in self._clouds and stamp in self._odoms:
            (arrived, seq, cloud, _), (_, _, odom, _) = self._clouds.pop(stamp), self._odoms.pop(stamp)
            self._ready[seq] = (arrived, cloud, odom)
        # Halves whose partner did not come in time are dropped, counted. Not "older than the
        # last pair": after a restart, recovered scans arrive after newer live ones.
        for table in (self._clouds, self._odoms):
            for t in [t for t, (_, _, _, idle) in table.items() if idle_clock - idle > self.unpaired_s]:
                del table[t]
                self.stats.count_error("unpaired")

    def drain(self, now: float | None = None, after: Callable[[], None] | None = None) -> int:
        """Integrate ready scans in seq order. A gap in perceive's numbering waits up to
        `nodes.gap_wait_s` for the missing scans (recovered from perceive's cache after a
        restart, or by heartbeat recovery), then goes on without them and counts them lost."""
        now = time.monotonic() if now is None else now
        integrated = 0
        if not self._ready and self.last_seq >= 0 and self.seen_seq > self.last_seq and self.inbox.empty():
            # clouds dropped at a full inbox (those here waiting for their odometry are not missing)
            waiting = {seq for _, seq, _, _ in list(self._clouds.values())}
            self._ask_for([s for s in range(self.last_seq + 1, self.seen_seq + 1) if s not in waiting], now)
        while self._ready:
            seq = min(self._ready)
            arrived, cloud, odom = self._ready[seq]
            if self.last_seq >= 0 and seq > self.last_seq + 1 and now - arrived < self.config.nodes.gap_wait_s:
                self._ask_for(range(self.last_seq + 1, seq), now)
                break
            del self._ready[seq]
            t0 = time.monotonic()
            if self._integrate(seq, cloud, odom):
                integrated += 1
                if after is not None:
                    after()  # checkpoint, publish: busy too
            self._busy_s += time.monotonic() - t0
        return integrated

    def _ask_for(self, missing: Sequence[int], now: float) -> None:
        """Ask perceive's archive for the scans of a gap, again every second while it stays open
        (an answer lost under load is asked for again; at most one scan cache's worth)."""
        if self.ask_archive is None or now - self._asked_at < 1.0:
            return
        self._asked_at = now
        for seq in list(missing)[-max(1, self.config.nodes.scan_cache_frames) :]:
            if seq not in self._ready:
                self.ask_archive(seq)

    def on_archived(self, reply) -> None:
        """An answer of perceive's ScanArchive: `.../scans/<seq>/cloud` or `/odom`."""
        if reply.ok is not None:
            (self.on_cloud if str(reply.ok.key_expr).endswith("/cloud") else self.on_odom)(reply.ok)

    def _integrate(self, seq: int, cloud: AugmentedCloud, odom: Odometry) -> bool:
        if seq <= self.last_seq:
            self.last_seq = seq - 1  # perceive restarted: it numbers from 0 again
            self.seen_seq = seq
        gap = seq - self.last_seq - 1 if self.last_seq >= 0 else 0
        self.last_seq = seq
        if cloud.stamp_ns <= self.last_stamp:  # came after the gap wait let newer scans in
            self.stats.count_error("stale_scan")
            return False
        try:
            if cloud.prompts and cloud.prompts != self.mapping.prompts:
                raise PipelineError(
                    f"scan at {cloud.stamp_ns}: prompts {cloud.prompts} are not the map's {self.mapping.prompts}; labels would mean other minerals"
                )
            if cloud.segmenter and self.mapping.segmenter and cloud.segmenter != self.mapping.segmenter:
                raise PipelineError(
                    f"scan at {cloud.stamp_ns}: labelled by {cloud.segmenter!r}, the map by {self.mapping.segmenter!r}; one map, one segmenter"
                )
            scan = scan_from_messages(cloud, odom, self.mapping.frames_done)
            t0 = time.perf_counter()
            with self._map_lock:
                self.mapping.integrate(scan)
            self.scan_seconds.add(time.perf_counter() - t0)
        except (PipelineError, ValueError) as exc:  # checked before any change: the map is intact
            self.stats.count_error(type(exc).__name__)
            log.warning("scan seq %d at %d skipped: %s", seq, cloud.stamp_ns, exc)
            return False
        self.scans_lost += gap  # perceive numbers its frames; these never arrived
        arrived = self._arrived_ns.pop(cloud.stamp_ns, None)
        if arrived is not None:
            self.latency.add((time.time_ns() - arrived) * 1e-9)
        # on_cloud adds to _arrived_ns from Zenoh's thread: iterate a snapshot (list() of a dict
        # is one C call under the GIL; a Python-level loop over the dict itself raised "dictionary
        # changed size during iteration" and killed the node under a backlog, bench/live.py)
        for stamp in [t for t in list(self._arrived_ns) if t <= cloud.stamp_ns]:  # refused or repeated scans
            self._arrived_ns.pop(stamp, None)
        self.mapping.segmenter = self.mapping.segmenter or cloud.segmenter
        self.last_stamp = scan.stamp_ns
        return True

    def save(self) -> None:
        written = map_checkpoint.save(
            self.checkpoint,
            self.mapping,
            self.digest,
            {"last_stamp_ns": self.last_stamp, "last_seq": self.last_seq, "graph_version": self.graph_version},
        )
        self.checkpoint_bytes += written.bytes_written
        self.last_checkpoint = written
        self.checkpoint_saves += 1

    def tiles_message(self, send: list[TileKey] | None) -> MapTiles:
        """The map as `MapTiles`: the manifest of every tile and the points of the tiles in
        `send` (None: every tile, a snapshot). Costs the manifest (one row per tile) plus the
        points sent."""
        world = self.mapping.world_map
        revisions = dict(world.revisions)
        manifest = [
            MapTileEntry(tile_key=key_to_str(t), revision=r, n_points=len(world.tile_keys(t)))
            for t, r in sorted(revisions.items())
        ]
        keys = sorted(revisions) if send is None else sorted(t for t in set(send) if t in revisions)
        tiles = [MapTilePoints(tile_key=key_to_str(t), revision=revisions[t], xyz=world.tile_points(t)) for t in keys]
        return MapTiles(
            stamp_ns=time.time_ns(),
            voxel_m=self.config.nodes.map_voxel_m,
            tile_size_m=world.tile_size_m,
            frames=self.mapping.frames_done,
            map_epoch=self.map_epoch,
            snapshot=send is None,
            manifest=manifest,
            tiles=tiles,
        )

    def publish(self, map_pub, graph_pub) -> None:
        try:
            polygons = self.mapping.polygons()
            graph = self.mapping.scene_graph(polygons, mine_id=self.config.mission_id)
            scene_graph, _ = to_schema(graph, self.mapping)
        except ValueError as exc:  # Model or Plan refusing this map: keep mapping, retry later
            self.stats.count_error(f"publish_{type(exc).__name__}")
            log.exception("no graph from %d scans: %s", self.mapping.frames_done, exc)
            self.published_at_frame = self.mapping.frames_done
            return
        world = self.mapping.world_map
        changed = None if self._published_revisions is None else world.changed_since(self._published_revisions)
        map_msg = self.tiles_message(changed)
        self.graph_version += 1
        write_atomic(self.version_file, str(self.graph_version).encode())
        for pub, message in ((map_pub, map_msg), (graph_pub, scene_graph)):
            blob = codec.encode(
                message,
                mission_id=self.config.mission_id,
                sender=self.config.robot_id,
                seq=self.graph_version,
                stamp_ns=time.time_ns(),
            )
            pub.put(blob)
            self.stats.count_out(len(blob))
        self._published_revisions = dict(world.revisions)
        self.tiles_sent += len(map_msg.tiles)
        self.published_at_frame = self.mapping.frames_done
        log.info(
            "published graph %d: %d deposits, %d areas, map %d tiles (%s %d, %d points) after %d scans",
            self.graph_version,
            len(scene_graph.deposits),
            len(scene_graph.areas),
            len(map_msg.manifest),
            "snapshot of" if map_msg.snapshot else "changed",
            len(map_msg.tiles),
            sum(len(t.xyz) for t in map_msg.tiles),
            self.mapping.frames_done,
        )

    def answer_tiles(self, payload: bytes) -> MapTiles:
        """The tiles queryable's answer: the current points of the tiles named in `payload`
        (comma-separated 'i_j_k'; unknown tiles are left out), or a snapshot of every tile when
        it names none. TileError for a name that is not a tile key."""
        text = payload.decode("ascii", errors="replace").strip()
        named = [key_from_str(k) for k in text.split(",")] if text else None
        with self._map_lock:
            return self.tiles_message(named)

    def on_tiles_query(self, query, key: str) -> None:
        try:
            message = self.answer_tiles(query.payload.to_bytes() if query.payload is not None else b"")
            blob = codec.encode(
                message,
                mission_id=self.config.mission_id,
                sender=self.config.robot_id,
                seq=self.graph_version,
                stamp_ns=time.time_ns(),
            )
        except (TileError, ValueError) as exc:  # a bad question must not stop the node
            self.stats.count_error(f"tiles_query_{type(exc).__name__}")
            query.reply_err(str(exc).encode())
            return
        channels.reply(query, channels.channel("map_tiles"), key, blob)
        self.stats.count_out(len(blob))

    def run(self, stop: threading.Event) -> None:
        cfg = self.config.nodes
        every = self.config.track.checkpoint_every_frames
        extra = lambda: {  # noqa: E731
            "frames": self.mapping.frames_done,
            "boxes": len(self.mapping.deposit_map),
            "graph_version": self.graph_version,
            "published_at_frame": self.published_at_frame,
            "inbox": self.inbox.qsize(),
            "last_seq": self.last_seq,
            "last_stamp_ns": self.last_stamp,
            "scans_lost": self.scans_lost,
            "seen_seq": self.seen_seq,
            "pending": len(self._ready),
            "map_points": len(self.mapping.world_map),
            "map_tiles": self.mapping.world_map.n_tiles,
            "checkpoint_saves": self.checkpoint_saves,
            "checkpoint_bytes": self.checkpoint_bytes,
            "stage_ms": {stage: times.summary() for stage, times in list(self.mapping.stage_seconds.items())},
            "latency": self.latency.as_dict(),
            "scan_seconds": self.scan_seconds.as_dict(),
            "tiles_sent": self.tiles_sent,
            "relocalise": dataclasses.asdict(self.mapping.relocalisation),
        }
        with node_session(self.config, "map", "client", self.stats, extra) as (session, keys):
            robot = self.config.robot_id
            # Map and graph BLOCK and keep their last sample in a cache; scans are recovered from
            # perceive's cache by periodic queries (QoS and why: the channel table).
            map_pub, graph_pub = (
                channels.publisher(session, channels.channel(name), keys, robot=robot)
                for name in ("map", "scene_graph")
            )
            tiles_key = keys.map_tiles(robot)
            tiles_queryable = channels.queryable(
                session,
                channels.channel("map_tiles"),
                keys,
                lambda query: self.on_tiles_query(query, tiles_key),
                robot=robot,
            )
            subs = [
                channels.subscriber(session, channels.channel(name), keys, callback, config=self.config, robot=robot)
                for name, callback in (("cloud", self.on_cloud), ("odom", self.on_odom))
            ]
            last_scan = time.monotonic()
            if cfg.scan_cache_frames > 0:
                self.ask_archive = lambda seq: channels.get(
                    session, channels.channel("scan_archive"), keys, handler=self.on_archived, robot=robot, seq=seq
                )

            def after_scan() -> None:
                nonlocal last_scan
                last_scan = time.monotonic()
                if self.mapping.frames_done % every == 0:
                    self.save()
                if self.mapping.frames_done - max(self.published_at_frame, 0) >= cfg.publish_every_frames:
                    self.publish(map_pub, graph_pub)

            if self.mapping.frames_done:
                self.publish(map_pub, graph_pub)  # a restarted mapper re-announces what it holds
            while not stop.is_set():
                try:
                    message = self.inbox.get(timeout=0.2)
                except queue.Empty:
                    self.drain(after=after_scan)  # a gap that waited long enough
                    if (
                        self.mapping.frames_done > max(self.published_at_frame, 0)
                        and time.monotonic() - last_scan > cfg.idle_flush_s
                    ):
                        self.publish(map_pub, graph_pub)
                    continue
                if isinstance(message[1], AugmentedCloud):
                    self.inbox_room.release()
                self.offer(message, after=after_scan)
            self.save()
            for declaration in (*subs, tiles_queryable, graph_pub, map_pub):
                declaration.undeclare()
