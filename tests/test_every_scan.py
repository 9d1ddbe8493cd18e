"""Every scan in the map (issue 24, part 3) and the odometry choice of `explorer run` (part 2):
with the camera at 1 Hz and the LiDAR at 2 Hz every scan is mapped, those without an image as
geometry only, while labels come from the paired ones alone; a bag without odometry maps on
LiDAR odometry by default and says so."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer
from rosbags.typesys import Stores, get_typestore
from sim_helpers import short_config, topic_messages
from typer.testing import CliRunner

from explorer.cli import app
from explorer.config import MissionConfig
from explorer.datasets.rosbag import RosbagDataset
from explorer.pcd import read_pcd
from explorer.run import RunError, run_offline
from explorer.voxel_map import TiledVoxelMap


@pytest.fixture(scope="module")
def slow_camera(tmp_path_factory) -> Path:
    """4 s with the camera at 1 Hz and the LiDAR at 2 Hz (a small LiDAR: seconds to simulate)."""
    from explorer.sim.run import simulate

    out = tmp_path_factory.mktemp("sim") / "slow_camera"
    cfg = short_config(duration_s=4.0, seed=1, camera_rate_hz=1.0, lidar_rate_hz=2.0, lidar_columns=512, lidar_beams=32)
    simulate(cfg, out, progress=False)
    return out


def _run(recording: Path, out: Path, **sections) -> dict:
    config = MissionConfig.model_validate(sections)
    return run_offline(recording, out, config, progress=False)


def test_every_lidar_scan_is_in_the_map(slow_camera, tmp_path):
    n_scans = len(topic_messages(slow_camera / "bag", "/lidar/points"))
    stats = _run(slow_camera, tmp_path / "every")
    paired = stats["sync"]["paired"]
    assert n_scans == 9 and 0 < paired < n_scans  # half the scans have no image
    assert stats["scans_integrated"] == n_scans
    assert stats["geometry_only_scans"] == n_scans - paired == stats["sync"]["unmatched_clouds"]
    assert stats["odometry"]["source"] == "topic"
    # The map is exactly the union of every scan's voxels at its odometry pose.
    expected = TiledVoxelMap(MissionConfig().nodes.map_voxel_m, MissionConfig().handover.tile_size_m)
    with RosbagDataset(slow_camera / "bag") as dataset:
        for frame in dataset.frames(unpaired=True):
            xyz = frame.cloud.points.astype(np.float64) @ frame.T_world_lidar[:3, :3].T + frame.T_world_lidar[:3, 3]
            expected.add(xyz)
    pcd = read_pcd(tmp_path / "every" / "map.pcd")
    mapped = np.stack([pcd["x"], pcd["y"], pcd["z"]], axis=1).astype(np.float64)
    keys = np.unique(expected.voxel_keys(mapped))
    assert np.array_equal(keys, np.unique(expected.keys()))

    # Labels come only from the paired scans: without the others, the same deposits and the
    # same semantic cloud, on a map with fewer voxels.
    dropped = _run(slow_camera, tmp_path / "dropped", locate={"unpaired_scans": "drop"})
    assert dropped["scans_integrated"] == paired and dropped["geometry_only_scans"] == 0
    assert dropped["counts"]["map_points"] < stats["counts"]["map_points"]
    for key in ("boxes", "polygons", "raw_mineral_points"):
        assert dropped["counts"][key] == stats["counts"][key]
    assert dropped["bytes"]["raw_semantic_cloud"] == stats["bytes"]["raw_semantic_cloud"]
    semantic = (tmp_path / "every" / "semantic_map.pcd").read_bytes()
    assert semantic == (tmp_path / "dropped" / "semantic_map.pcd").read_bytes()


def _without_odometry(recording: Path, out: Path) -> Path:
    """A copy of the recording's bag without its odometry topics (ground truth kept beside)."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    out.mkdir(parents=True)
    (out / "ground_truth.json").write_text((recording / "ground_truth.json").read_text())
    with AnyReader([recording / "bag"], default_typestore=store) as reader, Writer(out / "bag", version=8) as writer:
        conns = {}
        for conn in reader.connections:
            if conn.msgtype != "nav_msgs/msg/Odometry":
                conns[conn.id] = writer.add_connection(conn.topic, conn.msgtype, typestore=store)
        for conn, t, raw in reader.messages():
            if conn.id in conns:
                writer.write(conns[conn.id], t, raw)
    return out


def test_a_bag_without_odometry_maps_on_lidar_odometry(slow_camera, tmp_path):
    bare = _without_odometry(slow_camera, tmp_path / "bare")
    result = CliRunner().invoke(app, ["run", "-i", str(bare), "-o", str(tmp_path / "out"), "--quiet"])
    assert result.exit_code == 0, result.output
    assert result.output.splitlines()[0] == "odometry: LiDAR odometry (KISS-ICP): the recording has no odometry topic"
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert stats["odometry"] == {"source": "lidar", "registered": 9, "deskewed": 0, "refused": 0}
    assert stats["scans_integrated"] == 9 and stats["counts"]["map_points"] > 0
    with pytest.raises(RunError, match="--odometry lidar"):
        _run(bare, tmp_path / "topic", odometry={"source": "topic"})
    result = CliRunner().invoke(
        app, ["run", "-i", str(bare), "-o", str(tmp_path / "none"), "--odometry", "none", "--quiet"]
    )
    assert result.exit_code == 0 and result.output.startswith("odometry: none")


def test_the_perceive_node_replays_a_bag_without_odometry_on_lidar_odometry(slow_camera, tmp_path):
    """`explorer node perceive --input` reads frames as `explorer run` does: KISS-ICP poses every
    scan of a bag without odometry, and the node sends them all, the unpaired ones as geometry."""
    import threading

    from explorer.nodes.perceive import _bag_frames

    bare = _without_odometry(slow_camera, tmp_path / "bare")
    config = MissionConfig.model_validate({"nodes": {"replay_rate": 0.0}})
    frames = list(_bag_frames(config, bare / "bag", threading.Event()))
    with RosbagDataset(bare / "bag") as dataset:
        paired = len(list(dataset.frames()))
    assert len(frames) == 9 and sum(f.image is not None for f in frames) == paired > 0
    assert all(f.T_world_lidar is not None for f in frames)


def test_rolling_scans_are_deskewed_through_the_bag(tmp_path):
    """A simulated recording of rolling scans (each column at its own time) carries per-point
    times (`t`, as Ouster writes them); without odometry, `explorer run` deskews every scan."""
    from explorer.sim.run import simulate

    mine = tmp_path / "rolling"
    cfg = short_config(duration_s=1.0, seed=2, lidar_rolling=True, lidar_columns=512, lidar_beams=32)
    simulate(cfg, mine, progress=False)
    with RosbagDataset(mine / "bag") as dataset:
        times = [f.cloud.times for f in dataset.frames(unpaired=True)]
    assert all(t is not None and 0.0 <= t.min() and t.max() < 0.1 for t in times)
    bare = _without_odometry(mine, tmp_path / "bare")
    stats = _run(bare, tmp_path / "out")
    assert stats["odometry"]["source"] == "lidar"
    assert stats["odometry"]["deskewed"] == stats["odometry"]["registered"] == len(times) == stats["scans_integrated"]
