"""All knobs of the simulator in one pydantic model (`SimConfig`), so a recording can be
repeated from the config stored beside it.

Frames used throughout the simulator:
- `world`: z up, metres; the procedural mine's floor is z = 0. Odometry's `odom` frame equals
  `world` unless odometry drift is switched on.
- `base_link`: robot body on the floor, x forward, y left, z up.
- `lidar`: x forward, y left, z up, at the spinning head.
- `camera_optical`: x right, y down, z forward (OpenCV / ROS optical convention).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class SimConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    seed: int = Field(0, ge=0, description="seeds every random choice (numpy default_rng)")
    world: str = Field("procedural", description="procedural | gm-kum | path to an STL/OBJ/PLY mesh (metres, z up)")
    duration_s: float = Field(
        20.0, gt=0.0, description="recorded time, seconds; 20 s renders in about 2 min on 2 cores"
    )

    # Procedural mine.
    total_length_m: float = Field(150.0, gt=10.0, description="summed centreline length of all drifts")
    layout: Literal["auto", "straight", "network"] = Field(
        "auto",
        description="straight: a main drift with dead-end branches, the route along the main drift; "
        "network: two parallel drifts joined by cross-cuts, the route a loop that drives back through the first drift "
        "(long missions); auto: network from total_length_m >= 500",
    )
    n_junctions: int = Field(
        2,
        ge=1,
        le=6,
        description="straight: branches leaving the main drift; network: cross-cuts between the first and last",
    )
    network_spacing_m: float = Field(
        25.0, ge=10.0, description="network: distance between the two parallel drifts (the cross-cuts' length)"
    )
    first_junction_m: float = Field(10.0, gt=2.0, description="arc length of the first junction along the main drift")
    drift_width_m: float = Field(4.0, gt=1.5)
    drift_height_m: float = Field(3.5, gt=1.5)
    wall_height_m: float = Field(2.2, gt=0.5, description="height where the arched roof starts")
    voxel_m: float = Field(0.1, gt=0.02, le=0.5, description="marching-cubes voxel; sets the mesh resolution")
    wall_roughness_m: float = Field(0.2, ge=0.0, description="amplitude of the multi-scale wall displacement")
    floor_roughness_m: float = Field(0.03, ge=0.0)

    world_yaw_deg: float = Field(
        0.0,
        ge=-360.0,
        le=360.0,
        description="turns the whole mine (mesh, route, deposits, odometry, ground truth) about the vertical axis "
        "through the world origin, degrees counter-clockwise seen from above; 0 leaves the recording byte-for-byte as it was",
    )

    # Deposits.
    deposits_per_10m: float = Field(4.0, gt=0.0, description="deposit candidates per 10 m of driven path")
    iron_fraction: float = Field(0.5, ge=0.0, le=1.0)
    vein_length_m: tuple[float, float] = (2.0, 6.0)
    vein_width_m: tuple[float, float] = (0.05, 0.30)
    patch_size_m: tuple[float, float] = (0.3, 2.0)
    deposit_max_view_m: float = Field(
        7.0, gt=1.0, description="a deposit is kept only if some camera frame sees its centre this close"
    )

    # Robot and trajectory.
    speed_mps: float = Field(0.75, ge=0.5, le=1.0)
    lateral_wander_m: float = Field(0.25, ge=0.0, description="slow sideways weave about the centreline")
    start_offset_m: float = Field(1.5, ge=0.0, description="arc length where the drive starts")

    # Camera (pinhole + Brown-Conrady).
    camera_width: int = Field(640, ge=32)
    camera_height: int = Field(480, ge=32)
    camera_hfov_deg: float = Field(90.0, gt=10.0, lt=150.0, description="horizontal field of view of the pinhole part")
    camera_distortion_model: Literal["plumb_bob", "rational_polynomial", "equidistant", "none"] = "plumb_bob"
    camera_distortion: list[float] = Field(
        default_factory=lambda: [-0.16, 0.025, 0.0008, -0.0005, 0.0],
        description="ROS order; the default k3 = 0 keeps the radial map monotonic over the whole field",
    )
    camera_rate_hz: float = Field(
        10.0,
        ge=0.1,
        le=30.0,
        description="below lidar_rate_hz for long recordings (e.g. 1 Hz for 30 minutes); label images follow the camera frames",
    )
    camera_phase_s: float = Field(
        0.021, ge=0.0, description="first camera stamp; the clocks are not triggered together"
    )
    camera_clock_ppm: float = Field(150.0, description="camera clock rate error, parts per million")
    exposure: float = Field(1.3, gt=0.0, description="scales irradiance before the tone curve")
    pixel_noise: float = Field(0.012, ge=0.0, description="std of additive sensor noise in [0,1] units")
    haze_per_m: float = Field(0.035, ge=0.0, description="dust extinction coefficient, 1/m")
    headlight_power: float = Field(6.0, gt=0.0)
    headlight_cone_exponent: float = Field(3.0, ge=0.0, description="cos^k fall-off of the beam off its axis")

    # LiDAR (spinning, instantaneous scan at its stamp unless lidar_rolling).
    lidar_beams: int = Field(64, ge=4)
    lidar_columns: int = Field(1024, ge=64)
    lidar_vfov_deg: float = Field(45.0, gt=1.0)
    lidar_rate_hz: float = Field(10.0, gt=0.0)
    lidar_phase_s: float = Field(0.0, ge=0.0)
    lidar_range_noise_m: float = Field(0.015, ge=0.0)
    lidar_dropout: float = Field(0.02, ge=0.0, le=1.0)
    lidar_min_range_m: float = Field(0.3, ge=0.0)
    lidar_max_range_m: float = Field(60.0, gt=1.0)
    lidar_rolling: bool = Field(
        False,
        description="True: each column at its own firing time, points left un-deskewed, each with its time (field t)",
    )

    # Odometry.
    odom_rate_hz: float = Field(50.0, gt=0.0)
    odom_drift: bool = Field(False, description="add a yaw and scale random walk to the odometry")
    odom_yaw_drift_deg_per_m: float = Field(0.05, ge=0.0)
    odom_scale_error: float = Field(0.005)

    # Mounting (base_link frame). Rotations as roll-pitch-yaw in degrees of the body axes.
    lidar_xyz: tuple[float, float, float] = (0.05, 0.0, 1.05)
    lidar_rpy_deg: tuple[float, float, float] = (0.3, -0.4, 1.2)
    camera_xyz: tuple[float, float, float] = (0.32, 0.06, 0.78)
    camera_rpy_deg: tuple[float, float, float] = (0.5, 6.0, -0.8)  # pitch > 0 looks down
    headlight_xyz: tuple[float, float, float] = (0.30, 0.0, 1.20)
    headlight_pitch_deg: float = Field(8.0, description="headlight axis pitched down, degrees")

    # Recording.
    start_time_ns: int = Field(1_700_000_000_000_000_000, ge=0, description="stamp of t = 0")
    compress: bool = Field(True, description="zstd-compress MCAP chunks")
