"""Typed sensor data shared by the simulator, the dataset adapters and the pipeline.

Conventions: stamps are int64 nanoseconds; images are RGB uint8 (H, W, 3); points are float32
(N, 3) metres in the frame named by `frame_id`; transforms are float64 (4, 4) homogeneous and
named `T_a_b` = maps points in frame b to frame a.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from explorer.camera import CameraModel


@dataclass
class CameraImage:
    stamp_ns: int
    image: np.ndarray  # (H, W, 3) uint8 RGB
    camera: CameraModel
    frame_id: str = "camera"
    labels: np.ndarray | None = None  # (H, W) int32 ground-truth deposit ids (simulation only), 0 = rock


@dataclass
class LidarCloud:
    stamp_ns: int
    points: np.ndarray  # (N, 3) float32, lidar frame
    frame_id: str = "lidar"
    intensity: np.ndarray | None = None  # (N,) float32
    times: np.ndarray | None = None  # (N,) float64 seconds after stamp_ns at which each point was taken


@dataclass
class OdometrySample:
    stamp_ns: int
    T_world_base: np.ndarray  # (4, 4) float64
    frame_id: str = "odom"
    child_frame_id: str = "base_link"


@dataclass
class SensorFrame:
    """One camera image paired with one LiDAR scan: what Locate consumes. A scan no image paired
    with (a camera slower than the LiDAR) comes with image None: geometry for the map only."""

    image: CameraImage | None
    cloud: LidarCloud
    T_camera_lidar: np.ndarray | None  # (4, 4) float64: lidar-frame points -> camera optical frame
    T_world_lidar: np.ndarray | None = None  # (4, 4) pose of the lidar at cloud.stamp_ns, when known
