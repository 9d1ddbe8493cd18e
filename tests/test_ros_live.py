"""The live ROS 2 path: CDR messages on Zenoh keys, as zenoh-bridge-ros2dds puts a robot's
topics, become the same frames as the rosbag2 replay; and a perceive node consumes them from a
test process that publishes a recording's raw messages."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from ports import free_port
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from sim_helpers import short_recording

from explorer.channels import Keys
from explorer.datasets.ros_live import LiveRosFrames
from explorer.datasets.rosbag import RosbagDataset
from explorer.mission import Mission as MissionSpec
from explorer.supervisor import wait_for_router
from explorer.transport import connect_retry, open_session

# Separate processes over Zenoh for a whole mission: minutes on 2 cores.
pytestmark = pytest.mark.slow

ROOT = Path(__file__).parents[1]
ROLE_OF_TOPIC = {
    "/camera/camera_info": "camera_info",
    "/tf_static": "tf_static",
    "/odom": "odom",
    "/camera/image_raw": "image",
    "/lidar/points": "cloud",
    "/ground_truth/labels": "labels",
}


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return short_recording(tmp_path_factory.mktemp("sim") / "mine", seed=9, duration_s=2.0)


def _raw(bag: Path) -> list[tuple[str, bytes]]:
    """The recording's messages in bag order, calibration first (a robot's bridge serves
    /tf_static and a latched CameraInfo to late joiners; an image before them is dropped)."""
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        messages = [(c.topic, bytes(raw)) for c, _, raw in reader.messages() if c.topic in ROLE_OF_TOPIC]
    static = ("/tf_static", "/camera/camera_info")
    return [m for m in messages if m[0] in static] + [m for m in messages if m[0] not in static]


def test_live_frames_equal_the_bag_adapters(recording):
    live = LiveRosFrames(slop_ns=50_000_000)
    frames = []
    for topic, raw in _raw(recording / "bag"):
        frames += live.push(ROLE_OF_TOPIC[topic], raw)
    with RosbagDataset(recording / "bag", slop_s=0.05) as dataset:
        expected = list(dataset.frames())
    # The live stream cannot pair the very last scan (no later odometry): all others match.
    assert len(expected) - 1 <= len(frames) <= len(expected)
    for got, want in zip(frames, expected, strict=False):
        assert got.cloud.stamp_ns == want.cloud.stamp_ns and got.image.stamp_ns == want.image.stamp_ns
        np.testing.assert_allclose(got.T_world_lidar, want.T_world_lidar, atol=1e-9)
        np.testing.assert_allclose(got.T_camera_lidar, want.T_camera_lidar, atol=1e-12)
        np.testing.assert_array_equal(got.image.labels, want.image.labels)
        np.testing.assert_array_equal(got.cloud.points, want.cloud.points)


def test_bad_cdr_is_a_clear_error():
    with pytest.raises(ValueError, match="not a CDR sensor_msgs/msg/PointCloud2"):
        LiveRosFrames(slop_ns=1).push("cloud", b"\x00\x01\x00\x00garbage")
    with pytest.raises(ValueError, match="unknown role"):
        LiveRosFrames(slop_ns=1).push("sonar", b"")


def test_perceive_consumes_live_ros_messages_from_zenoh(recording, tmp_path, supervisor):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys_json = json.dumps({role: topic.lstrip("/") for topic, role in ROLE_OF_TOPIC.items()})
    mission = MissionSpec(
        "live",
        endpoint,
        tmp_path / "state",
        overrides=("nodes.publish_every_frames=5", "nodes.stats_log_s=1"),
        logs=tmp_path,
        cwd=ROOT,
    )
    router = mission.node("handover").start(supervisor)
    wait_for_router(endpoint, router, 60.0)
    mission.node("map").start(supervisor)
    live = ("--live", "--truth", str(recording / "ground_truth.json"), "--set", f"nodes.ros_keys={keys_json}")
    mission.node("perceive", *live).start(supervisor)
    keys = Keys("live")
    try:
        with open_session(mode="client", connect=[endpoint], extra_json5=connect_retry()) as session:
            deadline = time.time() + 60
            # perceive announces its input once its ROS subscribers exist (after it saw the map node).
            while (
                not list(session.liveliness().get(keys.alive("explorer-1", "perceive_input"), timeout=1.0))
                and time.time() < deadline
            ):
                time.sleep(0.2)
            time.sleep(0.5)
            messages = _raw(recording / "bag")
            publishers = {}
            for topic, raw in messages:
                key = topic.lstrip("/")
                # A bridge forwards reliable ROS topics with blocking congestion control; the
                # default (drop) lost ~8 of 183 samples when CI's two cores were busy.
                publishers.setdefault(
                    key, session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                )
                publishers[key].put(raw)
                time.sleep(0.003)
            n_scans = sum(1 for t, _ in messages if t == "/lidar/points")
            stats = {}
            while time.time() < deadline + 60:
                replies = [r for r in session.get(keys.stats("explorer-1", "map"), timeout=2.0) if r.ok is not None]
                stats = json.loads(replies[0].ok.payload.to_bytes()) if replies else {}
                if stats.get("frames", 0) >= n_scans - 4:
                    break
                time.sleep(0.5)
    finally:
        supervisor.stop_all()  # perceive, map, then the router
    # A live stream is never flushed: the last scans wait for a later image or odometry that does
    # not come (the unit test above checks the pairing itself exactly).
    text = "".join((tmp_path / f"{node}.log").read_text() for node in ("handover", "map", "perceive"))
    assert stats.get("frames", 0) >= n_scans - 4, (stats, text[-4000:])
    # Every node logs its counters while it runs (nodes.stats_log_s), not only at exit.
    for node in ("handover", "map", "perceive"):
        running = [
            json.loads(line.split(f" {node} stats: ", 1)[1]) for line in text.splitlines() if f" {node} stats: " in line
        ]
        assert running and {"received", "sent", "bytes_in", "bytes_out", "errors", "max_lag_s"} <= running[-1].keys(), (
            node,
            text[-3000:],
        )
        if node == "perceive":  # the live ROS messages it consumed are counted in
            assert running[-1]["received"] > 0 and running[-1]["bytes_in"] > 0, running[-1]
