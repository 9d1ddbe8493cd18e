"""Simulation driver: world -> trajectory -> deposits -> rendered streams -> bag + ground truth.

`simulate(config, out_dir)` writes out_dir/bag/ (rosbag2, MCAP), out_dir/ground_truth.json,
out_dir/sim_config.yaml and out_dir/preview.png, with one progress bar over the sensor frames.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from explorer.datasets.ground_truth import GT_FORMAT
from explorer.sim.config import SimConfig
from explorer.sim.deposits import MINERALS
from explorer.sim.trajectory import Route, Trajectory, mount_transform, odometry
from explorer.sim.world import World, place_deposits

GM_KUM_PATH = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "worlds" / "GM-KUM.stl"
GT_VERSION = 1


def build_world(config: SimConfig) -> World:
    """The mesh and route named by config.world (procedural | gm-kum | mesh path), no deposits yet."""
    if config.world == "procedural":
        from explorer.sim.layout import procedural_layout
        from explorer.sim.mesh import build_drift_mesh

        rng = np.random.default_rng([config.seed, 1])
        if resolved_layout(config) == "network":
            from explorer.sim.layout import network_layout

            drifts, centre = network_layout(config, rng)
            verts, tris = build_drift_mesh(config, drifts, config.seed, tile_m=20.0)
            # Wider smoothing: the route turns 90 degrees at each cross-cut junction.
            route = Route.from_polyline(np.column_stack([centre, np.zeros(len(centre))]), smooth_m=1.5)
        else:
            drifts = procedural_layout(config, rng)
            verts, tris = build_drift_mesh(config, drifts, config.seed)
            route = Route.from_polyline(np.column_stack([drifts[0], np.zeros(len(drifts[0]))]))
        world = World("procedural", verts, tris, route, config.seed)
        world.drifts = drifts
        return world
    from explorer.sim.meshworld import load_mesh_world

    path = GM_KUM_PATH.resolve() if config.world == "gm-kum" else Path(config.world)
    return load_mesh_world(path, config)


def resolved_layout(config: SimConfig) -> str:
    """The procedural layout config.layout names; "auto" is network from 500 m of drifts."""
    if config.layout == "auto":
        return "network" if config.total_length_m >= 500.0 else "straight"
    return config.layout


def sensor_mounts(config: SimConfig) -> dict[str, np.ndarray]:
    """T_base_lidar, T_base_camera (optical), T_camera_lidar, T_base_light, each (4, 4)."""
    T_base_lidar = mount_transform(config.lidar_xyz, config.lidar_rpy_deg)
    T_base_camera = mount_transform(config.camera_xyz, config.camera_rpy_deg, optical=True)
    T_base_light = mount_transform(config.headlight_xyz, (0.0, config.headlight_pitch_deg, 0.0))
    return {
        "T_base_lidar": T_base_lidar,
        "T_base_camera": T_base_camera,
        "T_camera_lidar": np.linalg.inv(T_base_camera) @ T_base_lidar,
        "T_base_light": T_base_light,
    }


def sensor_times(config: SimConfig) -> dict[str, np.ndarray]:
    """Capture times (seconds from the start) per stream on their own, unsynchronised clocks."""
    d = config.duration_s
    cam_period = (1.0 / config.camera_rate_hz) * (1.0 + config.camera_clock_ppm * 1e-6)
    cam = config.camera_phase_s + cam_period * np.arange(int(np.floor((d - config.camera_phase_s) / cam_period)) + 1)
    lid = (
        config.lidar_phase_s
        + np.arange(int(np.floor((d - config.lidar_phase_s) * config.lidar_rate_hz)) + 1) / config.lidar_rate_hz
    )
    odo = np.arange(int(np.floor(d * config.odom_rate_hz)) + 1) / config.odom_rate_hz
    return {"camera": cam[cam <= d], "lidar": lid[lid <= d], "odom": odo}


@dataclass
class SimResult:
    out_dir: Path
    n_camera: int
    n_lidar: int
    n_odom: int
    n_deposits: int
    seconds: dict = field(default_factory=dict)


def world_rotation(yaw_deg: float) -> np.ndarray:
    """T_world_mine (4, 4): the rotation by yaw_deg (degrees, counter-clockwise seen from +z)
    about the vertical axis through the origin, from the frame the mine is built and rendered in
    to the `world` frame the recording publishes. Identity (exactly) at 0."""
    T = np.eye(4)
    if yaw_deg != 0.0:
        T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    return T


def rotate_ground_truth(gt: dict, T_world_mine: np.ndarray) -> dict:
    """A copy of a ground_truth.json object with every world-frame quantity (deposit centroids,
    normals, rectangles, surface cells, shape centres and axes, the route polyline) mapped by T_world_mine
    (4, 4, a rotation about z). Body-frame data (mounts, camera) and scalars stay as they are."""
    import copy

    R = T_world_mine[:3, :3]
    t = T_world_mine[:3, 3]
    out = copy.deepcopy(gt)

    def point(p):
        return (R @ np.asarray(p, dtype=np.float64) + t).tolist()

    def vector(v):
        return (R @ np.asarray(v, dtype=np.float64)).tolist()

    for d in out["deposits"]:
        d["centroid"] = point(d["centroid"])
        d["normal"] = vector(d["normal"])
        d["rectangle"] = [point(c) for c in d["rectangle"]]
        cells = d.get("surface_cells")
        if cells is not None:
            cells["xyz"] = [point(p) for p in cells["xyz"]]
            cells["normal"] = [vector(v) for v in cells["normal"]]
        shape = d.get("shape", {})
        if "center" in shape:
            shape["center"] = point(shape["center"])
        for key in ("normal", "t1", "t2"):
            if key in shape:
                shape[key] = vector(shape[key])
    route = out.get("route", {})
    if "polyline" in route:
        route["polyline"] = np.round(np.asarray([point(p) for p in route["polyline"]]), 3).tolist()
    return out


def surface_normal(world: World, triangles: np.ndarray, weights: np.ndarray, towards: np.ndarray) -> np.ndarray:
    """Area-weighted mean of the mesh face normals under a deposit: triangles (M,) of its surface
    samples, weights (M,) their areas, each face normal first turned to the side of `towards`
    (3,) (mesh windings need not be consistent). Unit (3,)."""
    n = world.tri_normals[triangles]
    n = np.where((n @ towards)[:, None] < 0, -n, n)
    mean = (weights[:, None] * n).sum(axis=0)
    return mean / np.linalg.norm(mean)


SURFACE_CELL_M = 0.1


def surface_cells(
    points: np.ndarray,
    face_normals: np.ndarray,
    weights: np.ndarray,
    origin: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
    cell_m: float = SURFACE_CELL_M,
) -> dict:
    """The deposit's true surface, coarsely: its samples (M, 3) binned into cell_m squares of
    the in-plane basis (e1, e2) about origin; per occupied cell the area-weighted mean point,
    the area-weighted mean of the face normals (M, 3) of its samples (unit) and its area (the
    weights (M,), m^2). JSON-ready: {"cell_m", "xyz": (K, 3), "normal": (K, 3), "area": (K,)}.

    A deposit on a curved face has no one normal: the deposit's mean normal is a compromise that
    a polygon covering part of it cannot match (GM-KUM veins across a bend: 12-24 degrees, see
    docs/geometry.md). These cells let a scorer take the true normal of the part a polygon covers."""
    rel = points - origin
    ij = np.floor(np.stack([rel @ e1, rel @ e2], axis=1) / cell_m).astype(np.int64)
    _, inv = np.unique(ij, axis=0, return_inverse=True)
    inv = inv.ravel()
    area = np.bincount(inv, weights)
    xyz = np.stack([np.bincount(inv, weights * points[:, k]) for k in range(3)], axis=1) / area[:, None]
    n = np.stack([np.bincount(inv, weights * face_normals[:, k]) for k in range(3)], axis=1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return {
        "cell_m": cell_m,
        "xyz": np.round(xyz, 4).tolist(),
        "normal": np.round(n, 5).tolist(),
        "area": np.round(area, 6).tolist(),
    }


def deposit_ground_truth(world: World, dep, seed: int) -> dict:
    """Centroid, normal (into the drift), minimum-area rectangle (4 corners, 3D) and area of one
    deposit, measured on dense samples of its surface.

    The normal is the area-weighted mean normal of the mesh surface the deposit covers, not a
    plane fitted to its samples: a vein is a strip a few centimetres wide, and the plane
    through a thin strip on a curved wall is nearly undetermined about the strip's axis (on
    GM-KUM such fits came out 51-89 degrees from the wall). The deposit lies *on* the wall; the
    wall's normal is the direction an Inspector must face and the one the simulator placed it
    with. For a broad patch the two agree (`pca_normal_deg` records the difference)."""
    import cv2

    pts, area, tris, weights = world.deposit_surface(
        dep, np.random.default_rng([seed, 31, dep.id]), return_triangles=True
    )
    if pts.shape[0] < 10:
        raise ValueError(f"deposit {dep.id} has only {pts.shape[0]} surface samples")
    centroid = pts.mean(axis=0)
    normal = surface_normal(world, tris, weights, dep.normal)
    _, _, vt = np.linalg.svd(pts - centroid, full_matrices=False)
    pca_deg = float(np.degrees(np.arccos(min(abs(float(vt[2] @ normal)), 1.0))))
    # In-plane basis by Gram-Schmidt from the deposit's long axis, as the Model stage does.
    e1 = dep.t1 - (dep.t1 @ normal) * normal
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    uv = np.stack([(pts - centroid) @ e1, (pts - centroid) @ e2], axis=1)
    rect = cv2.minAreaRect(uv.astype(np.float32))
    box = cv2.boxPoints(rect).astype(np.float64)
    corners = centroid + box[:, 0:1] * e1 + box[:, 1:2] * e2
    plane_dist = (pts - centroid) @ normal
    faces = world.tri_normals[tris]
    faces = np.where((faces @ dep.normal)[:, None] < 0, -faces, faces)
    return {
        "id": dep.id,
        "mineral": dep.mineral,
        "centroid": centroid.tolist(),
        "normal": normal.tolist(),
        "rectangle": corners.tolist(),
        "rectangle_size_m": [float(max(rect[1])), float(min(rect[1]))],
        "rectangle_area_m2": float(rect[1][0] * rect[1][1]),
        "area_m2": area,
        "plane_rms_m": float(np.sqrt(np.mean(plane_dist**2))),
        "pca_normal_deg": pca_deg,
        "shape": dep.to_json(),
        "surface_cells": surface_cells(pts, faces, weights, centroid, e1, e2),
    }


def add_surface_cells(out_dir: Path) -> bool:
    """Give each deposit of a recording made before `surface_cells` its cells, in place in
    out_dir/ground_truth.json: the world from the recording's sim_config.yaml, each deposit from
    its "shape", sampled by the same generator `deposit_ground_truth` draws from (nothing is
    rendered again; each deposit's centroid must come out as recorded, else ValueError).
    False (and the file untouched) when every deposit has them already."""
    from explorer.sim.deposits import Deposit

    path = Path(out_dir) / "ground_truth.json"
    gt = json.loads(path.read_text())
    if all("surface_cells" in d for d in gt["deposits"]):
        return False
    config = SimConfig(**yaml.safe_load((Path(out_dir) / "sim_config.yaml").read_text()))
    world = build_world(config)
    T_world_mine = world_rotation(config.world_yaw_deg)
    in_mine = rotate_ground_truth({"deposits": gt["deposits"]}, np.linalg.inv(T_world_mine))
    entries = [
        deposit_ground_truth(world, Deposit.from_json(d["shape"], int(d["id"]), d["mineral"]), config.seed)
        for d in in_mine["deposits"]
    ]
    again = rotate_ground_truth({"deposits": entries}, T_world_mine)["deposits"]
    for d, e in zip(gt["deposits"], again, strict=True):
        if not np.allclose(d["centroid"], e["centroid"], atol=1e-6):
            raise ValueError(f"{path}: deposit {d['id']} samples differently now ({d['centroid']} vs {e['centroid']})")
        d["surface_cells"] = e["surface_cells"]
    path.write_text(json.dumps(gt, indent=1))
    return True


@dataclass
class Drive:
    """One robot's drive: capture times per stream (seconds, `sensor_times`), true poses
    T_world_base (N, 4, 4) at the LiDAR and camera stamps, odometry T_odom_base and true
    T_world_base at the odometry stamps, and the trajectory (for rolling-shutter scans)."""

    times: dict[str, np.ndarray]
    T_wb_lid: np.ndarray
    T_wb_cam: np.ndarray
    T_ob_odo: np.ndarray
    T_wb_odo: np.ndarray
    traj: Trajectory


def record_drive(
    world: World,
    bag_dir: Path,
    config: SimConfig,
    seed: int,
    mounts: dict[str, np.ndarray],
    cam,
    drive: Drive,
    deposits: list,
    sheet,
    progress: bool,
) -> tuple[dict[int, int], dict[int, int], dict[int, int], dict[str, float]]:
    """Render one drive's streams through `world` and write them to a rosbag2 at bag_dir.
    Random streams are [seed, 3, k] per scan and [seed, 4, k] per image. Returns per deposit id
    the camera frames that saw it, its largest pixel count and its LiDAR returns, and the CPU
    seconds spent rendering each sensor."""
    from tqdm import tqdm

    from explorer.sim.recorder import FRAMES, BagRecorder
    from explorer.sim.sensors import CameraRenderer, LidarScanner

    renderer = CameraRenderer(world, cam, config)
    scanner = LidarScanner(world, config)
    times, T_wb_lid, T_wb_cam, T_ob_odo, T_wb_odo = (
        drive.times,
        drive.T_wb_lid,
        drive.T_wb_cam,
        drive.T_ob_odo,
        drive.T_wb_odo,
    )
    T_wc = T_wb_cam @ mounts["T_base_camera"]
    start = config.start_time_ns

    def ns(t: float) -> int:
        return start + int(round(t * 1e9))

    events = [(ns(t), 0, k) for k, t in enumerate(times["odom"])]
    events += [(ns(t), 1, k) for k, t in enumerate(times["lidar"])]
    events += [(ns(t), 2, k) for k, t in enumerate(times["camera"])]
    events.sort()
    seen_frames = {d.id: 0 for d in deposits}
    max_pixels = {d.id: 0 for d in deposits}
    lidar_hits = {d.id: 0 for d in deposits}
    render_s = {"camera": 0.0, "lidar": 0.0}
    with BagRecorder(bag_dir, compress=config.compress) as bag:
        bag.tf_static(
            start,
            [
                (FRAMES["base"], FRAMES["lidar"], mounts["T_base_lidar"]),
                (FRAMES["base"], FRAMES["camera"], mounts["T_base_camera"]),
            ],
        )
        bar = tqdm(
            total=len(times["camera"]) + len(times["lidar"]), desc="simulate", unit="frame", disable=not progress
        )
        dt = 1.0 / config.odom_rate_hz
        for stamp, kind, k in events:
            if kind == 0:
                kp, kn = max(k - 1, 0), min(k + 1, len(times["odom"]) - 1)
                for key, T in (("odom", T_ob_odo), ("gt_odom", T_wb_odo)):
                    step = np.linalg.inv(T[kp]) @ T[kn]
                    span = max(kn - kp, 1) * dt
                    bag.odometry(
                        stamp, T[k], step[:3, 3] / span, Rotation.from_matrix(step[:3, :3]).as_rotvec() / span, key=key
                    )
            elif kind == 1:
                tic = time.perf_counter()
                rng = np.random.default_rng([seed, 3, k])
                if config.lidar_rolling:
                    col_t = (
                        times["lidar"][k]
                        + np.arange(config.lidar_columns) / config.lidar_columns / config.lidar_rate_hz
                    )
                    pose = drive.traj.poses(col_t) @ mounts["T_base_lidar"]
                else:
                    pose = T_wb_lid[k] @ mounts["T_base_lidar"]
                scan = scanner.scan(pose, rng)
                render_s["lidar"] += time.perf_counter() - tic
                # A rolling scan says when each point was taken (per-point times, for deskewing).
                t_ns = (
                    np.round(scan.column * 1e9 / config.lidar_columns / config.lidar_rate_hz)
                    if config.lidar_rolling
                    else None
                )
                bag.points(stamp, scan.points, scan.intensity, t_ns)
                bag.lidar_labels(stamp, scan.labels)
                for i, c in zip(*np.unique(scan.labels[scan.labels > 0], return_counts=True), strict=True):
                    lidar_hits[int(i)] += int(c)
                bar.update()
            else:
                tic = time.perf_counter()
                T = T_wc[k]
                light = T_wb_cam[k] @ mounts["T_base_light"]
                axis = light[:3, 0]
                frame = renderer.render(T, light[:3, 3], axis, np.random.default_rng([seed, 4, k]))
                render_s["camera"] += time.perf_counter() - tic
                bag.image(stamp, frame.image)
                bag.labels(stamp, frame.labels)
                bag.camera_info(stamp, cam)
                ids, counts = np.unique(frame.labels[frame.labels > 0], return_counts=True)
                for i, c in zip(ids, counts, strict=True):
                    seen_frames[int(i)] += 1
                    max_pixels[int(i)] = max(max_pixels[int(i)], int(c))
                sheet.offer(k, stamp, frame.image, frame.labels)
                bar.update()
        bar.close()
    return seen_frames, max_pixels, lidar_hits, render_s


def ground_truth_record(
    world: World,
    config: SimConfig,
    deposits: list,
    gt_deposits: list[dict],
    driven_m: tuple[float, float],
    mounts: dict[str, np.ndarray],
    cam,
    times: dict[str, np.ndarray],
) -> dict:
    """The ground_truth.json object of one recording (docs/simulator.md): the deposits'
    entries `gt_deposits` (deposit_ground_truth plus what the recording saw of each), the route
    with the arc lengths driven along it, mounts, camera, stream and mesh sizes."""
    from explorer.sim.recorder import FRAMES

    s_lo, s_hi = driven_m
    return {
        "format": GT_FORMAT,
        "version": GT_VERSION,
        "world": world.name,
        "seed": config.seed,
        "frame_id": FRAMES["world"],
        "classes": {str(d.id): d.mineral for d in deposits},
        "minerals": list(MINERALS),
        "deposits": gt_deposits,
        "route": {
            "length_m": world.route.length,
            "driven_m": [s_lo, s_hi],
            "polyline": world.route.xyz[::20].round(3).tolist(),
        },
        "mounts": {k: v.tolist() for k, v in mounts.items()},
        "camera": {
            "width": cam.width,
            "height": cam.height,
            "K": cam.K.tolist(),
            "distortion_model": cam.distortion_model,
            "distortion": cam.distortion.tolist(),
        },
        "streams": {k: int(v.size) for k, v in times.items()},
        "mesh": {"vertices": int(world.vertices.shape[0]), "triangles": int(world.triangles.shape[0])},
    }


def simulate(config: SimConfig, out_dir: Path, progress: bool = True) -> SimResult:
    """Run the whole simulation; see the module docstring for the outputs."""
    from explorer.sim.preview import ContactSheet, write_preview
    from explorer.sim.sensors import camera_model

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    world = build_world(config)
    seconds["world"] = time.perf_counter() - t0

    cam = camera_model(config)
    mounts = sensor_mounts(config)
    traj = Trajectory(world.route, config, config.seed)
    times = sensor_times(config)
    T_wb_cam = traj.poses(times["camera"])
    T_wc = T_wb_cam @ mounts["T_base_camera"]
    t0 = time.perf_counter()
    deposits = place_deposits(world, traj.driven_range(), T_wc, cam, config, np.random.default_rng([config.seed, 2]))
    world.set_deposits(deposits)
    seconds["deposits"] = time.perf_counter() - t0

    T_wb_lid = traj.poses(times["lidar"])
    T_wb_odo = traj.poses(times["odom"])
    T_ob_odo = odometry(T_wb_odo, config, config.seed)
    # world_yaw_deg: the mine is built and rendered in its own frame and the recording's world
    # frame is that frame turned about z. Rendering is invariant under a rigid motion of the
    # whole scene (the rock's texture moves with it), so the sensor-frame streams (images,
    # scans, labels) are those of the unturned mine, exactly, and everything expressed in the
    # world frame is turned: the true poses, the odometry (its frame starts on the turned world;
    # drift integrates body-frame steps, so it turns with it) and the ground truth.
    T_world_mine = world_rotation(config.world_yaw_deg)
    if config.world_yaw_deg != 0.0:
        T_wb_odo = T_world_mine @ T_wb_odo
        T_ob_odo = T_world_mine @ T_ob_odo
    sheet = ContactSheet(n_slots=6, n_frames=len(times["camera"]))
    drive = Drive(times, T_wb_lid, T_wb_cam, T_ob_odo, T_wb_odo, traj)
    seen_frames, max_pixels, lidar_hits, render_s = record_drive(
        world, out_dir / "bag", config, config.seed, mounts, cam, drive, deposits, sheet, progress
    )
    seconds.update({f"render_{k}": v for k, v in render_s.items()})

    t0 = time.perf_counter()
    gt_deposits = []
    for dep in deposits:
        entry = deposit_ground_truth(world, dep, config.seed)
        entry.update(
            {
                "camera_frames_seen": seen_frames[dep.id],
                "max_pixels": max_pixels[dep.id],
                "lidar_points": lidar_hits[dep.id],
            }
        )
        gt_deposits.append(entry)
    gt = ground_truth_record(world, config, deposits, gt_deposits, traj.driven_range(), mounts, cam, times)
    gt_world = gt
    if config.world_yaw_deg != 0.0:
        gt_world = rotate_ground_truth(gt, T_world_mine)
        gt_world["world_yaw_deg"] = config.world_yaw_deg
    (out_dir / "ground_truth.json").write_text(json.dumps(gt_world, indent=1))
    (out_dir / "sim_config.yaml").write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
    # The top view is drawn in the mine's own frame (the same picture at any world_yaw_deg).
    write_preview(out_dir / "preview.png", sheet, world, traj, gt)
    seconds["ground_truth"] = time.perf_counter() - t0
    return SimResult(
        out_dir=out_dir,
        n_camera=int(times["camera"].size),
        n_lidar=int(times["lidar"].size),
        n_odom=int(times["odom"].size),
        n_deposits=len(deposits),
        seconds=seconds,
    )
