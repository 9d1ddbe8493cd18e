"""LiDAR odometry (KISS-ICP, explorer/track/lidar_odometry.py) against the truth and against the
simulator's drifting wheel odometry, on procedural and GM-KUM missions.

Per recording: the simulator's LiDAR scans along the route (ray cast on the mine, the noise and
dropouts of a recording; no bag is written, so a 130 m mission costs no disk), the drifting
/odom it would record (`odom_drift`: 0.5 % scale error and a 0.05 deg/sqrt(m) yaw random walk),
and KISS-ICP on the scans. Both estimates are compared with the true base poses at the scans'
times: absolute trajectory error (m, after rigid alignment) and relative drift (%) over 100 m of
path (50 m too, and on GM-KUM, whose longest drivable path is 81 m, only that), side by side
with their ratio lidar / odom (< 1: LiDAR odometry drifts less). `--rolling`: scans taken
column by column while the robot moves, with per-point times, which LiDAR odometry deskews.

    PYTHONPATH=. python bench/odometry.py                  # procedural seeds 20 21, GM-KUM seed 20
    PYTHONPATH=. python bench/odometry.py --world gm-kum --seeds 20   # one: docs/results/odometry-gm-kum-20.json
    PYTHONPATH=. python bench/odometry.py --world procedural --seeds 0 1 2 --duration 40 --results /tmp

The result is saved through bench/results.py (docs/results/odometry[-<world>-<seed>].json).
Figures: docs/odometry.md, docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench import results  # noqa: E402
from explorer.config import OdometryConfig  # noqa: E402
from explorer.sim.config import SimConfig  # noqa: E402
from explorer.sim.run import build_world, sensor_mounts, sensor_times  # noqa: E402
from explorer.sim.sensors import LidarScanner  # noqa: E402
from explorer.sim.trajectory import Trajectory, odometry  # noqa: E402
from explorer.track.lidar_odometry import LidarOdometry  # noqa: E402
from explorer.track.pose import PoseBuffer  # noqa: E402
from explorer.track.trajectory_error import absolute_trajectory_error, path_length, relative_drift_percent  # noqa: E402

DEFAULT_RECORDINGS = (("procedural", 20), ("procedural", 21), ("gm-kum", 20))


def sim_config(world: str, seed: int, duration_s: float | None, rolling: bool) -> SimConfig:
    """A mission long enough for 100 m of path where the mine allows it (procedural: a 134 m
    main drift; GM-KUM: its 81 m route), at the simulator's top speed."""
    extra = {"total_length_m": 250.0, "layout": "straight", "n_junctions": 1} if world == "procedural" else {}
    cfg = SimConfig(world=world, seed=seed, speed_mps=1.0, odom_drift=True, lidar_rolling=rolling, **extra)
    return cfg.model_copy(update={"duration_s": duration_s or 300.0})


def measure(world: str, seed: int, duration_s: float | None, config: OdometryConfig, rolling: bool) -> dict:
    cfg = sim_config(world, seed, duration_s, rolling)
    mine = build_world(cfg)
    traj = Trajectory(mine.route, cfg, seed)
    if duration_s is None:  # drive to the end of the route (the robot stops 0.5 m before it)
        cfg = cfg.model_copy(update={"duration_s": (traj.end_s - cfg.start_offset_m) / cfg.speed_mps})
        traj = Trajectory(mine.route, cfg, seed)
    mounts = sensor_mounts(cfg)
    T_base_lidar = mounts["T_base_lidar"]
    times = sensor_times(cfg)
    # The last scan's latest point may come after the last odometry sample: its pose is held.
    wheel = PoseBuffer(max_samples=len(times["odom"]), max_extrapolation_ns=int(0.2e9))
    for t, T in zip(times["odom"], odometry(traj.poses(times["odom"]), cfg, seed), strict=True):
        wheel.append(int(round(t * 1e9)), T)
    scanner = LidarScanner(mine, cfg)
    lidar = LidarOdometry(config, T_base_lidar)
    column_s = 1.0 / cfg.lidar_columns / cfg.lidar_rate_hz
    truth, est, odo = [], [], []
    scan_s = register_s = register_cpu_s = 0.0
    for k, t in enumerate(times["lidar"]):
        tic = time.perf_counter()
        rng = np.random.default_rng([seed, 3, k])
        if rolling:
            T_wl = traj.poses(t + np.arange(cfg.lidar_columns) * column_s) @ T_base_lidar
        else:
            T_wl = traj.poses([t])[0] @ T_base_lidar
        scan = scanner.scan(T_wl, rng)
        scan_s += time.perf_counter() - tic
        times_s = scan.column * column_s if rolling else None
        tic, cpu = time.perf_counter(), time.process_time()
        pose = lidar.register(scan.points, times_s)
        register_s += time.perf_counter() - tic
        register_cpu_s += time.process_time() - cpu
        t_pose = t + pose.offset_ns * 1e-9  # a deskewed scan's pose is at its latest point
        truth.append(traj.poses([t_pose])[0])
        est.append(pose.T_world_lidar @ np.linalg.inv(T_base_lidar))
        odo.append(wheel.at(int(round(t_pose * 1e9))))
    truth, est, odo = np.stack(truth), np.stack(est), np.stack(odo)
    length = float(path_length(truth)[-1])
    row = {
        "world": world,
        "seed": seed,
        "rolling": rolling,
        "scans": len(truth),
        "deskewed_scans": lidar.deskewed_scans,
        "path_m": length,
        "ate_m": {"odom": absolute_trajectory_error(odo, truth), "lidar": absolute_trajectory_error(est, truth)},
        "drift_pct": {},
        "lidar_ms_per_scan": 1e3 * register_s / len(truth),  # wall: the sensor's budget is 100 ms at 10 Hz
        "lidar_cpu_ms_per_scan": 1e3 * register_cpu_s / len(truth),  # all of KISS-ICP's threads
        "sim_ms_per_scan": 1e3 * scan_s / len(truth),
    }
    for span in (50.0, 100.0):
        if length >= span + 5.0:
            row["drift_pct"][f"{span:.0f}m"] = {
                "odom": relative_drift_percent(odo, truth, span, step=5),
                "lidar": relative_drift_percent(est, truth, span, step=5),
            }
    return row


def _ratio(pair: dict) -> str:
    return f"{pair['lidar'] / pair['odom']:.2f}x" if pair["odom"] > 0 else "-"


def print_row(row: dict) -> None:
    name = f"{row['world']} seed {row['seed']}{' rolling' if row['rolling'] else ''}"
    ate = row["ate_m"]
    parts = [
        f"{name:<26} {row['path_m']:6.1f} m {row['scans']:5d} scans",
        f"ATE odom {ate['odom']:.3f} lidar {ate['lidar']:.3f} m ({_ratio(ate)})",
    ]
    for span, pair in row["drift_pct"].items():
        parts.append(f"drift/{span} odom {pair['odom']:.2f} lidar {pair['lidar']:.2f} % ({_ratio(pair)})")
    parts.append(f"KISS-ICP {row['lidar_ms_per_scan']:.0f} ms/scan wall, {row['lidar_cpu_ms_per_scan']:.0f} ms CPU")
    print(" | ".join(parts), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--world", choices=("procedural", "gm-kum"), help="one world (default: both, DEFAULT_RECORDINGS)")
    ap.add_argument("--seeds", type=int, nargs="+", help="simulator seeds (with --world)")
    ap.add_argument("--duration", type=float, help="seconds of driving (default: the whole route)")
    ap.add_argument("--voxel", type=float, help="KISS-ICP voxel (default: odometry.voxel_m)")
    ap.add_argument("--rolling", action="store_true", help="scans with per-point times, deskewed")
    results.add_arguments(ap)
    args = ap.parse_args()
    config = OdometryConfig() if args.voxel is None else OdometryConfig(voxel_m=args.voxel)
    if args.world:
        recordings = [(args.world, s) for s in (args.seeds or [20])]
    else:
        recordings = list(DEFAULT_RECORDINGS)
    variant = f"{recordings[0][0]}-{recordings[0][1]}" if len(recordings) == 1 else None
    if args.rolling:
        variant = f"{variant}-rolling" if variant else "rolling"
    run = results.start("odometry", variant=variant)
    print(f"KISS-ICP voxel {config.voxel_m} m, max range {config.max_range_m} m; ratio = lidar / odom", flush=True)
    rows = []
    for world, seed in recordings:
        row = measure(world, seed, args.duration, config, args.rolling)
        print_row(row)
        rows.append(row)
    print(f"saved {run.save({'config': config.model_dump(), 'rows': rows}, directory=args.results)}")


if __name__ == "__main__":
    main()
