"""The live ROS 2 path: CDR messages on Zenoh keys, as zenoh-bridge-ros2dds puts a robot's
topics, become the same frames as the rosbag2 replay; and a perceive node consumes them from a
test process that publishes a recording's raw messages."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from ports import free_port
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from sim_helpers import short_recording
from waits import wait_matched, wait_until

from explorer.channels import Keys
from explorer.datasets.ros_live import LiveRosFrames
from explorer.datasets.rosbag import RosbagDataset
from explorer.mission import Mission as MissionSpec
from explorer.mission import Security
from explorer.supervisor import wait_for_router
from explorer.transport import TlsFiles, connect_retry, open_session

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


def _replay(session, messages: list[tuple[str, bytes]], timeout_s: float | None = 60.0) -> None:
    """Put each raw CDR message on its topic's key, as a zenoh-bridge-ros2dds does, once every
    topic's publisher matches perceive's subscriber (none of the first messages goes unrouted).
    `timeout_s` None: no matching wait, for a session the access control shows no subscriber
    (the caller has its own proof that the route is up)."""
    # A bridge forwards reliable ROS topics with blocking congestion control; the
    # default (drop) lost ~8 of 183 samples when CI's two cores were busy.
    publishers = {
        key: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        for key in dict.fromkeys(topic.lstrip("/") for topic, _ in messages)
    }
    if timeout_s is not None:
        wait_matched(publishers.values(), timeout_s, f"perceive's subscribers on {sorted(publishers)}")
    for topic, raw in messages:
        publishers[topic.lstrip("/")].put(raw)
        time.sleep(0.003)  # pacing at about a sensor's rate, not a wait for anything


def _map_stats(session, keys: Keys, frames: int, deadline: float) -> dict:
    """The map node's stats once it integrated `frames` scans (or the last ones read at `deadline`)."""
    stats: dict = {}
    while time.time() < deadline:
        replies = [r for r in session.get(keys.stats("explorer-1", "map"), timeout=2.0) if r.ok is not None]
        stats = json.loads(replies[0].ok.payload.to_bytes()) if replies else {}
        if stats.get("frames", 0) >= frames:
            break
        time.sleep(0.5)
    return stats


def _wait_for_input(session, keys: Keys, deadline: float) -> None:
    """Until perceive announces its live input (its ROS subscribers exist; AssertionError at
    `deadline`). The replay then waits for its publishers to match those subscribers."""
    key = keys.alive("explorer-1", "perceive_input")
    tokens = wait_until(
        lambda: [r for r in session.liveliness().get(key, timeout=1.0) if r.ok is not None],
        max(deadline - time.time(), 0.0),
        "perceive's live-input token",
        poll_s=0.2,
    )
    assert [str(r.ok.key_expr) for r in tokens] == [key], tokens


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
            _wait_for_input(session, keys, deadline)
            messages = _raw(recording / "bag")
            _replay(session, messages)
            n_scans = sum(1 for t, _ in messages if t == "/lidar/points")
            stats = _map_stats(session, keys, n_scans - 4, deadline + 60)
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


@pytest.fixture(scope="module")
def live_certs(tmp_path_factory) -> Path:
    """The mission's identities with the robot's live-input bridge `bridge-explorer-1`."""
    folder = tmp_path_factory.mktemp("certs") / "mission"
    args = [str(ROOT / "deploy" / "tls" / "make-certs"), str(folder), "--inspector", "inspector-1"]
    subprocess.run([*args, "--bridge", "bridge-explorer-1"], check=True, capture_output=True, text=True, timeout=60)
    return folder


def test_secured_live_input_through_the_bridge_identity(recording, live_certs, tmp_path, supervisor):
    """Issue 20 part 4: the Explorer's router with mutual TLS, access control and signed
    bundles; a bridge holding the `bridge-explorer-1` certificate replays the bag as CDR over
    TLS into it: perceive gets the live scans, the map node maps them and the handover node
    makes its bundle. The bridge identity's puts on Persephone keys (an ack, another robot's
    cloud, its own robot's cloud) are denied, it reads nothing, and an Inspector identity's put
    on a sensor key is denied too."""
    mission_id = "live-sec"
    endpoint = f"tls/127.0.0.1:{free_port()}"
    ros_keys = {role: topic.lstrip("/") for topic, role in ROLE_OF_TOPIC.items()}
    security = Security(live_certs)
    mission = MissionSpec(
        mission_id,
        endpoint,
        tmp_path / "state",
        overrides=(
            "nodes.publish_every_frames=5",
            "nodes.stats_log_s=1",
            "nodes.bridge_identities=[bridge-explorer-1]",
        ),
        security=security,
        logs=tmp_path,
        cwd=ROOT,
    )
    router = mission.node("handover").start(supervisor)
    wait_for_router(endpoint, router, 60.0)
    mission.node("map").start(supervisor)
    live = (
        "--live",
        "--truth",
        str(recording / "ground_truth.json"),
        "--set",
        f"nodes.ros_keys={json.dumps(ros_keys)}",
    )
    mission.node("perceive", *live).start(supervisor)
    keys = Keys(mission_id)

    def session_of(name: str):
        tls = TlsFiles(security.root_ca, security.certificate(name), security.private_key(name))
        return open_session(mode="client", connect=[endpoint], tls=tls, extra_json5=connect_retry())

    # The watcher holds the Explorer's identity (as serve's monitor does): it may see everything.
    seen: list[tuple[str, bytes]] = []
    bridge_got: list[str] = []
    forged = b"not a ros message"
    messages = _raw(recording / "bag")
    n_scans = sum(1 for t, _ in messages if t == "/lidar/points")
    try:
        with session_of("explorer-1") as watcher, session_of("bridge-explorer-1") as bridge:
            watch = [f"persephone/{mission_id}/**", *ros_keys.values()]
            subs = [
                watcher.declare_subscriber(k, lambda s: seen.append((str(s.key_expr), s.payload.to_bytes())))
                for k in watch
            ]
            # What reaches the bridge from the router (its own puts are delivered to it locally).
            reads = bridge.declare_subscriber(
                f"persephone/{mission_id}/**",
                lambda s: bridge_got.append(str(s.key_expr)),
                allowed_origin=zenoh.Locality.REMOTE,
            )
            deadline = time.time() + 90
            _wait_for_input(watcher, keys, deadline)
            # Denied: the bridge on Persephone keys, then its sentinel on its own sensor key.
            denied = [
                keys.ack("explorer-1", "inspector-1"),
                keys.cloud("explorer-2"),
                keys.cloud("explorer-1"),
                keys.bundle("explorer-1"),
            ]
            for key in denied:
                bridge.put(key, forged)
            static = [m for m in messages if m[0] == "/tf_static"]
            bridge.put(ros_keys["tf_static"], static[0][1])
            # Denied: an Inspector on the sensor keys, then its sentinel on its own ack key.
            with session_of("inspector-1") as inspector:
                for key in ("lidar/points", "odom", "camera/image_raw"):
                    inspector.put(key, forged)
                inspector.put(keys.ack("explorer-1", "inspector-1"), forged)
                while not any(k == keys.ack("explorer-1", "inspector-1") for k, _ in seen):
                    assert time.time() < deadline, "the Inspector's own ack never arrived"
                    time.sleep(0.1)
            while not any(k == ros_keys["tf_static"] for k, _ in seen):
                assert time.time() < deadline, "the bridge's own sensor key never arrived"
                time.sleep(0.1)
            # The bridge may read nothing, so the ACL hides perceive's subscribers from it: no
            # matching status. Its sentinel above proved the router routes its sensor keys, and
            # perceive's token (declared after its subscribers) that they are there.
            _replay(bridge, messages, timeout_s=None)
            stats = _map_stats(watcher, keys, n_scans - 4, deadline + 60)
            bundle = tmp_path / "state" / "handover" / "latest_bundle.msgpack"
            while not bundle.exists() and time.time() < deadline + 90:
                time.sleep(0.5)
            perceive = json.loads(
                next(
                    r for r in watcher.get(keys.stats("explorer-1", "perceive"), timeout=2.0) if r.ok
                ).ok.payload.to_bytes()
            )
            bridge_read = list(bridge_got)
            for sub in (*subs, reads):
                sub.undeclare()
    finally:
        supervisor.stop_all()
    text = "".join((tmp_path / f"{node}.log").read_text() for node in ("handover", "map", "perceive"))
    # The live path under access control: every scan but the last few mapped, a bundle made.
    assert stats.get("frames", 0) >= n_scans - 4, (stats, text[-4000:])
    assert bundle.exists(), text[-3000:]
    # Nothing forged got past the router: of the forged payloads the watcher saw only the
    # Inspector's on its own ack key (its one allowed put, the sentinel); none of the bridge's on
    # Persephone keys (perceive's clouds and the bundle are the Explorer's own), none on a sensor key.
    assert [k for k, payload in seen if payload == forged] == [keys.ack("explorer-1", "inspector-1")]
    assert keys.cloud("explorer-2") not in {k for k, _ in seen}
    assert not any(reason.startswith("bad_") for reason in perceive.get("errors", {})), perceive
    # ... and the bridge read nothing: not the bundle, the map, the clouds the Explorer put.
    assert bridge_read == [], bridge_read[:5]


def test_live_input_under_access_control_without_a_bridge_identity_is_refused_at_start(live_certs):
    """The router would deny every sensor message of a bridge it does not name: perceive says so
    before it opens a session, instead of waiting for input that never comes."""
    import threading

    from explorer.config import load_config
    from explorer.nodes.perceive import run_perceive

    settings = Security(live_certs).explorer_overrides()
    cfg = load_config(overrides=["nodes.endpoint=tls/127.0.0.1:1", *settings])
    with pytest.raises(ValueError, match="bridge_identities"):
        run_perceive(cfg, None, threading.Event(), wait_s=0.1)
