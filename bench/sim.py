"""Simulator rendering speed: the current camera and LiDAR renderers against the ones before
the speed-up (bench/sim_reference.py), side by side in one run on the same frames.

Renders N frames of each sensor along the default procedural mine's route (40 s mission, its
deposits placed) at the default configuration (640x480 camera through plumb_bob distortion
with shadows; 64x1024 LiDAR) and at a reduced one. Prints CPU seconds per frame (the honest
measure on a shared machine; wall time is printed too), the old/new ratio, how far the new
images are from the old ones with the sensor noise switched off, and the estimated time to
simulate the default 40 s mission and a 30-minute one with the camera at 1 Hz.

    PYTHONPATH=. python bench/sim.py [--frames 5] [--world procedural|gm-kum]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]
from sim_reference import reference_render, reference_scan  # noqa: E402

from bench import results  # noqa: E402
from explorer.sim.config import SimConfig  # noqa: E402
from explorer.sim.run import build_world, sensor_mounts, sensor_times  # noqa: E402
from explorer.sim.sensors import CameraRenderer, LidarScanner, camera_model  # noqa: E402
from explorer.sim.trajectory import Trajectory  # noqa: E402
from explorer.sim.world import place_deposits  # noqa: E402


def _timed(fn, frames: int) -> tuple[float, float]:
    """(CPU s, wall s) per call of fn(k) over k < frames."""
    tic, cpu = time.perf_counter(), time.process_time()
    for k in range(frames):
        fn(k)
    return (time.process_time() - cpu) / frames, (time.perf_counter() - tic) / frames


def measure(config: SimConfig, world, frames: int) -> dict[str, float]:
    cam = camera_model(config)
    mounts = sensor_mounts(config)
    traj = Trajectory(world.route, config, config.seed)
    T_wb = traj.poses(np.linspace(0.5, config.duration_s - 1.0, frames))
    renderer = CameraRenderer(world, cam, config)
    quiet = config.model_copy(update={"pixel_noise": 0.0})
    quiet_renderer = CameraRenderer(world, cam, quiet)
    quiet_renderer.rays_cam = renderer.rays_cam

    def pose(k):
        light = T_wb[k] @ mounts["T_base_light"]
        return T_wb[k] @ mounts["T_base_camera"], light[:3, 3], light[:3, 0]

    renderer.render(*pose(0), np.random.default_rng(0))  # warm-up: BVH build, corner table
    out: dict[str, float] = {}
    # Interleaved rounds so that a change of machine load hits both renderers alike.
    new_cpu = old_cpu = new_wall = old_wall = 0.0
    for _ in range(2):
        c, w = _timed(lambda k: renderer.render(*pose(k), np.random.default_rng(k)), frames)
        new_cpu, new_wall = new_cpu + c / 2, new_wall + w / 2
        c, w = _timed(
            lambda k: reference_render(
                world, cam, config, *pose(k), np.random.default_rng(k), rays_cam=renderer.rays_cam
            ),
            frames,
        )
        old_cpu, old_wall = old_cpu + c / 2, old_wall + w / 2
    out.update(cam_new_cpu=new_cpu, cam_old_cpu=old_cpu, cam_new_wall=new_wall, cam_old_wall=old_wall)
    diffs, labels_equal = [], True
    for k in range(frames):
        a = quiet_renderer.render(*pose(k), np.random.default_rng(k))
        b = reference_render(world, cam, quiet, *pose(k), np.random.default_rng(k), rays_cam=renderer.rays_cam)
        diffs.append(np.abs(a.image.astype(np.int16) - b.image).max(axis=2))
        labels_equal &= bool(np.array_equal(a.labels, b.labels))
    d = np.stack(diffs)
    out.update(
        diff_frac=float((d > 0).mean()),
        diff_frac2=float((d > 1).mean()),
        diff_max=int(d.max()),
        labels_equal=labels_equal,
    )

    scanner = LidarScanner(world, config)
    dirs64 = scanner.dirs_lidar.astype(np.float64)
    out["lid_new_cpu"], out["lid_new_wall"] = _timed(
        lambda k: scanner.scan(T_wb[k] @ mounts["T_base_lidar"], np.random.default_rng(k)), frames
    )
    out["lid_old_cpu"], out["lid_old_wall"] = _timed(
        lambda k: reference_scan(world, config, dirs64, T_wb[k] @ mounts["T_base_lidar"], np.random.default_rng(k)),
        frames,
    )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--world", default="procedural")
    results.add_arguments(ap)
    args = ap.parse_args()
    run = results.start("sim", variant=None if args.world == "procedural" else args.world)
    default = SimConfig(world=args.world, duration_s=40.0)
    tic = time.perf_counter()
    world = build_world(default)
    build_s = time.perf_counter() - tic
    traj = Trajectory(world.route, default, default.seed)
    T_wc = traj.poses(sensor_times(default)["camera"]) @ sensor_mounts(default)["T_base_camera"]
    world.set_deposits(
        place_deposits(
            world, traj.driven_range(), T_wc, camera_model(default), default, np.random.default_rng([default.seed, 2])
        )
    )
    print(
        f"world {args.world}: {world.triangles.shape[0]} triangles, {len(world.deposits)} deposits, built in {build_s:.1f} s"
    )
    rows = []
    for name, cfg in (
        ("default 640x480, 64x1024", default),
        (
            "small 320x240, 32x512",
            default.model_copy(
                update={"camera_width": 320, "camera_height": 240, "lidar_beams": 32, "lidar_columns": 512}
            ),
        ),
    ):
        rows.append((name, measure(cfg, world, args.frames)))
    print(
        f"{'config':<26} {'camera CPU s/frame':>22} {'x faster':>8} {'(wall)':>13} {'LiDAR CPU s/scan':>22} {'x faster':>8}"
    )
    print(f"{'':<26} {'old':>10} {'new':>11} {'':>8} {'old':>6} {'new':>6} {'old':>10} {'new':>11}")
    for name, m in rows:
        print(
            f"{name:<26} {m['cam_old_cpu']:>10.3f} {m['cam_new_cpu']:>11.3f} "
            f"{m['cam_old_cpu'] / m['cam_new_cpu']:>8.2f} {m['cam_old_wall']:>6.2f} {m['cam_new_wall']:>6.2f} "
            f"{m['lid_old_cpu']:>10.3f} {m['lid_new_cpu']:>11.3f} {m['lid_old_cpu'] / m['lid_new_cpu']:>8.2f}"
        )
    for name, m in rows:
        print(
            f"{name}: noise-free images differ from the old renderer's in {100 * m['diff_frac']:.4f} % of pixels "
            f"({100 * m['diff_frac2']:.5f} % by more than 1 DN, at most {m['diff_max']} DN); label images identical: {m['labels_equal']}"
        )
    print(
        f"load average while measuring: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (CPU seconds are inflated under load, wall more so)"
    )
    base = rows[0][1]
    for label, dur, cam_hz in (
        ("default 40 s mission", 40.0, default.camera_rate_hz),
        ("30-minute mission, camera 1 Hz", 1800.0, 1.0),
    ):
        for which in ("old", "new"):
            est = dur * cam_hz * base[f"cam_{which}_cpu"] + dur * default.lidar_rate_hz * base[f"lid_{which}_cpu"]
            print(f"estimated sensor rendering CPU for the {label}, {which} renderer: {est:.0f} s")
    figures = {
        "world": args.world,
        "frames": args.frames,
        "triangles": int(world.triangles.shape[0]),
        "deposits": len(world.deposits),
        "camera_rate_hz": default.camera_rate_hz,
        "lidar_rate_hz": default.lidar_rate_hz,
        "configs": [{"config": name, **m} for name, m in rows],
    }
    print(f"saved {run.save(figures, directory=args.results)}")


if __name__ == "__main__":
    main()
