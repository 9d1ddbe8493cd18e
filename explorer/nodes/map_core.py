"""The map node's core: Track + Model + Plan on decoded scans, with no Zenoh in it.

`MapCore.take(seq, message)` takes one decoded `AugmentedCloud` or `Odometry` (its envelope's
seq, perceive's frame index), pairs clouds and odometry by stamp, integrates each scan once in
perceive's order (a scan no newer than the last one integrated is a repeat, counted
`stale_scan` and skipped; a gap in the seqs waits up to `nodes.gap_wait_s` for the missing
scans, then goes on and counts them `scans_lost`), checkpoints the map every
`track.checkpoint_every_frames` scans to `nodes.state_dir/map/checkpoint/` and, every
`nodes.publish_every_frames` new scans, returns the map's changed tiles (`MapTiles`) and the
scene graph (`SceneGraph`) to put, with one seq (the graph version). `tick(now)` is the clock:
a gap that waited long enough goes on, and `nodes.idle_flush_s` after the last scan whatever
changed is published. What it returns are `explorer.nodes.outputs` values: `Put` on `map` and
`scene_graph`, `Ask` on `scan_archive` for the seqs of a gap. Its counters and progress are a
typed `MapStatus` (`status()`).

Clocks: `now` (and the `clock` given, default `time.monotonic`) is monotonic seconds; envelope
stamps are wall-clock ns. Threads: `answer_tiles` may run beside `take` (the shell's queryable
runs on a transport thread): the map is read under a lock.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from explorer import map_checkpoint
from explorer.config import MissionConfig
from explorer.files import write_atomic
from explorer.handover.tiles import TileKey, key_from_str, key_to_str
from explorer.keyframes import LatencyWindow
from explorer.locate.project import AUGMENTED_CLOUD_DTYPE
from explorer.map_checkpoint import CHECKPOINT_DIR, config_digest
from explorer.message_memo import MessageMemo
from explorer.nodes.outputs import Ask, Output, Put
from explorer.pipeline import Mapping, PerceivedScan, PipelineError, to_schema
from explorer.status import MapStatus, NodeStats
from schema.messages import AugmentedCloud, MapTileEntry, MapTilePoints, MapTiles, Odometry

log = logging.getLogger(__name__)


def scan_from_messages(cloud: AugmentedCloud, odom: Odometry, index: int) -> PerceivedScan:
    """A cloud and its odometry (same stamp) as the pipeline's scan number `index`: points in
    the LiDAR frame (metres), `T_world_lidar` from the odometry's pose."""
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


class MapCore:
    def __init__(self, config: MissionConfig, clock: Callable[[], float] = time.monotonic):
        self.config = config
        self.clock = clock
        self.stats = NodeStats("map")
        self.mapping = Mapping(config, config.nodes.map_voxel_m)
        # the unchanged deposits' wire messages, kept from one publish to the next (in memory)
        self.messages = MessageMemo()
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
        # ... split by kind: labelled keyframes (points in the image) and geometry-only scans
        self.latency_labelled, self.latency_geometry = LatencyWindow(), LatencyWindow()
        self.scan_seconds = LatencyWindow()  # Track + geometry map per integrated scan (bench/scale.py)
        self._arrived_ns: dict[int, int] = {}  # scan stamp -> arrival at perceive, until integrated
        self.seen_seq = -1  # newest cloud seq received, integrated or not (perceive lingers on it)
        # stamp -> (arrival, seq, message, arrival on the idle clock)
        self._clouds: dict[int, tuple[float, int, AugmentedCloud, float]] = {}
        self._odoms: dict[int, tuple[float, int, Odometry, float]] = {}
        # Seconds spent integrating: a half waiting for its partner is late only by the time the
        # node was free to receive it (after a restart the cache's clouds can arrive a minute
        # before their odometry, queued behind a slow catch-up: not lost, just not taken yet).
        self._busy_s = 0.0
        self._ready: dict[int, tuple[float, AugmentedCloud, Odometry]] = {}  # seq -> paired scan
        self.unpaired_s = max(5.0, 2 * config.nodes.gap_wait_s)
        self._asked_at = -1e9
        self._last_scan_at = clock()  # when the last scan was integrated (idle flush)
        # Tile revisions as of the last publish: None until the first one, which is then a full
        # snapshot (a restarted map node does not know what the handover node holds). Revisions
        # restored from the checkpoint may repeat ones a crashed run published for other points,
        # so every start is a new epoch.
        self._published_revisions: dict[TileKey, int] | None = None
        self.map_epoch = time.time_ns()
        self.tiles_sent = 0  # tiles whose points went out in deltas (the queryable's answers apart)
        self._map_lock = threading.Lock()  # integration and the tiles answers take turns

    # --- messages in ----------------------------------------------------------------------------

    def start(self) -> list[Output]:
        """What to put at start: a restarted map node re-announces what it holds."""
        return self.publish() if self.mapping.frames_done else []

    def take(
        self,
        seq: int,
        message: AugmentedCloud | Odometry,
        now: float | None = None,
        sent_ns: int | None = None,
        more_waiting: bool = False,
    ) -> list[Output]:
        """One decoded message (`seq`: its envelope's; `sent_ns`: a cloud envelope's stamp, its
        arrival at perceive, for the latency) in; integrates what is ready, in perceive's order,
        and returns what to send after it (publishes due, questions for a gap), in order. A
        catch-up that integrates many scans at once (a gap filled after a restart) returns every
        version it made together, put by the shell when it returns. `more_waiting`: the shell
        holds more messages (a seq not yet taken is then not asked for)."""
        now = self.clock() if now is None else now
        if not isinstance(message, (AugmentedCloud, Odometry)):  # a shell's bug, not the sender's
            self.stats.count_error("unexpected_message")
            log.warning("map core: ignored a %s (seq %d): it takes clouds and odometry", type(message).__name__, seq)
            return self._drain(now, more_waiting)
        self._pair(seq, message, now, sent_ns)
        return self._drain(now, more_waiting)

    def tick(self, now: float | None = None) -> list[Output]:
        """The clock, when no message came: a gap that waited long enough goes on without its
        scans, and after `nodes.idle_flush_s` without a scan whatever changed is published."""
        now = self.clock() if now is None else now
        out = self._drain(now)
        if (
            self.mapping.frames_done > max(self.published_at_frame, 0)
            and self.clock() - self._last_scan_at > self.config.nodes.idle_flush_s
        ):
            out += self.publish()
        return out

    def saw(self, seq: int) -> None:
        """A cloud of this seq (-1: unreadable) came but was not taken (the shell's inbox was
        full): its gap is asked of perceive's archive like any other, even when no later scan comes."""
        self.seen_seq = max(self.seen_seq, seq)

    def _pair(self, seq: int, message: AugmentedCloud | Odometry, now: float, sent_ns: int | None) -> None:
        """Pair clouds and odometry by stamp into the ready buffer (keyed by perceive's seq)."""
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
        if is_cloud and sent_ns is not None:
            self._arrived_ns[message.stamp_ns] = sent_ns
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

    def _drain(self, now: float, more_waiting: bool = False) -> list[Output]:
        """Integrate ready scans in seq order. A gap in perceive's numbering waits up to
        `nodes.gap_wait_s` for the missing scans (recovered from perceive's cache after a
        restart, or by heartbeat recovery), then goes on without them and counts them lost.
        Once no message waits, the clouds a full inbox dropped are asked for too."""
        out: list[Output] = []
        if not more_waiting and not self._ready and self.last_seq >= 0 and self.seen_seq > self.last_seq:
            # clouds dropped at a full inbox (those here waiting for their odometry are not missing)
            waiting = {seq for _, seq, _, _ in list(self._clouds.values())}
            out += self._ask_for([s for s in range(self.last_seq + 1, self.seen_seq + 1) if s not in waiting], now)
        while self._ready:
            seq = min(self._ready)
            arrived, cloud, odom = self._ready[seq]
            if self.last_seq >= 0 and seq > self.last_seq + 1 and now - arrived < self.config.nodes.gap_wait_s:
                out += self._ask_for(range(self.last_seq + 1, seq), now)
                break
            del self._ready[seq]
            t0 = self.clock()
            if self.integrate(seq, cloud, odom):
                out += self._after_scan()  # checkpoint, publish: busy too
            self._busy_s += self.clock() - t0
        return out

    def _ask_for(self, missing: Sequence[int], now: float) -> list[Output]:
        """Ask perceive's archive for the scans of a gap, again every second while it stays open
        (an answer lost under load is asked for again; at most one scan cache's worth)."""
        if self.config.nodes.scan_cache_frames <= 0 or now - self._asked_at < 1.0:
            return []
        self._asked_at = now
        return [
            Ask("scan_archive", {"seq": seq})
            for seq in list(missing)[-max(1, self.config.nodes.scan_cache_frames) :]
            if seq not in self._ready
        ]

    def _after_scan(self) -> list[Output]:
        self._last_scan_at = self.clock()
        if self.mapping.frames_done % self.config.track.checkpoint_every_frames == 0:
            self.save()
        if self.mapping.frames_done - max(self.published_at_frame, 0) >= self.config.nodes.publish_every_frames:
            return self.publish()
        return []

    def integrate(self, seq: int, cloud: AugmentedCloud, odom: Odometry) -> bool:
        """Integrate one paired scan now (no pairing, no order, no checkpoint or publish: those
        are `take`'s). False when it is refused (stale, other prompts or segmenter, a broken
        scan): counted under its reason, the map unchanged."""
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
            seconds = (time.time_ns() - arrived) * 1e-9
            self.latency.add(seconds)
            (self.latency_labelled if cloud.in_image.any() else self.latency_geometry).add(seconds)
        for stamp in [t for t in self._arrived_ns if t <= cloud.stamp_ns]:  # refused or repeated scans
            self._arrived_ns.pop(stamp, None)
        self.mapping.segmenter = self.mapping.segmenter or cloud.segmenter
        self.last_stamp = scan.stamp_ns
        return True

    # --- state and messages out -----------------------------------------------------------------

    def save(self) -> None:
        """Checkpoint the map (incrementally) with where it stands (last stamp, seq, version)."""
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

    def publish(self) -> list[Output]:
        """A new graph version: the tiles changed since the last publish (a snapshot first) on
        `map` and the scene graph on `scene_graph`, both with the version as seq. Nothing when
        Model or Plan refuse this map (counted `publish_<error>`; mapping goes on, retried later)."""
        try:
            polygons = self.mapping.polygons()
            graph = self.mapping.scene_graph(polygons, mine_id=self.config.mission_id)
            scene_graph, _ = to_schema(graph, self.mapping, self.messages)
        except ValueError as exc:
            self.stats.count_error(f"publish_{type(exc).__name__}")
            log.exception("no graph from %d scans: %s", self.mapping.frames_done, exc)
            self.published_at_frame = self.mapping.frames_done
            return []
        world = self.mapping.world_map
        changed = None if self._published_revisions is None else world.changed_since(self._published_revisions)
        map_msg = self.tiles_message(changed)
        self.graph_version += 1
        write_atomic(self.version_file, str(self.graph_version).encode())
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
        return [Put("map", map_msg, self.graph_version), Put("scene_graph", scene_graph, self.graph_version)]

    def answer_tiles(self, payload: bytes) -> MapTiles:
        """The tiles queryable's answer: the current points of the tiles named in `payload`
        (comma-separated 'i_j_k'; unknown tiles are left out), or a snapshot of every tile when
        it names none. TileError for a name that is not a tile key."""
        text = payload.decode("ascii", errors="replace").strip()
        named = [key_from_str(k) for k in text.split(",")] if text else None
        with self._map_lock:
            return self.tiles_message(named)

    def status(self, inbox: int = 0) -> MapStatus:
        """The typed status (`inbox`: messages waiting in the shell's inbox)."""
        return self.stats.status(
            MapStatus,
            robot=self.config.robot_id,
            frames=self.mapping.frames_done,
            boxes=len(self.mapping.deposit_map),
            graph_version=self.graph_version,
            published_at_frame=self.published_at_frame,
            inbox=inbox,
            last_seq=self.last_seq,
            last_stamp_ns=self.last_stamp,
            scans_lost=self.scans_lost,
            seen_seq=self.seen_seq,
            pending=len(self._ready),
            map_points=len(self.mapping.world_map),
            map_tiles=self.mapping.world_map.n_tiles,
            checkpoint_saves=self.checkpoint_saves,
            checkpoint_bytes=self.checkpoint_bytes,
            stage_ms={stage: times.summary() for stage, times in list(self.mapping.stage_seconds.items())},
            latency=self.latency.as_dict(),
            latency_labelled=self.latency_labelled.as_dict(),
            latency_geometry=self.latency_geometry.as_dict(),
            scan_seconds=self.scan_seconds.as_dict(),
            tiles_sent=self.tiles_sent,
            relocalise=dataclasses.asdict(self.mapping.relocalisation),
        )
