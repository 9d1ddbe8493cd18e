"""An analytic test scene for the geometry stages: a straight box-shaped drift with flat
rectangular deposits on its side walls, a LiDAR and a camera ray-cast against it exactly.

This is not the simulator (`explorer.sim`): no meshes, no shading; it exists so Locate, Track,
Model and Plan can be tested and benchmarked end to end with exact ground truth and no I/O.

World frame: x along the drift, y across (walls at y = +/- half_width), z up (floor z = 0,
roof z = height). LiDAR frame: x forward, y left, z up; the robot's pose is the LiDAR's.
Camera optical frame (x right, y down, z forward) sits at the LiDAR with `T_CAMERA_LIDAR`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from explorer.camera import CameraModel
from explorer.evaluate import Deposit

T_CAMERA_LIDAR = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.05], [1.0, 0.0, 0.0, -0.08], [0.0, 0.0, 0.0, 1.0]]
)
"""LiDAR -> camera: the camera 5 cm above and 8 cm ahead of the LiDAR, looking along its x."""


@dataclass(frozen=True)
class WallPatch:
    """A deposit: rectangle on the wall y = side * half_width, x in [x0, x1], z in [z0, z1]."""

    deposit_id: int
    label: int
    mineral: str
    side: int  # +1 left wall, -1 right wall
    x0: float
    x1: float
    z0: float
    z1: float


@dataclass
class DriftScene:
    half_width: float = 2.0
    height: float = 3.0
    x_min: float = -5.0
    x_max: float = 25.0
    patches: list[WallPatch] = field(
        default_factory=lambda: [
            WallPatch(1, 1, "iron", +1, 2.4, 3.6, 0.8, 1.6),
            WallPatch(2, 2, "magnesite", +1, 7.0, 8.5, 0.7, 1.7),
            WallPatch(3, 2, "magnesite", -1, 4.5, 5.5, 1.0, 2.0),
            WallPatch(4, 1, "iron", -1, 9.6, 10.4, 1.0, 1.6),
        ]
    )

    def ray_cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world origins and unit directions -> (range t (N,), deposit id (N,) int32,
        0 = rock). Every ray hits a surface (the drift is closed)."""
        o, d = np.asarray(origins, float), np.asarray(dirs, float)
        t = np.full(d.shape[0], np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for axis, lo, hi in (
                (0, self.x_min, self.x_max),
                (1, -self.half_width, self.half_width),
                (2, 0.0, self.height),
            ):
                t_hi = np.where(d[:, axis] > 0, (hi - o[:, axis]) / d[:, axis], np.inf)
                t_lo = np.where(d[:, axis] < 0, (lo - o[:, axis]) / d[:, axis], np.inf)
                t = np.minimum(t, np.minimum(t_hi, t_lo))
        hit = o + t[:, None] * d
        ids = np.zeros(d.shape[0], np.int32)
        for p in self.patches:
            on_wall = np.abs(hit[:, 1] - p.side * self.half_width) < 1e-6
            inside = on_wall & (hit[:, 0] >= p.x0) & (hit[:, 0] <= p.x1) & (hit[:, 2] >= p.z0) & (hit[:, 2] <= p.z1)
            ids[inside] = p.deposit_id
        return t, ids

    def ground_truth(self) -> list[Deposit]:
        """Each patch as a Deposit, normal pointing into the drift."""
        out = []
        for p in self.patches:
            y = p.side * self.half_width
            corners = np.array([[p.x0, y, p.z0], [p.x1, y, p.z0], [p.x1, y, p.z1], [p.x0, y, p.z1]])
            out.append(
                Deposit(
                    p.deposit_id,
                    p.mineral,
                    corners.mean(0),
                    [0.0, -p.side, 0.0],
                    corners,
                    (p.x1 - p.x0) * (p.z1 - p.z0),
                )
            )
        return out

    def label_of(self, deposit_id: int) -> int:
        return next(p.label for p in self.patches if p.deposit_id == deposit_id)


def pose(x: float, y: float, z: float, yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """T_world_lidar (4, 4) at position (x, y, z) metres with yaw (about z) then pitch."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZY", [yaw_deg, pitch_deg], degrees=True).as_matrix()
    T[:3, 3] = [x, y, z]
    return T


def lidar_directions(
    rings: int = 64, columns: int = 1024, fov_up_deg: float = 22.5, fov_down_deg: float = -22.5
) -> np.ndarray:
    """(rings * columns, 3) unit beam directions in the LiDAR frame, ring-major."""
    el = np.radians(np.linspace(fov_down_deg, fov_up_deg, rings))
    az = np.linspace(-np.pi, np.pi, columns, endpoint=False)
    E, A = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)


def scan(
    scene: DriftScene,
    T_world_lidar: np.ndarray,
    directions: np.ndarray,
    range_noise_m: float = 0.01,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """One LiDAR scan: (N, 3) float32 points in the LiDAR frame, with Gaussian range noise."""
    rng = rng or np.random.default_rng(0)
    R, t0 = T_world_lidar[:3, :3], T_world_lidar[:3, 3]
    t, _ = scene.ray_cast(np.broadcast_to(t0, directions.shape), directions @ R.T)
    t = t + rng.normal(0.0, range_noise_m, t.shape)
    return (directions * t[:, None]).astype(np.float32)


def camera(width: int = 160, height: int = 120, f: float = 80.0) -> CameraModel:
    """A small plumb_bob camera (90 degree horizontal field of view at the defaults)."""
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return CameraModel(width, height, K, "plumb_bob", np.array([-0.05, 0.01, 0.0, 0.0, 0.0]))


def segment(
    scene: DriftScene,
    cam: CameraModel,
    T_world_lidar: np.ndarray,
    n_classes: int = 2,
    mineral_conf: float = 0.7,
    rock_conf: float = 0.05,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A perfect segmentation of what the camera sees: (confidence (P, H, W) float32, labels
    (H, W) int32, instances (H, W) int32 = deposit id, rgb (H, W, 3) uint8)."""
    T_world_cam = T_world_lidar @ np.linalg.inv(T_CAMERA_LIDAR)
    rays = cam.pixel_rays().reshape(-1, 3) @ T_world_cam[:3, :3].T
    _, ids = scene.ray_cast(np.broadcast_to(T_world_cam[:3, 3], rays.shape), rays)
    ids = ids.reshape(cam.height, cam.width)
    labels = np.zeros_like(ids)
    for p in scene.patches:
        labels[ids == p.deposit_id] = p.label
    conf = np.full((n_classes, cam.height, cam.width), rock_conf, np.float32)
    for k in range(1, n_classes + 1):
        conf[k - 1][labels == k] = mineral_conf
    rgb = np.full((cam.height, cam.width, 3), 90, np.uint8)
    rgb[labels == 1] = (150, 60, 40)
    rgb[labels == 2] = (235, 235, 225)
    return conf, labels.astype(np.int32), ids.astype(np.int32), rgb
