"""Every scan in the map through the processes (issue 24, part 3): with the camera at 1 Hz and
the LiDAR at 2 Hz, perceive sends the scans no image pairs with as geometry-only clouds, and the
map node of `explorer serve` integrates every LiDAR scan, the same map `explorer run` makes;
live ROS 2 input assembles the unpaired scans too."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from ports import free_port
from sim_helpers import topic_messages
from test_every_scan import _run, slow_camera  # noqa: F401 - the 1 Hz camera / 2 Hz LiDAR recording
from test_ros_live import ROLE_OF_TOPIC, _raw

from explorer.config import MissionConfig
from explorer.datasets.ros_live import LiveRosFrames
from explorer.datasets.rosbag import RosbagDataset
from explorer.mission import Mission as MissionSpec

ROOT = Path(__file__).parents[1]


def test_the_replay_sends_unpaired_scans_unless_dropped(slow_camera):  # noqa: F811
    from explorer.nodes.perceive import _bag_frames

    with RosbagDataset(slow_camera / "bag") as dataset:
        paired = len(list(dataset.frames()))
    n_scans = len(topic_messages(slow_camera / "bag", "/lidar/points"))
    every = list(_bag_frames(MissionConfig(), slow_camera / "bag", threading.Event()))
    assert len(every) == n_scans == 9 and sum(f.image is not None for f in every) == paired < n_scans
    assert all(f.T_world_lidar is not None for f in every)
    assert [f.cloud.stamp_ns for f in every] == sorted(f.cloud.stamp_ns for f in every)
    dropped = MissionConfig.model_validate({"locate": {"unpaired_scans": "drop"}})
    assert len(list(_bag_frames(dropped, slow_camera / "bag", threading.Event()))) == paired


def test_live_ros_input_assembles_unpaired_scans(slow_camera):  # noqa: F811
    """Live CDR messages give the scans without an image too (image None, no extrinsic), posed
    like the bag adapter's; without emit_unpaired only the paired ones, as before. A live scan
    is decided once an image later than its stamp + slop arrived (an earlier one could still
    pair), so the scans after the camera's last image wait for the next one."""
    slop_ns = 50_000_000
    with RosbagDataset(slow_camera / "bag", slop_s=slop_ns * 1e-9) as dataset:
        expected = list(dataset.frames(unpaired=True))
    last_image_ns = max(f.image.stamp_ns for f in expected if f.image is not None)
    assert sum(f.image is None and f.cloud.stamp_ns < last_image_ns for f in expected) > 0
    for emit in (True, False):
        live = LiveRosFrames(slop_ns=slop_ns, emit_unpaired=emit)
        frames = []
        for topic, raw in _raw(slow_camera / "bag"):
            frames += live.push(ROLE_OF_TOPIC[topic], raw)
        want = [f for f in expected if f.cloud.stamp_ns < last_image_ns - slop_ns and (emit or f.image is not None)]
        # The live stream cannot place the very last scan (no later odometry): all others match.
        assert len(want) - 1 <= len(frames) <= len(want)
        assert [f.cloud.stamp_ns for f in frames] == [f.cloud.stamp_ns for f in want[: len(frames)]]
        for got, w in zip(frames, want, strict=False):
            assert (got.image is None) == (w.image is None) == (got.T_camera_lidar is None)
            assert abs(got.T_world_lidar - w.T_world_lidar).max() < 1e-9
        assert sum(f.image is None for f in frames) == (live.sync.stats.unmatched_clouds if emit else 0)


def _serve_until_done(tmp_path: Path, recording: Path, supervisor, *overrides: str) -> tuple[dict, dict]:
    """`explorer serve` on `recording` as fast as it goes, stopped (SIGINT) once it logged that
    the replay is done and the last graph is in a bundle: (map node's, perceive's) final stats."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mission = MissionSpec("m-every", endpoint, tmp_path / "state", overrides=overrides, logs=tmp_path, cwd=ROOT)
    mission.serve(recording, 0.0, timeout_s=240).start(supervisor)
    log = tmp_path / "serve.log"
    deadline = time.monotonic() + 240
    while "replay done:" not in (log.read_text() if log.exists() else ""):
        assert time.monotonic() < deadline, log.read_text()[-4000:]
        assert supervisor.children["serve"].returncode is None, log.read_text()[-4000:]
        time.sleep(1.0)
    supervisor.stop("serve")
    stats = tmp_path / "state" / "stats"
    return json.loads((stats / "map.json").read_text()), json.loads((stats / "perceive.json").read_text())


@pytest.mark.slow
def test_serve_integrates_every_lidar_scan(slow_camera, tmp_path, supervisor):  # noqa: F811
    n_scans = len(topic_messages(slow_camera / "bag", "/lidar/points"))
    offline = _run(slow_camera, tmp_path / "run")
    unpaired = offline["geometry_only_scans"]
    assert n_scans == 9 and 0 < unpaired < n_scans
    mapper, perceive = _serve_until_done(tmp_path / "every", slow_camera, supervisor)
    assert perceive["policy"] == "every_frame"  # rate 0: every paired frame segmented
    assert perceive["segmented"] == n_scans - unpaired and perceive["geometry_only"] == unpaired
    assert perceive["not_segmented"]["no_image"] == unpaired
    # Every LiDAR scan reached the map node and was integrated: the map `explorer run` makes.
    assert mapper["frames"] == n_scans and mapper["scans_lost"] == 0 and not mapper["errors"]
    assert mapper["map_points"] == offline["counts"]["map_points"]
    assert mapper["boxes"] == offline["counts"]["boxes"]

    # `locate.unpaired_scans: drop`: the paired scans only, as before this change.
    mapper, perceive = _serve_until_done(tmp_path / "drop", slow_camera, supervisor, "locate.unpaired_scans=drop")
    assert perceive["segmented"] == mapper["frames"] == n_scans - unpaired and perceive["geometry_only"] == 0
    assert mapper["map_points"] < offline["counts"]["map_points"]
    assert mapper["boxes"] == offline["counts"]["boxes"]
