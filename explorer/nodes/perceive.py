"""`explorer node perceive`: See + Locate per frame, one `AugmentedCloud` (the whole scan, with
semantics where it projected) and one `Odometry` (the LiDAR's pose at the scan's stamp) put per
scan on `persephone/<mission>/<robot>/{cloud,odom}`. A scan no image pairs with (the camera
slower than the LiDAR) goes out as geometry only, no labels (`locate.unpaired_scans: drop`
leaves it out); labels come only from the paired images.

Input: a rosbag2 replay, paced by the recording's stamps times `nodes.replay_rate` (0 = as fast
as the pipeline goes), or live ROS 2 messages (CDR) on the Zenoh keys of `nodes.ros_keys`, as
zenoh-bridge-ros2dds or rmw_zenoh put them on a robot. The node waits for the map node's presence before it starts, so no scan
goes out unheard.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from explorer import channels
from explorer.config import MissionConfig
from explorer.keyframes import (
    NOT_KEYFRAME,
    OVERFLOW,
    SEGMENTATION_LATE,
    SEGMENTER_BUSY,
    KeyframePolicy,
    LatencyWindow,
)
from explorer.node_stats import NodeStats, query_status
from explorer.nodes.common import node_session, wait_for_node
from explorer.nodes.perceive_core import NO_IMAGE, PerceiveCore
from explorer.pipeline import PerceivedScan, Perception, PipelineError
from explorer.status import INPUT_DAMAGED, MapStatus
from schema import codec

log = logging.getLogger(__name__)


def _bag_frames(config: MissionConfig, bag: Path, stop: threading.Event, stats: NodeStats | None = None):
    """Frames of a recorded replay (any input format), paced by their stamps times
    nodes.replay_rate (0: no pacing), posed by the odometry `odometry.source` chooses (LiDAR
    odometry sees every scan). A scan no image pairs with comes with image None (sent as
    geometry only), or is left out with `locate.unpaired_scans: drop`. Damaged input ends the
    replay at the damage, counted as the `input_damaged` error (serve exits 2 on it)."""
    from explorer.datasets.recording import open_recording
    from explorer.track.lidar_odometry import odometry_frames

    rate = config.nodes.replay_rate
    t_wall0 = t_bag0 = None
    with open_recording(bag, config) as dataset:
        frames, _, _ = odometry_frames(dataset, config, log.info)
        drop_unpaired = config.locate.unpaired_scans == "drop"
        for frame in frames:
            if frame.image is None and drop_unpaired:
                continue
            if rate > 0:
                t_wall0 = t_wall0 or time.monotonic()
                t_bag0 = t_bag0 or frame.cloud.stamp_ns
                delay = (frame.cloud.stamp_ns - t_bag0) * 1e-9 / rate - (time.monotonic() - t_wall0)
                if delay > 0 and stop.wait(delay):
                    return
            yield frame
        if dataset.damage:
            log.error("input damaged, replay ends here: %s", dataset.damage)
            if stats is not None:
                stats.count_error(INPUT_DAMAGED)


def _live_frames(config: MissionConfig, session, keys, stats: NodeStats, stop: threading.Event):
    """Frames from live ROS 2 CDR messages on the Zenoh keys of `nodes.ros_keys`, until stop."""
    import queue

    from explorer.datasets.ros_live import LiveRosFrames

    # Raw messages wait here only until the reader thread pairs them (cheap); the frames wait in
    # perceive's bounded FrameBuffer, so this stays short.
    inbox: queue.Queue = queue.Queue(maxsize=200)
    live = LiveRosFrames(
        slop_ns=int(config.locate.sync_slop_s * 1e9), emit_unpaired=config.locate.unpaired_scans == "geometry"
    )
    subscribers = []
    for role, key in config.nodes.ros_keys.items():

        def on_sample(sample, role=role) -> None:
            try:
                inbox.put_nowait((role, sample.payload.to_bytes()))
            except queue.Full:
                stats.count_error("inbox_full")

        subscribers.append(channels.subscriber(session, channels.channel("ros_input"), keys, on_sample, key=key))
    # Presence of the input itself: a bridge (or a test) can wait for it before it publishes.
    token = channels.token(session, keys, config.robot_id, "perceive_input")
    log.info("live ROS 2 input on %s", dict(config.nodes.ros_keys))
    try:
        while not stop.is_set():
            try:
                role, payload = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            stats.count_in(len(payload))
            try:
                yield from live.push(role, payload)
            except ValueError as exc:
                stats.count_error(f"bad_{role}")
                log.warning("%s", exc)
    finally:
        token.undeclare()
        for sub in subscribers:
            sub.undeclare()
        for reason, n in live.dropped.items():
            stats.errors[reason] = n


# Odometry is tiny (~330 B) and a scan cannot be mapped without it: every few scans the recent
# ones are put again (plain puts, outside the cache), so odometry that a router restart lost and
# heartbeat recovery did not bring back (seen once in the handover-kill test: 15 of 30) still
# arrives. The map node ignores the ones it has used (stale by stamp).
ODOM_REPEAT_EVERY = 5


class ScanArchive:
    """perceive's last `size` scans by seq (the encoded odometry and cloud), answered on
    `Keys.scan_archive(robot, seq)/odom|cloud`. A map node that finds a gap in the seqs it
    received asks for exactly those: unlike the advanced subscriber's history and recovery,
    which under load sometimes brought nothing back, a lost answer is simply asked again."""

    def __init__(self, size: int):
        self._scans: deque[tuple[int, bytes, bytes]] = deque(maxlen=max(1, size))
        self._lock = threading.Lock()

    def add(self, seq: int, odom_blob: bytes, cloud_blob: bytes) -> None:
        with self._lock:
            self._scans.append((seq, odom_blob, cloud_blob))

    def recent_odometry(self, limit: int) -> list[bytes]:
        """The encoded odometry of the newest `limit` archived scans, oldest first."""
        with self._lock:
            return [odom for _, odom, _ in list(self._scans)[-limit:]] if limit > 0 else []

    def answer(self, query) -> None:
        """Reply to `.../scans/<seq>/*` (or `.../scans/*/*`) with what the archive holds."""
        asked = str(query.key_expr).split("/")[-2]
        with self._lock:
            held = [s for s in self._scans if asked in ("*", str(s[0]))]
        prefix = str(query.key_expr).rsplit("/", 2)[0]
        archive = channels.channel("scan_archive")
        for seq, odom_blob, cloud_blob in held:
            channels.reply(query, archive, f"{prefix}/{seq}/odom", odom_blob)
            channels.reply(query, archive, f"{prefix}/{seq}/cloud", cloud_blob)


def _repeat_odometry(session, keys, robot: str, archive: ScanArchive, limit: int) -> None:
    for blob in archive.recent_odometry(limit)[:-1]:
        channels.put(session, channels.channel("odom_repeat"), keys, blob, robot=robot)


def _linger_until_mapped(
    session, keys, robot: str, last_seq: int, last_stamp_ns: int, timeout_s: float, stop: threading.Event
) -> None:
    """After a replay, keep the scan cache alive until the map node has dealt with the last
    scan (integrated it, or refused it, with nothing waiting on a gap): a map node restarting
    now still recovers the end of the recording from the cache. Seeing the last scan is not
    enough: the recovered ones before it may still be on their way."""

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop.is_set():
        mapper = query_status(session, keys, robot, "map")
        if isinstance(mapper, MapStatus) and mapper.has_dealt_with(last_seq, last_stamp_ns):
            return
        stop.wait(0.5)
    log.warning("the map node had not seen scan %d after %.0f s; its cache goes with this process", last_seq, timeout_s)


class FrameBuffer:
    """The newest input frames, at most `size`: a reader thread appends (arrival wall time ns,
    frame); the node takes the oldest. When full the oldest is dropped and counted, so memory
    is bounded whatever the segmenter's speed."""

    EMPTY = ()  # get(): nothing arrived within the wait (the input goes on)

    def __init__(self, size: int, stats: NodeStats):
        self._frames: deque = deque()
        self._size = max(1, size)
        self._stats = stats
        self._cond = threading.Condition()
        self.closed = False

    def put(self, item) -> None:
        with self._cond:
            if len(self._frames) >= self._size:
                self._frames.popleft()
                self._stats.count_error(f"frames_{OVERFLOW}")
            self._frames.append(item)
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def get(self, stop: threading.Event, wait_s: float | None = None, poll_s: float = 0.2):
        """The oldest waiting frame; None at the end of the input (or on stop); `EMPTY` when
        `wait_s` is given and nothing arrived within it."""
        deadline = None if wait_s is None else time.monotonic() + wait_s
        with self._cond:
            while not self._frames:
                if self.closed or stop.is_set():
                    return None
                left = poll_s if deadline is None else min(poll_s, deadline - time.monotonic())
                if left <= 0:
                    return self.EMPTY
                self._cond.wait(left)
            return self._frames.popleft()

    def __len__(self) -> int:
        with self._cond:
            return len(self._frames)


def _read_into(frames, buffer: FrameBuffer, stats: NodeStats) -> None:
    """The reader thread: every frame the input yields, stamped with its arrival (wall clock)."""
    try:
        for frame in frames:
            buffer.put((time.time_ns(), frame))
    except Exception as exc:  # noqa: BLE001 - a broken input ends the input, counted and logged
        stats.count_error(f"input_{type(exc).__name__}")
        log.exception("input failed: %s", exc)
    finally:
        buffer.close()


def _thread_ids() -> set[int]:
    """The native ids of this process's threads (Linux; empty elsewhere)."""
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()


def _renice(thread_ids: set[int], nice: int) -> None:
    """Make these threads `nice` steps nicer than now (Linux: niceness is per thread, and a
    thread may always lower its own priority): under a full CPU they get what the geometry
    path leaves. A thread that is gone, or a platform without it, is skipped."""
    if nice <= 0:
        return
    for tid in thread_ids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
        except (OSError, AttributeError):
            pass


def _timed(window: LatencyWindow, work: Callable, *args):
    started = time.perf_counter()
    try:
        return work(*args)
    finally:
        window.add(time.perf_counter() - started)


def _geometry_scan(perception: Perception, frame, index: int, stats: NodeStats) -> PerceivedScan | None:
    try:
        return perception.geometry_only(frame, index)
    except (PipelineError, ValueError) as exc:
        stats.count_error(type(exc).__name__)
        log.warning("frame %d skipped: %s", index, exc)
        return None


def _every_frame_scans(
    frames, perception: Perception, stats: NodeStats, segment_time: LatencyWindow, counts: dict[str, int] | None = None
):
    """(arrival ns, scan, segmented) for every input frame, each paired one segmented, in order
    (offline: deterministic, as fast as the segmenter goes); a scan without an image goes out as
    geometry only. A frame perception refuses is counted and skipped; the index counts the
    paired frames perceived, so the segmenter's per-image draws (the oracle's), and with them
    the labels, do not depend on how many unpaired scans come between the images."""
    index = 0
    for frame in frames:
        arrived_ns = time.time_ns()
        if frame.image is None:
            if counts is not None:
                counts[NO_IMAGE] = counts.get(NO_IMAGE, 0) + 1
            if (scan := _geometry_scan(perception, frame, index, stats)) is not None:
                yield arrived_ns, scan, False
            continue
        try:
            scan = _timed(segment_time, perception.perceive, frame, index)
        except (PipelineError, ValueError) as exc:
            stats.count_error(type(exc).__name__)
            log.warning("frame %d skipped: %s", index, exc)
            continue
        yield arrived_ns, scan, True
        index += 1


@dataclass
class _Waiting:
    """A frame on its way out, in input order: its geometry-only scan, or the segmentation of
    a keyframe still running on the segmenter's thread."""

    arrived_ns: int
    index: int
    scan: PerceivedScan | None = None
    keyframe: Future | None = None
    frame: Any = None  # a keyframe's input, for its geometry if segmentation refuses it
    submitted: float = 0.0  # time.monotonic() when the keyframe went to the segmenter

    def ready(self) -> bool:
        return self.keyframe is None or self.keyframe.done()

    def late(self, segment_time: LatencyWindow, factor: float, floor_s: float) -> bool:
        """A keyframe still being segmented after `factor` median segmentations, and at least
        `floor_s` (0 factor: never late)."""
        if self.keyframe is None or factor <= 0 or segment_time.count < 5 or self.keyframe.done():
            return False
        return time.monotonic() - self.submitted > max(factor * segment_time.quantile(0.5), floor_s)


def _online_scans(
    frames,
    perception: Perception,
    config: MissionConfig,
    stats: NodeStats,
    stop: threading.Event,
    counts: dict[str, int],
    segment_time: LatencyWindow,
    held: dict | None = None,
):
    """(arrival ns, scan, segmented) in input order under the live policy (explorer/keyframes.py).

    Three threads: the reader buffers the input (bounded, oldest dropped and counted); the
    segmenter runs See + Locate on one keyframe at a time; this one takes every buffered frame
    at once, hands it to the segmenter if it is a keyframe and the segmenter is free, else
    makes its geometry-only scan (no semantics, cheap) so the map still gets every scan; a scan
    without an image is never a keyframe and goes the geometry-only way (counted `no_image`). Scans
    leave in input order (the map node integrates in stamp order), so a geometry-only scan
    waits behind the keyframe ahead of it, but not longer than `perceive.keyframe_wait_factor`
    median segmentations (and at least one `keyframe_max_interval_s`, so a fast segmenter is
    never cut short): a keyframe that takes longer goes out as geometry only and its labels are
    dropped when they come (counted `segmentation_late`). At most
    `perceive.max_waiting_frames` wait, beyond which the input waits in its buffer."""
    live = config.perceive
    policy = KeyframePolicy(live.keyframe_distance_m, live.keyframe_rotation_deg, live.keyframe_max_interval_s)
    buffer = FrameBuffer(live.input_buffer_frames, stats)
    reader = threading.Thread(target=_read_into, args=(frames, buffer, stats), name="perceive-input", daemon=True)
    reader.start()
    held = counts if held is None else held  # where the buffer and waiting scans are shown (the status)
    held["buffer"] = buffer
    waiting: deque[_Waiting] = deque()
    held["waiting"] = waiting
    segmenting: Future | None = None
    index, ended = 0, False
    nice = config.perceive.segmenter_nice
    with ThreadPoolExecutor(
        max_workers=1,
        thread_name_prefix="perceive-segment",
        initializer=lambda: _renice({threading.get_native_id()}, nice),
    ) as segmenter:
        while not stop.is_set():
            while waiting and (
                waiting[0].ready()
                or waiting[0].late(segment_time, live.keyframe_wait_factor, live.keyframe_max_interval_s)
            ):
                done = waiting.popleft()
                if done.keyframe is None:
                    yield done.arrived_ns, done.scan, False
                    continue
                if not done.keyframe.done():  # too late: the scans behind it must not wait longer
                    counts[SEGMENTATION_LATE] += 1
                    if (scan := _geometry_scan(perception, done.frame, done.index, stats)) is not None:
                        yield done.arrived_ns, scan, False
                    continue
                try:
                    yield done.arrived_ns, done.keyframe.result(), True
                except (PipelineError, ValueError) as exc:  # not segmentable: its geometry still goes
                    stats.count_error(type(exc).__name__)
                    log.warning("keyframe %d not segmented: %s", done.index, exc)
                    if (scan := _geometry_scan(perception, done.frame, done.index, stats)) is not None:
                        yield done.arrived_ns, scan, False
            if ended or len(waiting) >= live.max_waiting_frames:
                if not waiting:
                    return
                wait([waiting[0].keyframe], timeout=0.2)  # the keyframe ahead of every waiting scan
                continue
            got = buffer.get(stop, wait_s=0.05)
            if got is None:
                ended = True
                continue
            if got is FrameBuffer.EMPTY:
                continue
            arrived_ns, frame = got
            if frame.image is None:  # no image paired with this scan: geometry, never a keyframe
                counts[NO_IMAGE] = counts.get(NO_IMAGE, 0) + 1
                if (scan := _geometry_scan(perception, frame, index, stats)) is not None:
                    waiting.append(_Waiting(arrived_ns, index, scan=scan))
                continue
            stamp, pose = frame.cloud.stamp_ns, frame.T_world_lidar
            keyframe = pose is not None and policy.qualifies(stamp, pose)
            if keyframe and (segmenting is None or segmenting.done()):
                policy.take(stamp, pose)
                segmenting = segmenter.submit(_timed, segment_time, perception.perceive, frame, index)
                waiting.append(
                    _Waiting(arrived_ns, index, keyframe=segmenting, frame=frame, submitted=time.monotonic())
                )
            else:
                counts[SEGMENTER_BUSY if keyframe else NOT_KEYFRAME] += 1
                if (scan := _geometry_scan(perception, frame, index, stats)) is None:
                    continue
                waiting.append(_Waiting(arrived_ns, index, scan=scan))
            index += 1


def run_perceive(
    config: MissionConfig,
    bag_input: Path | None,
    stop: threading.Event,
    wait_s: float = 60.0,
    truth: Path | None = None,
) -> NodeStats:
    """Replay `bag_input`, or with None consume live ROS 2 messages from Zenoh until stopped.

    Live input, and a replay at `nodes.replay_rate` > 0, run under the live policy (bounded
    input buffer, keyframes segmented, every scan sent); a replay at rate 0 segments every frame."""

    from explorer.inputs import make_segmenter, resolve_input

    bag = None
    if bag_input is not None:
        bag, found = resolve_input(bag_input)
        truth = truth or found
    elif config.nodes.access_control and not config.nodes.bridge_identities:
        # The router would deny every sensor message of a bridge it does not name: say so at start.
        raise ValueError(
            "live input under access control: nodes.bridge_identities names no bridge certificate, so the router "
            "denies every sensor message (make-certs --bridge bridge-<robot>, docs/live.md)"
        )
    policy = config.perceive.policy
    online = policy == "live" or (policy == "auto" and (bag is None or config.nodes.replay_rate > 0))
    nice = config.perceive.segmenter_nice if online else 0
    if nice:
        # Online the segmenter yields to the geometry path: onnxruntime's idle threads must not
        # spin on cores the map needs, and every thread it makes now runs nicer (below).
        config = config.model_copy(update={"see": config.see.model_copy(update={"allow_spinning": False})})
    threads_before = _thread_ids()
    perception = Perception(config, make_segmenter(config, truth))
    segmenter_threads = _thread_ids() - threads_before  # onnxruntime's intra-op pools (none for the oracle)
    # the node's own log says what made the confidences: an oracle run must not pass for CLIPSeg's
    log.info("segmenter: %s", perception.segmenter_description)
    robot = config.robot_id
    core = PerceiveCore(online, perception.prompts, perception.segmenter_description)
    stats = core.stats
    held: dict = {}  # the live policy's input buffer and waiting scans, for the status

    def status():
        buffer, waiting = held.get("buffer"), held.get("waiting")
        return core.status(
            buffered=len(buffer) if buffer is not None else 0, waiting=len(waiting) if waiting is not None else 0
        )

    with node_session(config, "perceive", "client", stats, status) as (session, keys):
        if not wait_for_node(session, keys, robot, "map", wait_s, stop):
            raise RuntimeError(f"no map node for {robot} after {wait_s:.0f} s")
        # Scans BLOCK (on the robot itself a scan is never dropped for speed); with a cache an
        # advanced publisher: a map node that restarts, or misses samples while its router is
        # away, recovers the last `nodes.scan_cache_frames` scans from it (the channel table).
        cloud_pub, odom_pub = (
            channels.publisher(session, channels.channel(name), keys, config=config, robot=robot)
            for name in ("cloud", "odom")
        )
        source = (
            _bag_frames(config, bag, stop, stats)
            if bag is not None
            else _live_frames(config, session, keys, stats, stop)
        )
        if online:
            _renice(segmenter_threads, nice)
            scans = _online_scans(source, perception, config, stats, stop, core.counts, core.segment_time, held)
        else:
            scans = _every_frame_scans(source, perception, stats, core.segment_time, core.counts)
        publishers = {"cloud": cloud_pub, "odom": odom_pub}
        repeat_odom = min(config.nodes.scan_cache_frames, 60)
        archive = ScanArchive(config.nodes.scan_cache_frames)
        archive_queryable = (
            channels.queryable(session, channels.channel("scan_archive"), keys, archive.answer, robot=robot)
            if config.nodes.scan_cache_frames > 0
            else None
        )
        for arrived_ns, scan, segmented in scans:
            if stop.is_set():
                break
            blobs = []
            for out in core.scan_out(scan, segmented):
                # The envelope's stamp is the frame's arrival here (wall clock), so the map node
                # measures sensor-to-map latency across the queueing, segmentation and link.
                blob = codec.encode(
                    out.message, mission_id=config.mission_id, sender=robot, seq=out.seq, stamp_ns=arrived_ns
                )
                publishers[out.channel].put(blob)
                stats.count_out(len(blob))
                blobs.append(blob)
            core.sent((time.time_ns() - arrived_ns) * 1e-9)
            archive.add(core.last_sent, *blobs)
            if core.last_sent % ODOM_REPEAT_EVERY == 0:
                _repeat_odometry(session, keys, robot, archive, repeat_odom)
        last_sent, last_stamp = core.last_sent, core.last_stamp
        log.info(
            "input %s done: %d frames sent (%d segmented, %d geometry only)",
            bag or "live",
            core.next_seq,
            core.counts["segmented"],
            core.counts["geometry_only"],
        )
        time.sleep(0.5)  # let the last samples leave before the session closes
        if last_sent >= 0 and config.nodes.scan_cache_frames > 0:
            _repeat_odometry(session, keys, robot, archive, repeat_odom)
            _linger_until_mapped(session, keys, robot, last_sent, last_stamp, config.nodes.replay_linger_s, stop)
        for declaration in (cloud_pub, odom_pub, archive_queryable):
            if declaration is not None:
                declaration.undeclare()
    return stats
