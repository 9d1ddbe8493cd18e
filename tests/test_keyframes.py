"""The live policy of perceive (explorer/keyframes.py, nodes/perceive.py): keyframes by motion
and time, a bounded input buffer, keyframes segmented on their own thread while every other
frame still goes out as geometry, in order; counted, never timed."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from explorer.config import MissionConfig
from explorer.keyframes import NOT_KEYFRAME, OVERFLOW, SEGMENTATION_LATE, SEGMENTER_BUSY, KeyframePolicy, LatencyWindow
from explorer.node_stats import NodeStats
from explorer.nodes.perceive import FrameBuffer, _online_scans
from explorer.nodes.perceive_core import NO_IMAGE
from explorer.pipeline import PipelineError


def pose(x: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[0, 3] = x
    return T


def test_keyframes_by_distance_rotation_and_time():
    policy = KeyframePolicy(distance_m=0.3, rotation_deg=10.0, max_interval_s=1.0)
    assert policy.qualifies(0, pose())  # the first frame always
    policy.take(0, pose())
    assert not policy.qualifies(100_000_000, pose(x=0.29, yaw_deg=9.9))
    assert policy.qualifies(100_000_000, pose(x=0.3))
    assert policy.qualifies(100_000_000, pose(yaw_deg=-10.5))
    assert policy.qualifies(1_000_000_000, pose())
    policy.take(1_000_000_000, pose(x=0.3))
    assert not policy.qualifies(1_100_000_000, pose(x=0.5))  # measured from the last keyframe


def test_frame_buffer_drops_the_oldest_and_counts_it():
    stats = NodeStats("perceive")
    buffer = FrameBuffer(3, stats)
    stop = threading.Event()
    assert buffer.get(stop, wait_s=0.01) is FrameBuffer.EMPTY  # nothing yet, the input goes on
    for i in range(5):
        buffer.put((i, f"frame{i}"))
    buffer.close()
    got = []
    while (item := buffer.get(stop)) is not None:
        got.append(item)
    assert [frame for _, frame in got] == ["frame2", "frame3", "frame4"]
    assert stats.errors == {f"frames_{OVERFLOW}": 2}


class FakePerception:
    """perceive() (a keyframe's See + Locate) waits until `release` is set when `hold` is; the
    geometry-only path is immediate. Scans are (stamp step, segmented) pairs."""

    def __init__(self, hold: bool = False):
        self.release = threading.Event()
        self.hold = hold
        self.started = threading.Event()
        self.threads: set[str] = set()

    def perceive(self, frame, index):
        self.threads.add(threading.current_thread().name)
        self.started.set()
        if self.hold:
            assert self.release.wait(10)
        if frame.cloud.stamp_ns < 0:
            raise PipelineError("refused by See")
        return (frame.cloud.stamp_ns // 100_000_000, True)

    def geometry_only(self, frame, index):
        return (frame.cloud.stamp_ns // 100_000_000, False)


def frames_at(xs, stamps=None):
    stamps = range(len(xs)) if stamps is None else stamps
    return [
        SimpleNamespace(image="paired", cloud=SimpleNamespace(stamp_ns=k * 100_000_000), T_world_lidar=pose(x=float(x)))
        for k, x in zip(stamps, xs, strict=True)
    ]


def new_counts():
    return {"segmented": 0, "geometry_only": 0, NOT_KEYFRAME: 0, SEGMENTER_BUSY: 0, SEGMENTATION_LATE: 0}


def test_geometry_keeps_flowing_while_a_keyframe_is_segmented():
    """40 frames 1 m apart arrive while the segmenter is on the first: with a 10-frame input
    buffer none is dropped (their geometry-only scans are made at once and wait, in order,
    behind the keyframe), then ten more once it is free: all 50 leave in input order, and the
    next keyframe segmented is the first frame after the segmenter was free again."""
    config = MissionConfig()
    config.perceive.input_buffer_frames = 10
    frames = frames_at([*range(41), *(40 + 0.01 * k for k in range(1, 10))])  # the last nine: no keyframe
    stats, counts, stop = NodeStats("perceive"), new_counts(), threading.Event()
    perception = FakePerception(hold=True)
    all_in = threading.Event()

    def camera():
        yield frames[0]
        assert perception.started.wait(10)
        for frame in frames[1:40]:
            yield frame
            threading.Event().wait(0.002)  # a camera, not a burst: the node takes them as they come
        all_in.set()
        perception.release.wait(10)
        threading.Event().wait(0.2)  # the segmenter is free before the last ten come
        yield from frames[40:]

    def release_when_all_in():
        all_in.wait(10)
        while len(counts["waiting"]) < 40:  # every frame so far taken, none dropped
            threading.Event().wait(0.01)
        perception.release.set()

    threading.Thread(target=release_when_all_in, daemon=True).start()
    out = [
        scan for _, scan, _ in _online_scans(iter(camera()), perception, config, stats, stop, counts, LatencyWindow())
    ]
    assert [k for k, _ in out] == list(range(50))  # every frame, in order
    assert [k for k, seg in out if seg] == [0, 40]
    assert counts[SEGMENTER_BUSY] == 39 and counts[NOT_KEYFRAME] == 9
    assert stats.errors.get(f"frames_{OVERFLOW}", 0) == 0
    assert perception.threads == {"perceive-segment_0"}  # See never ran on the sending thread


def test_waiting_scans_are_bounded_and_the_input_waits_beyond():
    """With at most 5 frames waiting (the held keyframe and 4 scans behind it) and a 10-frame
    buffer, 30 frames at once: 5 wait, 10 stay buffered, the other 15 are dropped at the input
    and counted; the first buffered one is the next keyframe."""
    config = MissionConfig()
    config.perceive.input_buffer_frames = 10
    config.perceive.max_waiting_frames = 5
    frames = frames_at([*range(21), *(20 + 0.01 * k for k in range(1, 10))])  # the last nine: no keyframe
    stats, counts, stop = NodeStats("perceive"), new_counts(), threading.Event()
    perception = FakePerception(hold=True)

    def camera():
        yield frames[0]
        assert perception.started.wait(10)
        while len(counts["waiting"]) < 1:
            threading.Event().wait(0.01)
        for frame in frames[1:]:
            yield frame
            if frame is frames[4]:
                while len(counts["waiting"]) < 5:
                    threading.Event().wait(0.01)
        perception.release.set()

    out = [
        scan for _, scan, _ in _online_scans(iter(camera()), perception, config, stats, stop, counts, LatencyWindow())
    ]
    assert [k for k, _ in out] == [*range(5), *range(20, 30)]
    assert [k for k, seg in out if seg] == [0, 20]
    assert stats.errors[f"frames_{OVERFLOW}"] == 15


def test_a_keyframe_segmented_too_slowly_goes_out_as_geometry_and_the_scans_behind_it_do_not_wait():
    """Five segmentations of 0.1 s set the median; the next hangs: after keyframe_wait_factor (2)
    medians (the 1 s floor off here) it goes out as geometry only, counted segmentation_late, and
    the scans behind it follow at once; its labels, when they come, are dropped."""
    config = MissionConfig()
    config.perceive.keyframe_max_interval_s = 0.0  # every frame a keyframe when the segmenter is free
    stats, counts, stop = NodeStats("perceive"), new_counts(), threading.Event()
    window = LatencyWindow()
    for _ in range(5):
        window.add(0.1)
    release = threading.Event()

    class Hangs(FakePerception):
        def perceive(self, frame, index):
            if index == 0:
                assert release.wait(10)
            return super().perceive(frame, index)

    frames = frames_at([0.0, 1.0, 2.0])
    started = time.monotonic()
    out = []
    for _, scan, segmented in _online_scans(iter(frames), Hangs(), config, stats, stop, counts, window):
        out.append((scan, segmented, time.monotonic() - started))
    release.set()
    assert [(k, seg) for (k, seg), _, _ in out] == [(0, False), (1, False), (2, False)]
    assert [seg for _, seg, _ in out] == [False, False, False]
    assert counts[SEGMENTATION_LATE] == 1 and counts[SEGMENTER_BUSY] == 2  # the segmenter stayed on the first
    assert out[0][2] < 5.0  # after ~2 x 0.1 s, not the 10 s the segmentation would have taken


def test_frames_between_keyframes_are_not_segmented():
    config = MissionConfig()
    config.perceive.keyframe_distance_m = 0.5
    frames = frames_at([0.25 * k for k in range(31)])
    counts = new_counts()
    consumed = threading.Semaphore(0)

    def camera():  # a frame only once the previous one is dealt with: perceive keeps up
        for k, frame in enumerate(frames):
            if k:
                consumed.acquire(timeout=10)
            yield frame

    out = []
    for _, _, segmented in _online_scans(
        camera(), FakePerception(), config, NodeStats("perceive"), threading.Event(), counts, LatencyWindow()
    ):
        out.append(segmented)
        consumed.release()
    # 0.25 m a frame, a keyframe every 0.5 m (0.1 s apart: the 1 s interval never decides)
    assert out == [k % 2 == 0 for k in range(31)]
    assert counts[NOT_KEYFRAME] == 15 and counts[SEGMENTER_BUSY] == 0


def test_a_scan_without_an_image_is_geometry_and_never_a_keyframe():
    """Camera at half the LiDAR's rate: every other scan has no image. Those go out as geometry
    only (counted no_image), in input order, and a keyframe is never spent on one: the first
    scan with an image after it is the keyframe instead."""
    config = MissionConfig()
    config.perceive.keyframe_distance_m = 0.5
    frames = frames_at([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    for frame in frames[1::2]:
        frame.image = None
    counts = new_counts()
    consumed = threading.Semaphore(0)

    def camera():  # a frame only once the previous one left: the segmenter is free again
        for k, frame in enumerate(frames):
            if k:
                consumed.acquire(timeout=10)
            yield frame

    out = []
    for _, scan, segmented in _online_scans(
        camera(), FakePerception(), config, NodeStats("perceive"), threading.Event(), counts, LatencyWindow()
    ):
        out.append((scan, segmented))
        consumed.release()
    assert out == [((k, k % 2 == 0), k % 2 == 0) for k in range(6)]
    assert counts[NO_IMAGE] == 3 and counts[NOT_KEYFRAME] == 0 and counts[SEGMENTER_BUSY] == 0


def test_a_keyframe_see_refuses_still_reaches_the_map_as_geometry():
    config = MissionConfig()
    stats = NodeStats("perceive")
    frames = frames_at([0.0, 1.0, 2.0], stamps=[-1, 1, 2])  # the first is refused by See
    out = [
        scan
        for _, scan, _ in _online_scans(
            iter(frames), FakePerception(), config, stats, threading.Event(), new_counts(), LatencyWindow()
        )
    ]
    assert [k for k, _ in out] == [-1, 1, 2] and out[0] == (-1, False)
    assert stats.errors["PipelineError"] == 1


@pytest.mark.parametrize("values", [[0.1] * 10, list(np.linspace(0, 1, 101))])
def test_latency_window_quantiles(values):
    window = LatencyWindow(size=50)
    for v in values:
        window.add(v)
    recent = values[-50:]
    assert window.count == len(values) and window.max_s == max(values)
    assert window.quantile(0.5) == pytest.approx(np.quantile(recent, 0.5))
    assert window.quantile(0.95) == pytest.approx(np.quantile(recent, 0.95))
