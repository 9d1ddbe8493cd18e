"""Simulator rendering speed: camera and LiDAR frames per second, side by side in one run.

Renders N frames of each sensor along the default procedural mine's route at the default
configuration (640x480 camera through plumb_bob distortion with shadows; 64x1024 LiDAR) and
at a reduced one, and prints frames per second, the ratio to the sensors' real-time rates
(10 Hz each), and the estimated wall time to simulate the default recording.

    PYTHONPATH=. python bench/sim.py [--frames 10] [--world procedural|gm-kum]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from explorer.sim.config import SimConfig
from explorer.sim.run import build_world, sensor_mounts
from explorer.sim.sensors import CameraRenderer, LidarScanner, camera_model
from explorer.sim.trajectory import Trajectory


def measure(config: SimConfig, world, frames: int) -> dict[str, float]:
    cam = camera_model(config)
    mounts = sensor_mounts(config)
    traj = Trajectory(world.route, config, config.seed)
    t = np.linspace(0.5, min(config.duration_s, 20.0), frames)
    T_wb = traj.poses(t)
    tic = time.perf_counter()
    renderer = CameraRenderer(world, cam, config)
    setup = time.perf_counter() - tic
    renderer.render(T_wb[0] @ mounts["T_base_camera"], (T_wb[0] @ mounts["T_base_light"])[:3, 3], (T_wb[0] @ mounts["T_base_light"])[:3, 0], np.random.default_rng(0))  # warm-up: BVH build
    tic = time.perf_counter()
    for k in range(frames):
        light = T_wb[k] @ mounts["T_base_light"]
        renderer.render(T_wb[k] @ mounts["T_base_camera"], light[:3, 3], light[:3, 0], np.random.default_rng(k))
    cam_s = (time.perf_counter() - tic) / frames
    scanner = LidarScanner(world, config)
    tic = time.perf_counter()
    for k in range(frames):
        scanner.scan(T_wb[k] @ mounts["T_base_lidar"], np.random.default_rng(k))
    lid_s = (time.perf_counter() - tic) / frames
    return {"camera_fps": 1.0 / cam_s, "lidar_fps": 1.0 / lid_s, "ray_setup_s": setup}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--world", default="procedural")
    args = ap.parse_args()
    default = SimConfig(world=args.world)
    tic = time.perf_counter()
    world = build_world(default)
    build_s = time.perf_counter() - tic
    print(f"world {args.world}: {world.triangles.shape[0]} triangles, built in {build_s:.1f} s")
    rows = []
    for name, cfg in (("default 640x480, 64x1024", default), ("small 320x240, 32x512", default.model_copy(update={"camera_width": 320, "camera_height": 240, "lidar_beams": 32, "lidar_columns": 512}))):
        m = measure(cfg, world, args.frames)
        rows.append((name, m))
    base = rows[0][1]
    print(f"{'config':<26} {'camera fps':>10} {'x realtime':>10} {'lidar fps':>10} {'x realtime':>10} {'cam vs default':>14}")
    for name, m in rows:
        print(f"{name:<26} {m['camera_fps']:>10.2f} {m['camera_fps'] / default.camera_rate_hz:>10.2f} {m['lidar_fps']:>10.2f} {m['lidar_fps'] / default.lidar_rate_hz:>10.2f} {m['camera_fps'] / base['camera_fps']:>14.2f}")
    d = default.duration_s
    est = d * default.camera_rate_hz / base["camera_fps"] + d * default.lidar_rate_hz / base["lidar_fps"] + build_s
    print(f"estimated simulate() wall time for the default {d:.0f} s recording: {est:.0f} s (sensor rendering + world build; bag writing extra)")


if __name__ == "__main__":
    main()
