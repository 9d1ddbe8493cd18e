"""The live policy of perceive (explorer/keyframes.py, nodes/perceive.py): keyframes by motion
and time, a bounded input buffer, the freshest frame segmented, every other frame still sent
as geometry; counted, never timed."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from explorer.config import MissionConfig
from explorer.keyframes import NOT_KEYFRAME, OVERFLOW, STALE, KeyframePolicy, LatencyWindow
from explorer.nodes.perceive import FrameBuffer, _online_frames
from explorer.transport import NodeStats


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
    for i in range(5):
        buffer.put((i, f"frame{i}"))
    buffer.close()
    stop = threading.Event()
    got = []
    while (item := buffer.get(stop)) is not None:
        got.append(item)
    assert [frame for (_, frame), _ in got] == ["frame2", "frame3", "frame4"]
    assert [behind for _, behind in got] == [True, True, False]
    assert stats.errors == {f"frames_{OVERFLOW}": 2}


def test_a_slow_segmenter_segments_the_freshest_frame_and_sends_every_other_as_geometry():
    """50 frames 1 m apart arrive at once while the segmenter is busy on the first: the buffer
    keeps the newest 10 (39 dropped, counted), 9 of them go on unsegmented as stale, the
    freshest is segmented next. Nothing queues beyond the buffer."""
    config = MissionConfig()
    config.perceive.input_buffer_frames = 10
    frames = [SimpleNamespace(cloud=SimpleNamespace(stamp_ns=k * 100_000_000), T_world_lidar=pose(x=float(k))) for k in range(50)]
    stats, counts, stop = NodeStats("perceive"), {"segmented": 0, "geometry_only": 0, NOT_KEYFRAME: 0, STALE: 0}, threading.Event()
    first_taken = threading.Event()

    def camera():  # the first frame, then the other 49 at once while it is being segmented
        yield frames[0]
        first_taken.wait(10)
        yield from frames[1:]

    out = []
    for _, frame, segment in _online_frames(camera(), config, stats, stop, counts):
        out.append((frame.cloud.stamp_ns // 100_000_000, segment))
        if len(out) == 1:  # the segmenter is busy on the first frame until all input has arrived
            first_taken.set()
            buffer = counts["buffer"]
            while not buffer.closed:
                threading.Event().wait(0.01)
    assert out[0] == (0, True)
    assert [k for k, _ in out[1:]] == list(range(40, 50))  # in order, the oldest dropped
    assert [seg for _, seg in out[1:]] == [False] * 9 + [True]
    assert counts[STALE] == 9 and counts[NOT_KEYFRAME] == 0
    assert stats.errors[f"frames_{OVERFLOW}"] == 39


def test_frames_between_keyframes_are_not_segmented():
    config = MissionConfig()
    config.perceive.keyframe_distance_m = 0.5
    frames = [SimpleNamespace(cloud=SimpleNamespace(stamp_ns=k * 100_000_000), T_world_lidar=pose(x=0.25 * k)) for k in range(31)]
    counts = {"segmented": 0, "geometry_only": 0, NOT_KEYFRAME: 0, STALE: 0}
    consumed = threading.Semaphore(0)

    def camera():  # a frame only once the previous one is dealt with: perceive keeps up
        for k, frame in enumerate(frames):
            if k:
                consumed.acquire(timeout=10)
            yield frame

    out = []
    for _, _, segment in _online_frames(camera(), config, NodeStats("perceive"), threading.Event(), counts):
        out.append(segment)
        consumed.release()
    # 0.25 m a frame, a keyframe every 0.5 m (0.1 s apart: the 1 s interval never decides)
    assert out == [k % 2 == 0 for k in range(31)]
    assert counts[NOT_KEYFRAME] == 15 and counts[STALE] == 0


@pytest.mark.parametrize("values", [[0.1] * 10, list(np.linspace(0, 1, 101))])
def test_latency_window_quantiles(values):
    window = LatencyWindow(size=50)
    for v in values:
        window.add(v)
    recent = values[-50:]
    assert window.count == len(values) and window.max_s == max(values)
    assert window.quantile(0.5) == pytest.approx(np.quantile(recent, 0.5))
    assert window.quantile(0.95) == pytest.approx(np.quantile(recent, 0.95))
