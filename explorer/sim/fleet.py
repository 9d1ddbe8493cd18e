"""A fleet's recordings: several robots drive different parts of one simulated mine (issue 23, part 6).

The mine is the network layout (two parallel drifts A and B joined by cross-cuts, docs/simulator.md)
and its loop route: A out, the far cross-cut, B back, the first cross-cut, A again. Each robot
drives one stretch of that loop, given as arc lengths relative to an anchor on it:
- `loop_start`: the start of A;
- `junction_return`: where the loop comes back into A through the first cross-cut, so a stretch
  [-(spacing + lead), overlap] drives the end of B, the cross-cut, and `overlap` metres of A that a
  robot on A drove too: the two routes overlap at the junction.

Every robot has its own random streams (sensor noise, speed and weave, odometry drift: its `seed`),
its own odometry, whose frame starts at the robot's start pose (T_odom_base(0) = I, as wheel and
LiDAR odometry do), and its own drift settings. The start pose T_world_odom is either told to the
pipeline (a surveyed start) or not (then only a map-to-map alignment can recover it).

The ground truth is shared: one set of deposits, placed beside every robot's stretch from one
random stream, with ids 1..N over the whole fleet. Each robot's ground_truth.json (world frame)
lists the deposits its own camera saw, by the rule the placement keeps a deposit with (some camera
frame sees its centre unoccluded within `deposit_max_view_m`), with its own view counts.

Outputs under out_dir: `<robot>/bag/`, `<robot>/ground_truth.json`, `<robot>/preview.png` per
robot, `fleet.json` (robots, their true and told start poses, the driven overlap between every
pair, every deposit with the robots that saw it) and `fleet_config.yaml` (the FleetSimConfig used).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.spatial import cKDTree

from explorer.sim.config import SimConfig
from explorer.sim.run import (
    Drive,
    build_world,
    deposit_ground_truth,
    ground_truth_record,
    record_drive,
    resolved_layout,
    sensor_mounts,
    sensor_times,
)
from explorer.sim.trajectory import Route, Trajectory, odometry
from explorer.sim.world import World, camera_sees, place_deposits

FLEET_FORMAT = "explorer-sim-fleet"
FLEET_VERSION = 1


class FleetRobot(BaseModel):
    """One robot of a fleet: its stretch of the loop, its random streams and its odometry."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=r"^[a-z][a-z0-9_-]{0,31}$", description="the Explorer's name (its handover keys)")
    anchor: Literal["loop_start", "junction_return"] = Field(
        "loop_start", description="point of the loop route the stretch is measured from"
    )
    from_m: float = Field(description="start of the stretch, metres of loop arc length from the anchor")
    to_m: float = Field(description="end of the stretch, metres from the anchor")
    seed: int = Field(ge=0, description="this robot's random streams: sensor noise, speed, weave, odometry drift")
    start_pose_told: bool = Field(
        True, description="false: the pipeline is not given T_world_odom (the alignment must find it)"
    )
    odom_drift: bool = False
    odom_yaw_drift_deg_per_m: float = Field(0.05, ge=0.0)
    odom_scale_error: float = 0.005

    @model_validator(mode="after")
    def _ordered(self) -> FleetRobot:
        if self.to_m - self.from_m < 2.0:
            raise ValueError(f"robot {self.name}: the stretch [{self.from_m}, {self.to_m}] m is shorter than 2 m")
        return self


class FleetSimConfig(BaseModel):
    """The shared mine and sensors (`sim`, a network layout; its `seed` builds the mine and places
    the deposits, its duration is ignored: each robot drives its stretch to the end) and the robots."""

    model_config = ConfigDict(extra="forbid")

    sim: SimConfig
    robots: list[FleetRobot] = Field(min_length=1)

    @model_validator(mode="after")
    def _check(self) -> FleetSimConfig:
        if resolved_layout(self.sim) != "network":
            raise ValueError("a fleet drives the network layout: set sim.layout = network")
        if self.sim.world != "procedural" or self.sim.world_yaw_deg != 0.0:
            raise ValueError("a fleet drives the procedural network mine, unturned (world_yaw_deg = 0)")
        names = [r.name for r in self.robots]
        if len(set(names)) != len(names):
            raise ValueError(f"robot names must differ: {names}")
        return self


# The oracle segmenter's pixel settings (see.*, tuned at 640x480) for fleet_mine's 320x240 camera:
# half the image side halves its pixel scales, and a_min_px (an area) is quartered. At the
# defaults, recall on these recordings was 0.35-0.82 (docs/fleet.md).
HALF_RESOLUTION_OVERRIDES = (
    "see.a_min_px=50",
    "see.oracle.erode_px=1",
    "see.oracle.blur_sigma_px=1.5",
    "see.oracle.noise_scale_px=3",
    "see.oracle.miss_scale_px=15",
    "see.oracle.false_blob_scale_px=6",
)


def fleet_mine(**overrides) -> SimConfig:
    """A compact network mine for fleets: 200 m of drifts, 15 m apart, one middle cross-cut
    (A about 82 m, B 72 m), small sensors (320x240 camera at 2 Hz, 32 x 512 LiDAR at 5 Hz) so a
    minute of driving per robot renders in a few minutes of CPU. `overrides` set SimConfig fields."""
    base = dict(
        layout="network",
        total_length_m=200.0,
        network_spacing_m=15.0,
        n_junctions=1,
        first_junction_m=10.0,
        camera_width=320,
        camera_height=240,
        camera_rate_hz=2.0,
        lidar_beams=32,
        lidar_columns=512,
        lidar_rate_hz=5.0,
        odom_rate_hz=20.0,
        deposits_per_10m=4.0,
    )
    base.update(overrides)
    return SimConfig(**base)


def two_robot_fleet(
    sim: SimConfig | None = None,
    overlap_m: float = 20.0,
    overlapping: bool = True,
    lead_m: float = 5.0,
    apart_m: float = 30.0,
    told: bool = False,
    drift: bool = False,
    names: tuple[str, str] = ("alpha", "bravo"),
) -> FleetSimConfig:
    """Two robots: the first drives A from its start past the first junction and `overlap_m` beyond
    it; the second drives `lead_m` of B, the first cross-cut and `overlap_m` of A (the routes
    overlap at the junction and along A). overlapping=False: the second drives as far along B,
    ending `apart_m` before the cross-cut, and never enters it. told: the second robot's start pose
    is given to the pipeline (the first's always is: it is the mission frame's reference)."""
    sim = sim or fleet_mine()
    spacing = sim.network_spacing_m
    first_end = sim.first_junction_m + overlap_m + 3.0
    second = (
        (-(spacing + lead_m), overlap_m)
        if overlapping
        else (-(spacing + apart_m + lead_m + overlap_m + spacing), -(spacing + apart_m))
    )
    return FleetSimConfig(
        sim=sim,
        robots=[
            FleetRobot(
                name=names[0],
                anchor="loop_start",
                from_m=sim.start_offset_m,
                to_m=first_end,
                seed=sim.seed * 100 + 1,
                odom_drift=drift,
            ),
            FleetRobot(
                name=names[1],
                anchor="junction_return",
                from_m=second[0],
                to_m=second[1],
                seed=sim.seed * 100 + 2,
                start_pose_told=told,
                odom_drift=drift,
            ),
        ],
    )


def anchors(world: World, config: SimConfig) -> dict[str, float]:
    """Loop arc lengths (m) of the anchors: `loop_start` 0, `junction_return` where the loop comes
    back to A's first junction (the first cross-cut's end on A, world.drifts[2][0]) after B."""
    route = world.route
    junction = world.drifts[2][0]
    length_a = float(np.linalg.norm(np.diff(world.drifts[0], axis=0), axis=1).sum())
    later = route.s > length_a + config.network_spacing_m
    d = np.linalg.norm(route.xyz[:, :2] - junction, axis=1)
    d[~later] = np.inf
    return {"loop_start": 0.0, "junction_return": float(route.s[int(np.argmin(d))])}


def stretch_route(loop: Route, s0: float, s1: float) -> Route:
    """The part [s0, s1] (m of arc length, clipped to the loop) of the smoothed loop as its own route."""
    s0, s1 = max(s0, 0.0), min(s1, loop.length)
    s = np.arange(s0, s1, 0.05)
    return Route.from_polyline(loop.at(np.append(s, s1)), step=0.05, smooth_m=0.0)


def driven_overlap_m(a: np.ndarray, b: np.ndarray, width: float, step: float = 0.25) -> float:
    """Metres of path b (K, 3) that run within `width` / 2 of path a (J, 3) in plan view, both
    sampled every `step` metres: how far two robots drove the same drift."""
    d, _ = cKDTree(a[:, :2]).query(b[:, :2])
    return float((d <= width / 2).sum() * step)


def _robot_config(sim: SimConfig, robot: FleetRobot, route: Route) -> SimConfig:
    # Drive the whole stretch: at the nominal speed less its 8 % ripple, stopping at its end.
    duration = max((route.length - 0.5) / sim.speed_mps, 1.0)
    tree = sim.model_dump()
    tree.update(
        seed=robot.seed,
        duration_s=duration,
        start_offset_m=0.0,
        odom_drift=robot.odom_drift,
        odom_yaw_drift_deg_per_m=robot.odom_yaw_drift_deg_per_m,
        odom_scale_error=robot.odom_scale_error,
    )
    return SimConfig.model_validate(tree)


def simulate_fleet(fleet: FleetSimConfig, out_dir: Path, progress: bool = True) -> dict:
    """Record every robot of `fleet` through one mine; see the module docstring for the outputs.
    Returns the fleet.json object."""
    from explorer.sim.preview import ContactSheet, write_preview
    from explorer.sim.sensors import camera_model

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sim = fleet.sim
    tic = time.perf_counter()
    world = build_world(sim)
    at = anchors(world, sim)
    cam = camera_model(sim)
    mounts = sensor_mounts(sim)
    plans = []
    for robot in fleet.robots:
        s0, s1 = at[robot.anchor] + robot.from_m, at[robot.anchor] + robot.to_m
        route = stretch_route(world.route, s0, s1)
        config = _robot_config(sim, robot, route)
        traj = Trajectory(route, config, config.seed)
        times = sensor_times(config)
        T_wb_cam = traj.poses(times["camera"])
        lo, hi = traj.driven_range()
        plans.append((robot, config, traj, times, T_wb_cam, (max(s0, 0.0) + lo, max(s0, 0.0) + hi)))
    all_cameras = np.concatenate([p[4] for p in plans]) @ mounts["T_base_camera"]
    deposits = place_deposits(world, [p[5] for p in plans], all_cameras, cam, sim, np.random.default_rng([sim.seed, 2]))
    world.set_deposits(deposits)
    truth = {d.id: deposit_ground_truth(world, d, sim.seed) for d in deposits}

    robots_out, seen_by = [], {d.id: [] for d in deposits}
    paths = {}
    for robot, config, traj, times, T_wb_cam, driven in plans:
        T_wb_odo = traj.poses(times["odom"])
        T_world_odom = T_wb_odo[0].copy()
        # The odometry frame starts at the robot's start pose; drift integrates from there.
        T_ob_odo = np.linalg.inv(T_world_odom) @ odometry(T_wb_odo, config, config.seed)
        drive = Drive(times, traj.poses(times["lidar"]), T_wb_cam, T_ob_odo, T_wb_odo, traj)
        sheet = ContactSheet(n_slots=6, n_frames=len(times["camera"]))
        robot_dir = out_dir / robot.name
        robot_dir.mkdir(parents=True, exist_ok=True)
        frames, pixels, hits, _ = record_drive(
            world, robot_dir / "bag", config, config.seed, mounts, cam, drive, deposits, sheet, progress
        )
        T_wc = T_wb_cam @ mounts["T_base_camera"]
        mine = [
            d for d in deposits if camera_sees(world, d, T_wc[:, :3, :3], T_wc[:, :3, 3], cam, sim.deposit_max_view_m)
        ]
        entries = []
        for d in mine:
            seen_by[d.id].append(robot.name)
            entries.append(
                {
                    **truth[d.id],
                    "camera_frames_seen": frames[d.id],
                    "max_pixels": pixels[d.id],
                    "lidar_points": hits[d.id],
                }
            )
        gt = ground_truth_record(world, config, mine, entries, driven, mounts, cam, times)
        gt["fleet"] = {
            "robot": robot.name,
            "T_world_odom": T_world_odom.tolist(),
            "start_pose_told": robot.start_pose_told,
        }
        (robot_dir / "ground_truth.json").write_text(json.dumps(gt, indent=1))
        write_preview(robot_dir / "preview.png", sheet, world, traj, gt)
        paths[robot.name] = traj.route.at(np.arange(0.0, traj.route.length, 0.25))
        robots_out.append(
            {
                "name": robot.name,
                "dir": robot.name,
                "seed": robot.seed,
                "driven_m": list(driven),
                "duration_s": config.duration_s,
                "T_world_odom": T_world_odom.tolist(),
                "start_pose_told": robot.start_pose_told,
                "odom_drift": robot.odom_drift,
                "deposits_seen": [d.id for d in mine],
            }
        )
    overlaps = {
        f"{a}/{b}": driven_overlap_m(paths[a], paths[b], sim.drift_width_m) for a in paths for b in paths if a < b
    }
    record = {
        "format": FLEET_FORMAT,
        "version": FLEET_VERSION,
        "seed": sim.seed,
        "frame_id": "world",
        "robots": robots_out,
        "driven_overlap_m": overlaps,
        "deposits": [{**truth[d.id], "seen_by": seen_by[d.id]} for d in deposits],
        "seconds": time.perf_counter() - tic,
    }
    (out_dir / "fleet.json").write_text(json.dumps(record, indent=1))
    (out_dir / "fleet_config.yaml").write_text(yaml.safe_dump(fleet.model_dump(mode="json"), sort_keys=False))
    return record
