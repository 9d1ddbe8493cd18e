"""LiDAR odometry (explorer/track/lidar_odometry.py, KISS-ICP): the choice of source, the poses
on simulated scans against the truth, deskewing scans with per-point times, the trajectory error
measures, and per-point times read from PointCloud2."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from explorer.config import OdometryConfig
from explorer.datasets import ros_messages as rm
from explorer.frames import LidarCloud, SensorFrame
from explorer.track.lidar_odometry import (
    LidarOdometry,
    LidarOdometryError,
    OdometryCounts,
    OdometryError,
    choose_source,
    with_odometry,
)
from explorer.track.trajectory_error import absolute_trajectory_error, relative_drift_percent


def test_the_source_is_the_topic_when_there_is_one_else_lidar():
    assert choose_source("auto", has_topic=True)[0] == "topic"
    assert choose_source("auto", has_topic=False)[0] == "lidar"
    assert choose_source("lidar", has_topic=True)[0] == "lidar"
    assert choose_source("none", has_topic=True)[0] == "none"
    with pytest.raises(OdometryError, match="--odometry lidar"):
        choose_source("topic", has_topic=False)


def _pose(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[0, 3] = x
    return T


def test_trajectory_errors_of_known_faults():
    truth = np.stack([_pose(0.1 * k) for k in range(1201)])  # 120 m straight
    assert absolute_trajectory_error(truth, truth) == pytest.approx(0.0, abs=1e-9)
    # A constant offset and turn of the whole estimate is no error: ATE aligns first.
    moved = np.stack([_pose(3.0, 20.0) @ T for T in truth])
    assert absolute_trajectory_error(moved, truth) == pytest.approx(0.0, abs=1e-6)
    assert relative_drift_percent(moved, truth) == pytest.approx(0.0, abs=1e-6)
    # A 1 % scale error is 1 % drift at any length.
    scaled = np.stack([_pose(0.101 * k) for k in range(1201)])
    assert relative_drift_percent(scaled, truth, 100.0) == pytest.approx(1.0, rel=0.02)
    assert relative_drift_percent(scaled, truth, 20.0) == pytest.approx(1.0, rel=0.02)
    with pytest.raises(ValueError, match="shorter"):
        relative_drift_percent(scaled[:100], truth[:100], 100.0)


def test_too_few_points_are_refused_and_the_stream_goes_on():
    odometry = LidarOdometry(OdometryConfig())
    with pytest.raises(LidarOdometryError, match="at least"):
        odometry.register(np.zeros((10, 3), np.float32) + 1.0)
    assert odometry.scans == 0
    frame = SensorFrame(image=None, cloud=LidarCloud(0, np.ones((5, 3), np.float32)), T_camera_lidar=None)
    counts = OdometryCounts()
    out = list(with_odometry([frame], "lidar", OdometryConfig(), counts=counts))
    assert out[0].T_world_lidar is None and counts.refused == 1


def test_no_odometry_puts_every_scan_at_the_mounting():
    mounting = _pose(0.05)
    mounting[2, 3] = 1.05
    frames = [
        SensorFrame(image=None, cloud=LidarCloud(k, np.ones((5, 3), np.float32)), T_camera_lidar=None) for k in range(3)
    ]
    out = list(with_odometry(frames, "none", OdometryConfig(), lambda frame_id: mounting))
    assert all(np.array_equal(f.T_world_lidar, mounting) for f in out)


def _drive(seed: int, n_scans: int, rolling: bool):
    """n_scans of the simulator's LiDAR along a short procedural drift (no bag): (scans, per-point
    times or None, true base poses at each scan's latest point, T_base_lidar)."""
    from explorer.sim.config import SimConfig
    from explorer.sim.run import build_world, sensor_mounts
    from explorer.sim.sensors import LidarScanner
    from explorer.sim.trajectory import Trajectory

    cfg = SimConfig(
        seed=seed, total_length_m=40.0, n_junctions=1, first_junction_m=6.0, speed_mps=1.0, lidar_rolling=rolling
    )
    world = build_world(cfg)
    traj = Trajectory(world.route, cfg, seed)
    T_base_lidar = sensor_mounts(cfg)["T_base_lidar"]
    scanner = LidarScanner(world, cfg)
    column_s = 1.0 / cfg.lidar_columns / cfg.lidar_rate_hz
    scans, times, truth = [], [], []
    for k in range(n_scans):
        t = k / cfg.lidar_rate_hz
        if rolling:
            scan = scanner.scan(
                traj.poses(t + np.arange(cfg.lidar_columns) * column_s) @ T_base_lidar,
                np.random.default_rng([seed, 3, k]),
            )
            times.append(scan.column * column_s)
            truth.append(traj.poses([t + times[-1].max()])[0])
        else:
            scan = scanner.scan(traj.poses([t])[0] @ T_base_lidar, np.random.default_rng([seed, 3, k]))
            times.append(None)
            truth.append(traj.poses([t])[0])
        scans.append(scan.points)
    return scans, times, np.stack(truth), T_base_lidar


@pytest.mark.parametrize("seed", [0, 1])
def test_kiss_icp_follows_the_true_path_along_a_drift(seed):
    """3 s of driving (30 scans, 3 m): KISS-ICP's poses within a few centimetres of the truth
    after alignment, and its motion's drift a few percent (the simulated wheel odometry's scale
    error alone is 0.5 %; figures over 100 m: docs/odometry.md)."""
    scans, _, truth, T_base_lidar = _drive(seed, 30, rolling=False)
    odometry = LidarOdometry(OdometryConfig(), T_base_lidar)
    est = np.stack([odometry.register(points).T_world_lidar @ np.linalg.inv(T_base_lidar) for points in scans])
    assert np.allclose(est[0], np.eye(4))  # the world is the base frame at the first scan
    # Thresholds chosen on seeds 0-2 (measured ATE 0.01-0.05 m, 2 m drift 0.5-4 %).
    assert absolute_trajectory_error(est, truth) < 0.08
    assert relative_drift_percent(est, truth, 2.0) < 6.0


def test_scans_with_point_times_are_deskewed_in_order():
    """Rolling scans (each column at its own time, as a spinning LiDAR takes them): every scan
    after the first is deskewed, every point kept in its input order, and the poses follow the
    truth at each scan's latest point."""
    scans, times, truth, T_base_lidar = _drive(2, 20, rolling=True)
    odometry = LidarOdometry(OdometryConfig(), T_base_lidar)
    poses = [odometry.register(points, t) for points, t in zip(scans, times, strict=True)]
    assert odometry.deskewed_scans == 20 and all(p.deskewed for p in poses)
    assert all(p.points.shape == s.shape for p, s in zip(poses, scans, strict=True))
    # The first scan has no motion to deskew with; later ones move by at most a scan's motion.
    assert np.allclose(poses[0].points, scans[0], atol=1e-5)
    shift = np.linalg.norm(poses[10].points - scans[10], axis=1)
    assert 0.01 < shift.max() < 0.5
    est = np.stack([p.T_world_lidar @ np.linalg.inv(T_base_lidar) for p in poses])
    # Chosen on seeds 0-2 (measured 0.04-0.09 m over 2 m; at 1 m/s a scan's own motion is 0.1 m,
    # within KISS-ICP's along-drift jitter, so deskewing does not measurably change the error).
    assert absolute_trajectory_error(est, truth) < 0.15


def _cloud_msg(fields: list[tuple[str, str, int]], columns: list[np.ndarray]):
    ts = get_typestore(Stores.ROS2_HUMBLE)
    PointCloud2, PointField = ts.types["sensor_msgs/msg/PointCloud2"], ts.types["sensor_msgs/msg/PointField"]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    dtype = np.dtype([(name, np_t) for name, np_t, _ in fields])
    arr = np.empty(len(columns[0]), dtype=dtype)
    for (name, _, _), col in zip(fields, columns, strict=True):
        arr[name] = col
    return PointCloud2(
        header=Header(stamp=Time(sec=1_700_000_000, nanosec=0), frame_id="lidar"),
        height=1,
        width=len(arr),
        fields=[PointField(name=n, offset=dtype.fields[n][1], datatype=c, count=1) for n, _, c in fields],
        is_bigendian=False,
        point_step=dtype.itemsize,
        row_step=dtype.itemsize * len(arr),
        data=arr.view(np.uint8).reshape(-1),
        is_dense=False,
    )


def test_point_times_of_common_drivers():
    xyz = [np.array([1.0, np.nan, 3.0], np.float32)] * 3
    stamp = 1_700_000_000 * 10**9
    # Ouster: `t`, uint32 nanoseconds after the stamp; the NaN point is dropped with its time.
    msg = _cloud_msg(
        [("x", "<f4", 7), ("y", "<f4", 7), ("z", "<f4", 7), ("t", "<u4", 6)],
        [*xyz, np.array([0, 5, 50_000_000], np.uint32)],
    )
    _, _, keep = rm.cloud_xyz(msg)
    assert np.allclose(rm.point_times(msg, keep, stamp), [0.0, 0.05])
    # Velodyne: `time`, float32 seconds after it.
    msg = _cloud_msg(
        [("x", "<f4", 7), ("y", "<f4", 7), ("z", "<f4", 7), ("time", "<f4", 7)],
        [*xyz, np.array([0.0, 0.01, 0.09], np.float32)],
    )
    assert np.allclose(rm.point_times(msg, keep, stamp), [0.0, 0.09], atol=1e-7)
    # Hesai: `timestamp`, float64 absolute seconds: made relative to the stamp.
    msg = _cloud_msg(
        [("x", "<f4", 7), ("y", "<f4", 7), ("z", "<f4", 7), ("timestamp", "<f8", 8)],
        [*xyz, 1.7e9 + np.array([0.0, 0.01, 0.02])],
    )
    assert np.allclose(rm.point_times(msg, keep, stamp), [0.0, 0.02], atol=1e-6)
    msg = _cloud_msg([("x", "<f4", 7), ("y", "<f4", 7), ("z", "<f4", 7)], xyz)
    assert rm.point_times(msg, keep, stamp) is None


def test_relocalisation_corrects_lidar_odometry_on_a_revisit():
    """The simulator's LiDAR out 30 m along a procedural drift, a turn on the spot and back,
    posed by KISS-ICP; once the way back is a revisit the poses take a further 0.5 m and 1
    degree (the drift LiDAR odometry gathers where a drift gives it little to hold on to; it
    starts there, so no drifted copy of the walls is mapped before a registration, the
    limitation docs/geometry.md states). Re-localisation registers those scans to
    the map of the way out: its correction takes the heading and the offset across the drift
    out (along the drift's axis the simulator's walls pin too little and the guess is kept)."""
    from explorer.config import MissionConfig
    from explorer.locate.project import AUGMENTED_CLOUD_DTYPE
    from explorer.pipeline import Mapping, PerceivedScan
    from explorer.sim.config import SimConfig
    from explorer.sim.run import build_world, sensor_mounts
    from explorer.sim.sensors import LidarScanner

    cfg = SimConfig(seed=0, total_length_m=40.0, n_junctions=1, first_junction_m=6.0, lidar_beams=32, lidar_columns=512)
    world = build_world(cfg)
    T_base_lidar = sensor_mounts(cfg)["T_base_lidar"]

    def base(s: float, turn_deg: float = 0.0) -> np.ndarray:
        (tx, ty) = world.route.tangent(np.array([s]))[0, :2]
        T = _pose(0.0, np.degrees(np.arctan2(ty, tx)) + turn_deg)
        T[:3, 3] = world.route.at(np.array([s]))[0]
        return T

    out = np.arange(2.0, 32.0, 0.5)
    path = [base(s) for s in out] + [base(32.0, yaw) for yaw in np.arange(15.0, 180.0, 15.0)]
    path += [base(s, 180.0) for s in out[::-1]]
    drift = _pose(0.0, 1.0)
    drift[:3, 3] = world.route.tangent(np.array([32.0]))[0] * 0.4 + np.array([0.3, -0.4, 0.0])
    scanner = LidarScanner(world, cfg)
    odometry = LidarOdometry(OdometryConfig(), path[0] @ T_base_lidar)
    mapping = Mapping(MissionConfig.model_validate({"relocalise": {"every_m": 0.0}}), 0.05)
    for i, T_wb in enumerate(path):
        scan = scanner.scan(T_wb @ T_base_lidar, np.random.default_rng([0, 3, i])).points
        T = odometry.register(scan).T_world_lidar
        if mapping.relocalisation.revisit_scans > 0:
            T = drift @ T
        cloud = np.zeros(len(scan), dtype=AUGMENTED_CLOUD_DTYPE)
        cloud["x"], cloud["y"], cloud["z"] = scan[:, 0], scan[:, 1], scan[:, 2]
        mapping.integrate(PerceivedScan(i, i * 10**8, T, cloud, np.zeros(len(scan), bool), np.zeros((0, 2)), {}))
    counts = mapping.relocalisation
    assert counts.revisit_scans > 0 and counts.accepted > 0.5 * counts.revisit_scans, counts
    # The last scan (back at the start): its pose as the map now places it, against the truth.
    truth, drifted = path[-1] @ T_base_lidar, T
    corrected = mapping.pose_correction @ drifted
    axis = world.route.tangent(np.array([2.0]))[0]

    def across(T_est: np.ndarray) -> float:
        error = T_est[:3, 3] - truth[:3, 3]
        return float(np.linalg.norm(error - axis * (error @ axis)))

    assert across(corrected) < 0.15 < across(drifted)
    # The heading is corrected less (0.76 of the degree is left at the dead end the drive ends in,
    # where the map behind the sensor is short).
    heading = Rotation.from_matrix(corrected[:3, :3] @ truth[:3, :3].T).magnitude()
    assert heading < Rotation.from_matrix(drifted[:3, :3] @ truth[:3, :3].T).magnitude()
