"""Robot trajectory along a route: poses T_world_base(t) at any time, and noisy odometry.

The route is a 3D polyline on the floor (the drivable centreline). The robot starts at
`start_offset_m`, drives at `speed_mps` with a slow sideways weave, and heads along the
smoothed path tangent; roll and pitch follow the floor's tilt plus a small bump noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from explorer.sim.config import SimConfig


def resample_polyline(points: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Polyline (K, D) -> (arc lengths (M,), points (M, D)) at uniform spacing `step` metres."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / step)) + 1, 2)
    t = np.linspace(0.0, s[-1], n)
    return t, np.stack([np.interp(t, s, points[:, k]) for k in range(points.shape[1])], axis=1)


@dataclass
class Route:
    """Drivable centreline on the floor. s: (M,) arc length, metres; xyz: (M, 3) world, metres."""

    s: np.ndarray
    xyz: np.ndarray

    @classmethod
    def from_polyline(cls, points: np.ndarray, step: float = 0.05, smooth_m: float = 0.6) -> Route:
        s, xyz = resample_polyline(np.asarray(points, dtype=np.float64), step)
        sigma = smooth_m / step
        if xyz.shape[0] > 4 and sigma > 0:
            xyz = gaussian_filter1d(xyz, sigma, axis=0, mode="nearest")
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
        return cls(s=s, xyz=xyz)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> np.ndarray:
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        return np.stack([np.interp(s, self.s, self.xyz[:, k]) for k in range(3)], axis=-1)

    def tangent(self, s: np.ndarray, window: float = 0.8) -> np.ndarray:
        """Unit horizontal tangent (..., 3) at arc lengths s."""
        s = np.asarray(s, dtype=np.float64)
        d = self.at(s + window / 2) - self.at(s - window / 2)
        d[..., 2] = 0.0
        return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)


def _pose(xyz: np.ndarray, rpy: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    T[:3, 3] = xyz
    return T


def mount_transform(
    xyz: tuple[float, float, float], rpy_deg: tuple[float, float, float], optical: bool = False
) -> np.ndarray:
    """T_base_sensor (4, 4) from a mounting position and roll-pitch-yaw (degrees, body axes).
    optical=True appends the body->optical rotation (z forward, x right, y down)."""
    T = _pose(np.asarray(xyz, dtype=np.float64), np.deg2rad(rpy_deg))
    if optical:
        R_body_optical = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
        T[:3, :3] = T[:3, :3] @ R_body_optical
    return T


class Trajectory:
    """T_world_base(t) for t in seconds since the start of the recording."""

    def __init__(self, route: Route, config: SimConfig, seed: int):
        self.route = route
        self.config = config
        rng = np.random.default_rng([seed, 17])
        self._phase = rng.uniform(0, 2 * np.pi, size=4)
        self.end_s = route.length - 0.5

    def arc_length(self, t: np.ndarray) -> np.ndarray:
        c = self.config
        t = np.asarray(t, dtype=np.float64)
        # Speed varies by +-8 % about the nominal; clipped at the end of the route (robot stops).
        s = c.start_offset_m + c.speed_mps * (
            t + 0.08 * 4.0 / (2 * np.pi) * np.sin(2 * np.pi * t / 4.0 + self._phase[0])
        )
        return np.clip(s, 0.0, self.end_s)

    def driven_range(self) -> tuple[float, float]:
        ts = np.linspace(0.0, self.config.duration_s, 200)
        s = self.arc_length(ts)
        return float(s.min()), float(s.max())

    def poses(self, t: np.ndarray) -> np.ndarray:
        """T_world_base (N, 4, 4) at times t (N,) seconds."""
        c = self.config
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        s = self.arc_length(t)
        centre = self.route.at(s)
        tang = self.route.tangent(s)
        left = np.stack([-tang[:, 1], tang[:, 0], np.zeros_like(s)], axis=1)
        off = c.lateral_wander_m * np.sin(2 * np.pi * s / 17.0 + self._phase[1])
        pos = centre + off[:, None] * left
        # Heading follows the weave's own slope as a real robot would steer.
        doff = c.lateral_wander_m * 2 * np.pi / 17.0 * np.cos(2 * np.pi * s / 17.0 + self._phase[1])
        yaw = np.arctan2(tang[:, 1], tang[:, 0]) + np.arctan(doff)
        ahead = self.route.at(s + 0.5)[:, 2] - self.route.at(s - 0.5)[:, 2]
        pitch = -np.arctan2(ahead, 1.0) + np.deg2rad(0.6) * np.sin(2 * np.pi * s / 1.3 + self._phase[2])
        roll = np.deg2rad(0.8) * np.sin(2 * np.pi * s / 1.7 + self._phase[3])
        R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()
        T = np.tile(np.eye(4), (t.size, 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = pos
        return T


def odometry(truth: np.ndarray, config: SimConfig, seed: int) -> np.ndarray:
    """Odometry poses (N, 4, 4) from true poses (N, 4, 4): identical unless config.odom_drift, in
    which case the per-step motion is scaled by (1 + scale_error) and a yaw random walk grows
    with distance, integrated like wheel odometry."""
    if not config.odom_drift:
        return truth.copy()
    rng = np.random.default_rng([seed, 23])
    out = np.empty_like(truth)
    out[0] = truth[0]
    for k in range(1, truth.shape[0]):
        step = np.linalg.inv(truth[k - 1]) @ truth[k]
        dist = float(np.linalg.norm(step[:3, 3]))
        step[:3, 3] *= 1.0 + config.odom_scale_error
        dyaw = rng.normal(0.0, np.deg2rad(config.odom_yaw_drift_deg_per_m) * np.sqrt(max(dist, 1e-12)))
        Rz = Rotation.from_euler("z", dyaw).as_matrix()
        step[:3, :3] = Rz @ step[:3, :3]
        out[k] = out[k - 1] @ step
    return out
