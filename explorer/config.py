"""One pydantic config per pipeline stage, composed into the mission config.

Starting values are those of the design brief (section 2). No published defaults exist for
this method; values are tuned on the simulator and the docs say which were changed.

Configs load from YAML (`load_config`), take per-field overrides written as dotted paths
(`track.rho=0.2`, from the CLI's `--set`), and are written next to every output
(`dump_config`) so a run can be reproduced from its own folder.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class StageConfig(BaseModel):
    """Base of every stage config: unknown keys are an error, so a typo in YAML is caught."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


# The harsh oracle profile (issue 14): CLIPSeg on rock it was never trained on. Confidence just
# above tau on a typical deposit (0.45 +- 0.1 against tau 0.35, so some deposits fall under it),
# a fifth of each deposit lost in holes, one deposit in ten missed per frame, half of the bright
# rock firing at 0.5, slivers seen edge-on (under 6 px wide) missed, 15% flicker.
HARSH_ORACLE: dict[str, float] = {
    "mineral_conf": 0.45,
    "deposit_conf_std": 0.1,
    "pixel_noise_rel_std": 0.15,
    "miss_fraction": 0.2,
    "miss_deposit_prob": 0.1,
    "bright_threshold": 0.6,
    "false_blob_fraction": 0.5,
    "false_blob_conf": 0.5,
    "flicker_std": 0.15,
    "edge_on_width_px": 6.0,
}


class OracleConfig(StageConfig):
    """Oracle segmenter: ground-truth masks degraded the way CLIPSeg degrades (simulation only).

    Levels follow the paper's Fig. 5a (deposits about 0.6, rock about 0.02). Pixel scales are at the
    image's own resolution. Everything is drawn from `seed`, the frame index and the deposit id, so
    a recording replays identically.
    """

    seed: int = Field(0, description="base seed; frame index and deposit id are mixed in")
    mineral_conf: float = Field(0.6, ge=0.0, le=1.0, description="mean confidence on a detected deposit")
    deposit_conf_std: float = Field(0.05, ge=0.0, description="per-deposit spread of that level (stable over frames)")
    rock_conf: float = Field(0.02, ge=0.0, le=1.0, description="confidence on rock")
    pixel_noise_rel_std: float = Field(
        0.08, ge=0.0, description="multiplicative spatially-correlated pixel noise, relative std"
    )
    noise_scale_px: float = Field(6.0, gt=0.0, description="correlation length of the pixel noise")
    blur_sigma_px: float = Field(3.0, ge=0.0, description="Gaussian blur of the map: soft edges")
    erode_px: int = Field(2, ge=0, description="deposit masks shrink by this much before blurring")
    miss_fraction: float = Field(
        0.08, ge=0.0, le=1.0, description="fraction of deposit area lost as low-frequency holes"
    )
    miss_scale_px: float = Field(30.0, gt=0.0, description="size of those holes")
    miss_deposit_prob: float = Field(
        0.03, ge=0.0, le=1.0, description="per frame, chance that a whole deposit is missed"
    )
    bright_threshold: float = Field(
        0.7, ge=0.0, le=1.0, description="rock with luma (0..1) above this can give false blobs"
    )
    false_blob_fraction: float = Field(
        0.3, ge=0.0, le=1.0, description="fraction of bright rock that turns into false blobs"
    )
    false_blob_scale_px: float = Field(12.0, gt=0.0, description="size of the false blobs")
    false_blob_conf: float = Field(0.45, ge=0.0, le=1.0, description="confidence of a false blob")
    false_blob_classes: list[str] = Field(
        default_factory=lambda: ["magnesite"], description="classes whose prompts fire on bright rock"
    )
    flicker_std: float = Field(0.05, ge=0.0, description="per-frame, per-prompt multiplicative gain spread")
    # An over-labelling model (random-weight CLIPSeg, a real one on bright rock) marks most of
    # the image: the geometry's cost must stay bounded (bench/geometry.py, docs/geometry.md).
    over_label_fraction: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="per prompt, fraction of the image (rock and deposit alike) raised to over_label_conf in large "
        "blobs; 0 = off (benchmarks of an over-labelling segmenter)",
    )
    over_label_scale_px: float = Field(80.0, gt=0.0, description="size of those blobs")
    over_label_conf: float = Field(
        0.5, ge=0.0, le=1.0, description="confidence of an over-labelled blob (above see.tau)"
    )
    edge_on_width_px: float = Field(
        0.0,
        ge=0.0,
        description="a deposit whose mask is nowhere wider than this (seen edge-on, a sliver) is missed in that frame; 0 = never",
    )
    profile: Literal["default", "harsh"] = Field(
        "default",
        description="harsh: a worse model's errors (lower confidence, more holes and missed deposits, more false blobs on "
        "bright rock, edge-on misses, stronger flicker) for every field not set explicitly (HARSH_ORACLE in explorer/config.py)",
    )

    @model_validator(mode="after")
    def _apply_profile(self) -> OracleConfig:
        if self.profile == "harsh":
            for name, value in HARSH_ORACLE.items():
                if name not in self.model_fields_set:
                    object.__setattr__(self, name, value)  # bypasses validate_assignment (no recursion)
        return self


class SeeConfig(StageConfig):
    """See: zero-shot segmentation (paper III-A, eq. 2)."""

    segmenter: Literal["oracle", "clipseg"] = Field(
        "oracle", description="oracle = simulator ground truth degraded like a real model; clipseg = ONNX model bundle"
    )
    model_dir: Path | None = Field(
        None, description="CLIPSeg model bundle folder (image/text encoder, decoder, tokenizer)"
    )
    prompts: list[str] = Field(
        default_factory=lambda: ["white mineral", "iron vein"], description="free-text prompts, one class each"
    )
    tau: float = Field(
        0.35, ge=0.0, le=1.0, description="confidence threshold = constant background channel of the argmax"
    )
    a_min_px: int = Field(200, ge=0, description="contours with fewer pixels are dropped")
    intra_op_threads: int = Field(2, ge=1, description="onnxruntime intra-op threads")
    flush_denormals: bool = Field(
        False,
        description="onnxruntime flushes denormals to zero: faster softmax on extreme logits, but it sets the CPU's FTZ/DAZ "
        "state for the whole process (seen only with unit-variance random weights, which the exporter no longer makes)",
    )
    allow_spinning: bool = Field(
        True, description="onnxruntime idle threads spin: lower latency on dedicated cores, wasted CPU on shared ones"
    )
    providers: list[str] = Field(
        default_factory=lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"],
        description="onnxruntime execution providers in preference order; unavailable ones are skipped",
    )
    prompt_classes: dict[str, str] = Field(
        default_factory=lambda: {
            "white mineral": "magnesite",
            "magnesite": "magnesite",
            "iron vein": "iron",
            "iron": "iron",
        },
        description="oracle only: prompt -> simulated mineral class",
    )
    oracle: OracleConfig = Field(default_factory=OracleConfig, description="oracle segmenter imperfections")


class BagConfig(StageConfig):
    """Recorded input: the rosbag2 topics the adapter reads (docs/rosbag.md). A topic left null
    is found by its message type; a bag with several topics of one role must name the one to use."""

    image: str | None = Field(
        None, description="sensor_msgs/Image or CompressedImage topic; null: the one non-label image topic"
    )
    camera_info: str | None = Field(None, description="sensor_msgs/CameraInfo topic; null: the one of that type")
    cloud: str | None = Field(
        None, description="sensor_msgs/PointCloud2 topic; null: the one non-ground-truth cloud topic"
    )
    odom: str | None = Field(None, description="nav_msgs/Odometry topic; null: the one of that type, if any")
    labels: str | None = Field(
        None,
        description="ground-truth label image topic (simulation); null: the image topic named ground_truth or label, if any",
    )
    tf_static: str = Field("/tf_static", description="tf2_msgs/TFMessage topic with the camera-LiDAR extrinsic")


class LocateConfig(StageConfig):
    """Locate: LiDAR-camera pairing and projection (paper III-B)."""

    sync_slop_s: float = Field(0.05, gt=0.0, description="max |t_image - t_cloud| for a pair, seconds")
    unpaired_scans: Literal["geometry", "drop"] = Field(
        "geometry",
        description="a scan no image pairs with (camera slower than the LiDAR): geometry: into the map without labels "
        "(explorer run, and perceive sends it as a geometry-only cloud, replayed or live); drop: left out of the map",
    )
    min_depth_m: float = Field(0.3, gt=0.0, description="points closer than this in front of the camera are dropped")
    max_depth_m: float = Field(40.0, gt=0.0, description="points farther than this are dropped")
    depth_test: bool = Field(True, description="reject points hidden behind a nearer surface in the same pixel")
    depth_margin_m: float = Field(0.15, ge=0.0, description="tolerance of the depth test, metres")
    depth_test_kernel_px: int = Field(5, ge=1, description="neighbourhood of the per-pixel nearest depth, pixels (odd)")


class TrackConfig(StageConfig):
    """Track: per-instance outlier rejection and cross-view association (paper III-C)."""

    dbscan_eps_m: float = Field(
        0.25,
        gt=0.0,
        description="tuned on the simulator (brief: 0.10): thin veins seen by 64 rings fall apart into ring fragments at 0.10",
    )
    dbscan_min_points: int = Field(10, ge=1)
    rho: float = Field(0.10, ge=0.0, le=1.0, description="merge if intersection-over-minimum-volume > rho")
    voxel_m: float = Field(0.02, gt=0.0, description="per-box voxel downsampling")
    min_instance_points: int = Field(10, ge=1, description="instances with fewer projected points are ignored")
    checkpoint_every_frames: int = Field(20, ge=1, description="mapper checkpoint interval")
    min_box_extent_m: float = Field(
        0.05,
        gt=0.0,
        description="AABB sides shorter than this are padded to it before the overlap test (wall patches are nearly flat)",
    )
    index_cell_m: float = Field(2.0, gt=0.0, description="cell side of the spatial hash grid over box AABBs")
    # Axis-aligned boxes of anything diagonal to the world axes (a vein dipping on a wall, any
    # deposit in a drift that does not run along x or y) are mostly empty, so the IoMV gate alone
    # merges parallel veins a metre apart and deposits across a diagonal drift (docs/geometry.md).
    association_max_gap_m: float = Field(
        0.5,
        ge=0.0,
        description="two boxes (or an observation and a box) that pass the IoMV gate associate only if some point of one lies within "
        "this distance of some point of the other (2 x dbscan_eps_m; chosen on simulator seeds 0-2); 0 = the IoMV gate alone (the paper)",
    )
    max_sensor_positions: int = Field(
        64, ge=1, description="sensor positions kept per box (their exact mean is kept apart)"
    )
    # Bounded cost whatever the segmenter says (docs/geometry.md, "Bounded cost"): an
    # over-labelling segmenter makes a whole wall one instance of tens of thousands of points.
    cluster_voxel_m: float = Field(
        0.1,
        ge=0.0,
        description="an instance above cluster_downsample_above_points is clustered on voxel centroids of this side (weighted by their "
        "point counts) instead of its raw points; 0 = always raw points",
    )
    cluster_downsample_above_points: int = Field(
        4000, ge=0, description="instances with at most this many points keep the exact DBSCAN on raw points"
    )
    max_instances_per_frame: int = Field(
        64,
        ge=0,
        description="per frame, only the largest instances (by points) are clustered; the rest are counted as capped; 0 = no cap",
    )


class RelocaliseConfig(StageConfig):
    """Re-localisation on revisits (explorer/track/relocalise.py): where the route comes back to a
    drift it mapped long ago, the scan is registered to that map (ICP) and the odometry corrected,
    so the drift accumulated in between does not make a second box of every deposit there."""

    enabled: bool = Field(True, description="off: the odometry pose is used as it comes, as in the paper")
    revisit_radius_m: float = Field(
        3.0, gt=0.0, description="a scan is a revisit when the sensor was this close to here revisit_min_path_m ago"
    )
    revisit_min_path_m: float = Field(
        30.0, gt=0.0, description="path (m) that must lie between the two visits (a single pass never triggers)"
    )
    sample_every_m: float = Field(
        1.0, gt=0.0, description="the sensor's past positions are kept one per this much path"
    )
    map_radius_m: float = Field(
        10.0, gt=1.0, description="the map within this distance of the sensor is the ICP target"
    )
    voxel_m: float = Field(0.2, gt=0.0, description="scan and map are downsampled to this voxel side for ICP")
    normal_radius_m: float = Field(0.6, gt=0.0, description="neighbourhood of the map's normals (point-to-plane)")
    max_correspondence_m: list[float] = Field(
        default_factory=lambda: [1.5, 0.6, 0.25],
        min_length=1,
        description="ICP pair distance per round, coarse to fine: the first must exceed the drift expected at a revisit",
    )
    max_iterations: int = Field(30, ge=1, description="ICP iterations per round")
    relative_convergence: float = Field(
        1e-5,
        gt=0.0,
        description="an ICP round stops when fitness and RMSE change by less than this fraction between iterations "
        "(Open3D's default is 1e-6; docs/geometry.md has what 1e-5 and 1e-4 cost and change)",
    )
    every_m: float = Field(
        3.0,
        ge=0.0,
        description="on a revisit, register at most once per this much path (a registration costs about 60 ms of CPU; "
        "drift grows with path, not with the scan rate); the scans between keep the last correction. 0: every revisit scan",
    )
    every_max_m: float = Field(
        24.0,
        ge=0.0,
        description="while the correction holds (each accepted step within steady_step_m / steady_step_deg) the path "
        "between registrations doubles, up to this; a larger step, a refusal or leaving the revisit: back to every_m",
    )
    steady_step_m: float = Field(
        0.01,
        ge=0.0,
        description="an accepted registration moving the pose by at most this (and turning by at most "
        "steady_step_deg) says the correction holds: the drift over the last interval was within it",
    )
    steady_step_deg: float = Field(0.25, ge=0.0, description="see steady_step_m")
    min_points: int = Field(200, ge=3, description="fewer downsampled scan or map points: no registration")
    min_constraint: float = Field(
        0.02,
        ge=0.0,
        le=1.0 / 3.0,
        description="ICP's translation is kept only along directions its pairs pin: eigenvalue of mean(n n^T) over the "
        "pairs' normals >= this (eigenvalues sum to 1; the axis of a straight drift gives 0.003-0.006, where ICP slides); "
        "the guess stays along weaker ones; refused when fewer than two directions are pinned",
    )
    min_fitness: float = Field(
        0.6, ge=0.0, le=1.0, description="accept only if this fraction of the scan lies on the map"
    )
    max_rmse_m: float = Field(0.1, gt=0.0, description="accept only if the pairs' RMSE is at most this")
    max_correction_m: float = Field(3.0, gt=0.0, description="accept only if the pose moves by at most this")
    max_correction_deg: float = Field(5.0, gt=0.0, description="and turns by at most this")


class OdometryConfig(StageConfig):
    """Where each scan's pose comes from (explorer/track/lidar_odometry.py): the recording's
    odometry topic, LiDAR odometry (KISS-ICP, Vizzo et al., RA-L 2023) on the scans themselves,
    or none (a static sensor: every scan at the origin). The KISS-ICP fields keep its published
    defaults unless the docs say otherwise (docs/odometry.md)."""

    source: Literal["auto", "topic", "lidar", "none"] = Field(
        "auto",
        description="auto: the odometry topic when the recording has one, else lidar; topic: nav_msgs/Odometry "
        "(an error without one); lidar: KISS-ICP on the scans; none: every scan at the origin (a static sensor)",
    )
    max_range_m: float = Field(100.0, gt=0.0, description="KISS-ICP: points farther than this are not registered")
    min_range_m: float = Field(0.0, ge=0.0, description="KISS-ICP: points nearer than this are not registered")
    voxel_m: float | None = Field(
        0.4,
        gt=0.0,
        description="KISS-ICP local map voxel, metres; null: max_range_m / 100 (its default, 1 m, drifts in a 4 m drift)",
    )
    max_points_per_voxel: int = Field(20, ge=1, description="KISS-ICP: points kept per local-map voxel")
    deskew: bool = Field(True, description="undo the sensor's motion within a scan that carries per-point times")
    initial_threshold_m: float = Field(
        0.5,
        gt=0.0,
        description="KISS-ICP adaptive threshold's starting value, metres (its default 2.0 is for cars; at a walking robot's "
        "0.1 m per scan it hardly adapts, and 2.0 slid 0.2 m along a drift)",
    )
    min_motion_m: float = Field(
        0.1, ge=0.0, description="KISS-ICP: a prediction error below this does not adapt the threshold"
    )
    fixed_threshold_m: float | None = Field(
        None,
        gt=0.0,
        description="KISS-ICP: a fixed correspondence threshold instead of the adaptive one; null: adaptive",
    )
    max_iterations: int = Field(500, ge=1, description="KISS-ICP: ICP iterations per scan at most")
    convergence: float = Field(1e-4, gt=0.0, description="KISS-ICP: ICP stops when the update is below this")
    threads: int = Field(0, ge=0, description="KISS-ICP worker threads; 0: all cores")


class AlignConfig(StageConfig):
    """This Explorer's frame in the mission (issue 23, part 4; explorer/fleet/align.py). The
    default is a shared mission frame: the odometry started from a surveyed pose, `world_from_odom`
    (4x4, mission world from this Explorer's odometry frame; identity: the odometry frame is the
    mission frame). When the start was not surveyed, the map is registered to the map of
    `reference_explorer` where the two overlap: a global match of FPFH features (RANSAC), then
    point-to-plane ICP coarse to fine (track/relocalise.register_scan's checks), accepted only when
    the pairs pin the translation in all three directions."""

    world_from_odom: list[list[float]] = Field(
        default_factory=lambda: [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
        description="4x4 row-major: mission world from this Explorer's odometry frame (the surveyed start pose)",
    )
    surveyed: bool = Field(
        True, description="false: world_from_odom is unknown and the map is registered to reference_explorer's"
    )
    reference_explorer: str = Field(
        "", description="the Explorer whose map (in the mission frame) this one registers to"
    )
    reference_run: str = Field(
        "", description="explorer run: the reference Explorer's run folder (its map.pcd and bundle) to register to"
    )
    coarse_voxel_m: float = Field(0.3, gt=0.0, description="both maps are downsampled to this for the global match")
    voxel_m: float = Field(0.15, gt=0.0, description="and to this for ICP")
    feature_radius_m: float = Field(1.5, gt=0.0, description="FPFH neighbourhood for the global match")
    ransac_distance_m: float = Field(0.6, gt=0.0, description="RANSAC inlier distance of the global match")
    ransac_iterations: int = Field(200_000, ge=1000, description="RANSAC trials of the global match")
    overlap_margin_m: float = Field(
        1.0, gt=0.0, description="after the global match, points within this of the other map form the overlap"
    )
    min_overlap_points: int = Field(
        1500, ge=3, description="fewer downsampled points in the overlap: refused (too little overlap)"
    )
    max_correspondence_m: list[float] = Field(
        default_factory=lambda: [1.0, 0.4, 0.15],
        min_length=1,
        description="ICP pair distance per round, coarse to fine",
    )
    max_iterations: int = Field(50, ge=1, description="ICP iterations per round")
    normal_radius_m: float = Field(0.75, gt=0.0, description="neighbourhood of the reference map's normals")
    min_constraint: float = Field(
        0.05,
        ge=0.0,
        le=1.0 / 3.0,
        description="every direction of translation must be pinned: smallest eigenvalue of mean(n n^T) over the "
        "pairs' normals at least this (a straight drift's axis gives 0.003-0.006; docs/fleet.md, Frames)",
    )
    min_fitness: float = Field(
        0.8, ge=0.0, le=1.0, description="fraction of the overlap on the other map after ICP (docs/fleet.md, Frames)"
    )
    max_rmse_m: float = Field(0.1, gt=0.0, description="RMSE of the ICP pairs at the finest round")


class ModelConfig(StageConfig):
    """Model: RANSAC plane and minimum-area rectangle (paper III-D)."""

    ransac_delta_m: float = Field(0.03, gt=0.0)
    ransac_iterations: int = Field(1000, ge=1)
    ransac_max_points: int = Field(
        5000,
        ge=0,
        description="RANSAC hypotheses are scored on a seeded subsample of at most this many of a deposit's points (refit on all); 0 = all points",
    )
    min_points: int = Field(30, ge=3, description="boxes with fewer points get no polygon")
    split_inlier_ratio: float = Field(0.6, ge=0.0, le=1.0, description="below this a large deposit is split")
    split_min_area_m2: float = Field(1.0, ge=0.0, description="only deposits larger than this are split")
    max_planes: int = Field(4, ge=1, description="sequential RANSAC planes per deposit")
    # A patch on a curved wall is not several faces: split only what is folded (docs/geometry.md).
    split_min_flatness: float = Field(
        0.35,
        ge=0.0,
        le=1.0,
        description="only deposits whose sqrt(lambda3/lambda2) is at least this are split (a two-face fold: 0.26 at 30 deg, 0.37 at 45, 0.7 at 90; "
        "patches on GM-KUM's curved walls 0.15-0.24); thinner ones are oriented by the surface under them; 0 = split by the inlier rule alone",
    )
    ransac_backend: Literal["open3d", "numpy"] = Field(
        "open3d",
        description="open3d = segment_plane (multithreaded, not bit-reproducible); numpy = seeded, bit-reproducible",
    )
    # A plane through a thin strip is undetermined about the strip's axis (docs/geometry.md,
    # GM-KUM): strips take the normal of the map surface around them instead of their own RANSAC.
    strip_max_elongation: float = Field(
        0.25,
        ge=0.0,
        le=1.0,
        description="sqrt(lambda2/lambda1) of a deposit's points below which it is a strip (measured: veins 0.05-0.20, patches 0.44-0.89); 0 = never",
    )
    surface_radius_m: float = Field(
        0.3, gt=0.0, description="radius of the local map-surface plane fits that orient a strip"
    )
    surface_min_neighbours: int = Field(10, ge=3, description="map points a local surface fit needs")
    strip_inlier_m: float = Field(
        0.3,
        gt=0.0,
        description="a strip's points within this of its surface-oriented plane make its polygon (curved walls bend a long vein away from any one plane)",
    )
    # A RANSAC plane that explains most of a patch on a curved wall can still be one facet of it,
    # tilted 15-20 degrees from the patch (GM-KUM, docs/geometry.md "The GM-KUM normals").
    plane_max_tilt_deg: float = Field(
        5.0,
        ge=0.0,
        le=90.0,
        description="a deposit kept as one RANSAC plane whose normal is more than this from the least-squares plane of all its points "
        "(and which is not folded: flatness below split_min_flatness) is a facet of a curved patch and is oriented by the surface under it "
        "(GM-KUM seeds 0-2, 20-29: 5.3-24 deg on the RANSAC patches over 10 deg off, <= 4.3 on those within 10 but two facets 8.7 and 10 deg off); "
        "0 = never",
    )
    # Paper eqs. 5-7: the rectangle and centroid come from the deposit's points projected on the
    # plane, not only from the RANSAC inliers that fit it (docs/geometry.md, "The paper's polygon").
    polygon_support: Literal["inliers", "deposit"] = Field(
        "deposit",
        description="points whose projections on the fitted plane make the rectangle and the centroid of a deposit fitted by one RANSAC "
        "plane: inliers = the RANSAC inliers (within ransac_delta_m); deposit = all the deposit's points (eqs. 5-7), within polygon_band_m of the "
        "plane (the default: IoU on simulator seeds 0-2, docs/geometry.md). The inliers fit the plane either way; a "
        "split deposit's faces keep their own inliers",
    )
    polygon_band_m: float = Field(
        0.0,
        ge=0.0,
        description="with polygon_support=deposit, only points within this distance of the plane (at least ransac_delta_m); 0 = every point",
    )
    # Track only merges overlapping boxes; a vein seen in pieces leaves collinear fragments with
    # gaps between them, each of which would be a deposit (explorer/model/fragments.py).
    merge_max_gap_m: float = Field(
        0.75, description="fragments joined to a strip when their gap along its axis is at most this; < 0 = never join"
    )
    merge_max_offset_m: float = Field(
        0.2, ge=0.0, description="... and the fragment's centroid is within this of the strip's axis line"
    )
    merge_max_angle_deg: float = Field(
        20.0, ge=0.0, le=90.0, description="... and, if the fragment is a strip too, the axes differ by at most this"
    )
    merge_max_piece_elongation: float = Field(
        0.6,
        ge=0.0,
        le=1.0,
        description="two groups whose union is a strip (gap, offset and angle as above, against the union's axis) join when each is elongated below this "
        "(pieces of a wide GM-KUM vein 0.38-0.47; round patches have no axis); 0 = only the strip-and-fragment rule",
    )


class PlanConfig(StageConfig):
    """Plan: three-level scene graph and inspector assignment (paper III-E)."""

    area_linkage_m: float = Field(5.0, gt=0.0, description="single-linkage distance between deposit centroids")
    n_inspectors: int = Field(
        1,
        ge=1,
        description="fixed index partition (AreaNode.assigned_inspector) for a bundle that assigns no area by id "
        "(offline runs; no Inspector seen); live Inspectors are assigned by id (handover.assign_by_liveliness)",
    )
    area_max_extent_m: float = Field(
        25.0,
        gt=0.0,
        description="an area whose deposits spread further along the drift is cut into "
        "consecutive areas each spanning at most this (explorer/plan/graph.py)",
    )
    density_min_length_m: float = Field(
        5.0,
        gt=0.0,
        description="an area's length along the drift is clamped to at least this when "
        "computing its density (deposits per metre): an isolated detection scores at most 1 / this",
    )


class BudgetConfig(StageConfig):
    """Per-identity budgets of the handover node (token buckets, explorer/handover/budget.py):
    what one admitted peer may spend before its messages are refused, counted, unserved."""

    acks_per_s: float = Field(
        2.0, gt=0.0, description="acks per second per Inspector (it acks each version and re-acks every few seconds)"
    )
    ack_burst: float = Field(20.0, ge=1.0, description="acks an Inspector may send at once")
    presence_changes_per_s: float = Field(
        0.5, gt=0.0, description="liveliness changes per second per Inspector that are logged and recorded"
    )
    presence_burst: float = Field(10.0, ge=1.0)
    chunk_queries_per_s: float = Field(
        20.0,
        gt=0.0,
        description="queries per second for one chunk (a query names no proven sender: budgeted per content hash)",
    )
    chunk_query_burst: float = Field(64.0, ge=1.0, description="queries for one chunk at once (Inspectors and relays)")
    presence_events_kept: int = Field(256, ge=1, description="presence events kept for the status (oldest dropped)")


class HandoverConfig(StageConfig):
    """Handover: tiled compressed map, content-addressed chunks, versioned bundles."""

    tile_size_m: float = Field(10.0, gt=0.0)
    map_max_error_m: float = Field(0.01, gt=0.0, description="max per-coordinate quantisation error of the map codec")
    chunk_store: Path = Field(Path("chunks"), description="on-disk content-addressed chunk store")
    assign_by_liveliness: bool = Field(
        True,
        description="assign areas to the Inspectors seen alive (liveliness tokens), by id, in each bundle "
        "(docs/handover.md, Several Inspectors); off: only the fixed plan.n_inspectors index partition",
    )
    reassign_after_s: float = Field(
        10.0,
        ge=0.0,
        description="an Inspector whose liveliness token is gone this long is no longer live: "
        "its areas go to the others in a new bundle version",
    )
    ack_live_s: float = Field(
        600.0,
        ge=0.0,
        description="an Inspector known only by its acks (behind breadcrumb relays no liveliness token reaches the "
        "Explorer, docs/relay.md) stays live this long after its last ack",
    )
    budgets: BudgetConfig = Field(default_factory=BudgetConfig, description="per-identity budgets (docs/security.md)")


_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9][A-Za-z0-9.-]*):(\d{1,5})$")


def check_endpoint(value: str) -> str:
    """A Zenoh locator this project speaks: `tcp|udp|tls|quic/HOST:PORT` (IPv6 hosts in []),
    port 1-65535. Raises ValueError naming the expected form."""
    m = _ENDPOINT_RE.fullmatch(str(value))
    if m is None or not 0 < int(m.group(3)) < 65536:
        raise ValueError(
            f"endpoint {value!r} is not PROTOCOL/HOST:PORT with PROTOCOL tcp, udp, tls or quic and PORT 1-65535 "
            "(e.g. tcp/127.0.0.1:7447, tls/[::1]:7447)"
        )
    return str(value)


class PerceiveConfig(StageConfig):
    """Perceive online (live input, or a replay at nodes.replay_rate > 0): which frames are
    segmented and how much input may wait (explorer/keyframes.py, docs/live.md)."""

    policy: Literal["auto", "live", "every_frame"] = Field(
        "auto",
        description="live: the keyframe policy below; every_frame: segment every frame in order (offline, deterministic); "
        "auto: live for live input and for a replay at nodes.replay_rate > 0, every_frame at rate 0",
    )
    keyframe_distance_m: float = Field(
        0.3, ge=0.0, description="a frame is a keyframe once the LiDAR moved this far since the last one ..."
    )
    keyframe_rotation_deg: float = Field(10.0, ge=0.0, description="... or turned this much ...")
    keyframe_max_interval_s: float = Field(1.0, ge=0.0, description="... or this much sensor time passed")
    input_buffer_frames: int = Field(
        20,
        ge=1,
        description="paired frames that may wait for perceive (oldest dropped and counted beyond): "
        "bounds memory (~2 MB a frame) and latency whatever the segmenter's speed",
    )
    segmenter_nice: int = Field(
        10,
        ge=0,
        le=19,
        description="online, the segmenter's threads (See + Locate, onnxruntime's pools) run this "
        "much nicer than the geometry path, and onnxruntime's idle threads do not spin: a busy CPU costs keyframes, "
        "not latency (0: same priority, spinning as see.allow_spinning says)",
    )
    keyframe_wait_factor: float = Field(
        2.0,
        ge=0.0,
        description="the scans behind a keyframe wait for its segmentation at most this many median segmentations (and at "
        "least keyframe_max_interval_s); a keyframe that takes longer goes out as geometry only and its labels are dropped "
        "when they come (segmentation_late; 0: wait always)",
    )
    max_waiting_frames: int = Field(
        100,
        ge=1,
        description="geometry-only scans that may wait, in order, behind a keyframe being segmented "
        "(~1 MB each); beyond, the input waits in its buffer (10 s at 10 Hz: longer than one CLIPSeg pass on a CPU)",
    )


class NodesConfig(StageConfig):
    """The Explorer's processes on Zenoh (explorer node ... / explorer serve)."""

    endpoint: str = Field(
        "tcp/127.0.0.1:7447",
        description="the handover node's router listens here; the other nodes and Inspectors connect",
    )
    state_dir: Path = Field(
        Path("explorer_state"), description="checkpoints, chunk store and bundle history of the nodes"
    )
    replay_rate: float = Field(1.0, ge=0.0, description="bag replay speed (1 = real time, 0 = as fast as possible)")
    publish_every_frames: int = Field(
        50, ge=1, description="the map node publishes graph + map after this many new scans"
    )
    idle_flush_s: float = Field(2.0, gt=0.0, description="... or when no scan came for this long and something changed")
    map_voxel_m: float = Field(0.05, gt=0.0, description="voxel of the accumulated map handed to the Inspector")
    scan_cache_frames: int = Field(
        60,
        ge=0,
        description="perceive keeps its last scans (cloud + odom) for a restarted map node to recover; "
        "cover track.checkpoint_every_frames plus the scans of a restart (~2 MB per 65k-point scan; 0 = none)",
    )
    map_inbox_scans: int = Field(
        100,
        ge=1,
        description="clouds that may wait in the map node's inbox (~1 MB each); beyond, a cloud is dropped "
        "and counted (inbox_full), and the gap it leaves is asked of perceive's scan archive like any other",
    )
    gap_wait_s: float = Field(
        5.0,
        ge=0.0,
        description="the map node holds scans after a gap in perceive's frame numbers this long for the missing ones to be recovered",
    )
    replay_linger_s: float = Field(
        120.0,
        ge=0.0,
        description="after a replay, perceive keeps its cache up until the map node saw the last scan, at most this long",
    )
    ros_keys: dict[str, str] = Field(
        default_factory=lambda: {
            "camera_info": "camera/camera_info",
            "tf_static": "tf_static",
            "odom": "odom",
            "image": "camera/image_raw",
            "cloud": "lidar/points",
        },
        description="live input: role -> Zenoh key carrying that ROS 2 topic's CDR messages (zenoh-bridge-ros2dds "
        "names; add labels for simulated ground truth)",
    )
    stats_log_s: float = Field(
        30.0,
        ge=0.0,
        description="every node logs its stats (messages, bytes, errors, lag) this often (0 = only at start and exit)",
    )
    zenoh_config: Path | None = Field(
        None,
        description="Zenoh JSON5 file every node's session starts from (deploy/zenoh/explorer.json5: link lease, keep-alive, retry); "
        "mode, endpoints, scouting, shared memory, TLS and access control are still set by the node",
    )
    # Security (docs/security.md). All three TLS files or none; the endpoint is then tls/HOST:PORT.
    tls_root_ca: Path | None = Field(
        None, description="mission CA certificate (PEM) every peer's certificate must chain to; enables mutual TLS"
    )
    tls_certificate: Path | None = Field(
        None, description="this Explorer's certificate (PEM), common name = its identity"
    )
    tls_private_key: Path | None = Field(None, description="the certificate's private key (PEM)")
    access_control: bool = Field(False, description="the handover router admits only the identities below (needs TLS)")
    explorer_identities: list[str] = Field(
        default_factory=lambda: ["explorer-1"],
        description="certificate common names that may publish bundles, serve chunks and run Explorer nodes",
    )
    inspector_identities: list[str] = Field(
        default_factory=lambda: ["inspector-1"],
        description="certificate common names that may fetch the handover and put acks",
    )
    relay_identities: list[str] = Field(
        default_factory=list,
        description="certificate common names of breadcrumb relays (`relay-<n>`, docs/relay.md): they may re-publish "
        "bundles, answer chunk queries and forward every Inspector's ack (the channel table's relay rights)",
    )
    bridge_identities: list[str] = Field(
        default_factory=list,
        description="certificate common names of the live-input bridges (`bridge-<robot>`, `make-certs --bridge`, docs/live.md): "
        "under access_control they may put on the keys of ros_keys and nothing else; empty: no bridge is admitted",
    )
    signing_key: Path | None = Field(
        None,
        description="Ed25519 private key (PEM) the handover node signs every bundle with; Inspectors hold its public key",
    )

    @field_validator("endpoint")
    @classmethod
    def _endpoint_form(cls, value: str) -> str:
        return check_endpoint(value)

    @model_validator(mode="after")
    def _security_consistent(self) -> NodesConfig:
        given = [f for f in ("tls_root_ca", "tls_certificate", "tls_private_key") if getattr(self, f) is not None]
        if given and len(given) != 3:
            raise ValueError(f"TLS needs tls_root_ca, tls_certificate and tls_private_key together; got only {given}")
        if given and not self.endpoint.startswith("tls/"):
            raise ValueError(f"with TLS files the endpoint must be tls/HOST:PORT, got {self.endpoint!r}")
        if self.access_control and not given:
            raise ValueError("access_control identifies peers by certificate: set the tls_* files too")
        return self


_ROS_NAME = r"^[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$"  # a relative ROS 2 topic name or namespace


class Ros2OutputConfig(StageConfig):
    """The Inspector's ROS 2 outputs (docs/ros2.md): CDR messages on Zenoh keys named the way
    zenoh-bridge-ros2dds maps a topic (key `<namespace>/<topic>` = ROS 2 topic `/<namespace>/<topic>`),
    latched, from a Zenoh session of their own (never the handover link)."""

    enabled: bool = Field(True, description="publish the plan, markers and map after each completed bundle version")
    connect: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="endpoints the outputs' session connects to (retried until they answer): by default a zenoh-bridge-ros2dds started "
        "with its default listener on this machine",
    )
    listen: list[str] = Field(
        default_factory=list,
        description="endpoints it listens on instead or as well: a bridge or client started with -e connects here",
    )
    namespace: str | None = Field(
        None,
        pattern=f"^$|{_ROS_NAME}",
        description="ROS 2 namespace of every topic (no leading slash; empty: none); null: the Inspector's id as a ROS name "
        "(inspector-1 -> inspector_1), so several Inspectors behind one bridge do not mix",
    )
    frame_id: str = Field(
        "map",
        min_length=1,
        description="header frame_id of every message: the Explorer's world frame the plan and map are in",
    )
    poses_topic: str = Field(
        "standoff_poses",
        pattern=_ROS_NAME,
        description="geometry_msgs/msg/PoseArray: the stand-off poses in visit order",
    )
    path_topic: str = Field(
        "standoff_path", pattern=_ROS_NAME, description="nav_msgs/msg/Path: the same poses as a path in visit order"
    )
    markers_topic: str = Field(
        "deposit_markers",
        pattern=_ROS_NAME,
        description="visualization_msgs/msg/MarkerArray: outline, normal arrow and label per planned polygon",
    )
    tiles_topic: str = Field(
        "map_tiles",
        pattern=_ROS_NAME,
        description="namespace of the tiled map: one latched sensor_msgs/msg/PointCloud2 topic per handover tile "
        "(<tiles_topic>/t_<i>_<j>_<k>, a minus sign written m), published only when the tile's content hash changes",
    )
    tiles_index_topic: str = Field(
        "map_tiles_index",
        pattern=_ROS_NAME,
        description="diagnostic_msgs/msg/DiagnosticStatus naming every tile topic and its content hash, published "
        "when a tile changed",
    )
    overview: bool = Field(
        True, description="also publish a decimated whole-map cloud (voxel centres) when a tile changed"
    )
    overview_topic: str = Field(
        "map_overview", pattern=_ROS_NAME, description="sensor_msgs/msg/PointCloud2: the decimated whole map"
    )
    overview_voxel_m: float = Field(
        0.2, gt=0.0, description="voxel edge of the overview, metres (doubled until it fits overview_max_points)"
    )
    overview_max_points: int = Field(
        20_000, gt=0, description="at most this many points in the overview (12 bytes each)"
    )
    whole_map: bool = Field(
        False,
        description="also publish the whole received map as one PointCloud2 on map_topic after every plan "
        "(the former output: its bytes grow with the map, per plan)",
    )
    map_topic: str = Field(
        "map_cloud",
        pattern=_ROS_NAME,
        description="sensor_msgs/msg/PointCloud2: the whole received map (x, y, z float32), with whole_map",
    )
    normal_arrow_m: float = Field(0.5, gt=0.0, description="length of each polygon's normal arrow marker, metres")
    outline_width_m: float = Field(0.03, gt=0.0, description="line width of the polygon outlines, metres")
    label_height_m: float = Field(0.25, gt=0.0, description="text height of the deposit labels, metres")


class MergeConfig(StageConfig):
    """A deposit two Explorers saw, planned once (explorer/fleet/merge.py): when two Explorers'
    polygons, in the mission frame, are one deposit."""

    enabled: bool = Field(True, description="off: every Explorer's polygons are planned as they come")
    min_overlap: float = Field(
        0.2, gt=0.0, le=1.0, description="in-plane intersection over the smaller polygon's area at least this"
    )
    max_normal_deg: float = Field(45.0, gt=0.0, le=180.0, description="normals at most this far apart, degrees")
    max_plane_gap_m: float = Field(0.5, gt=0.0, description="centroids at most this far apart along the normal")


class FleetRegisterConfig(StageConfig):
    """A fleet Inspector registering an Explorer's map itself (docs/fleet.md, Frames): an Explorer
    whose bundle says its start was not surveyed (alignment refused, `not_registered`) is
    registered to the reference Explorer's received map (explorer/fleet/align.register_maps, off the
    receiver threads) and planned in the mission frame by the result."""

    enabled: bool = Field(True, description="register not-surveyed Explorers' maps here; off: they stay unplanned")
    reference_explorer: str = Field(
        "",
        description="the Explorer to register to (its bundle must carry a surveyed alignment, or none); '': the "
        "lowest Explorer id whose bundle does",
    )
    min_changed_tiles: int = Field(
        3,
        ge=1,
        description="register an Explorer again once this many of its or the reference's tiles are new, changed or "
        "gone since its last registration (each registration is seconds of CPU)",
    )
    align: AlignConfig = Field(
        default_factory=AlignConfig,
        description="the registration's parameters (its world_from_odom, surveyed and reference fields are not used)",
    )


class InspectorConfig(StageConfig):
    """Inspector: stand-off and coverage poses."""

    eta_m: float = Field(1.0, gt=0.0, description="payload stand-off distance along the polygon normal")
    footprint_m: float = Field(0.5, gt=0.0, description="payload footprint side at the stand-off; viewpoint spacing")
    plan_others: bool = Field(
        False,
        description="where the bundle assigns areas by Inspector id: after this Inspector's own areas, "
        "also plan the other Inspectors' (visited after its own); off: only its own",
    )
    max_bundle_age_s: float | None = Field(
        None,
        gt=0.0,
        description="refuse a bundle created longer ago than this (counted stale_bundle; needs the robots' clocks "
        "within it of each other); None: no bound. Older versions than the newest accepted are refused anyway (rollback)",
    )
    ros2: Ros2OutputConfig = Field(
        default_factory=Ros2OutputConfig, description="ROS 2 outputs on Zenoh (docs/ros2.md)"
    )
    merge: MergeConfig = Field(
        default_factory=MergeConfig, description="a fleet: deposits two Explorers saw, planned once (docs/fleet.md)"
    )
    registration: FleetRegisterConfig = Field(
        default_factory=FleetRegisterConfig,
        description="a fleet: maps of Explorers whose start was not surveyed, registered here (docs/fleet.md)",
    )


class RelayConfig(StageConfig):
    """A breadcrumb relay (`explorer relay`, docs/relay.md): store-and-forward of the handover."""

    max_store_bytes: int = Field(
        512 * 1024 * 1024,
        gt=0,
        description="bound on the chunk bytes the relay stores; chunks no kept version references go first, then older "
        "versions; tiles of the newest version beyond it are not fetched (counted `store_full`)",
    )
    keep_versions: int = Field(
        2, ge=1, description="signed bundle versions kept (the newest first); their chunks are never evicted"
    )
    fetch_timeout_s: float = Field(5.0, gt=0.0, description="how long one chunk query upstream waits for its replies")
    fetches_in_flight: int = Field(
        4, ge=1, description="chunk queries upstream at one time (a slow hop is kept busy, not flooded)"
    )
    retry_s: float = Field(0.5, gt=0.0, description="pause after a round that fetched nothing (upstream away)")
    ack_repeat_s: float = Field(
        5.0,
        gt=0.0,
        description="every cached ack is put again this often, and at once when a hop comes up: a put lost on a dying "
        "hop is not lost for good",
    )
    stats_every_s: float = Field(1.0, gt=0.0, description="STORE/stats/relay.json is rewritten this often")


class SecurityConfig(StageConfig):
    """The security profile every process of the mission starts under (docs/security.md,
    explorer/security_profile.py); the `--secure` / `--insecure` flags override it."""

    profile: Literal["secure", "lab"] | None = Field(
        None,
        description="secure: mutual TLS, access control and bundle signing (Explorer), --explorer-key (Inspector, relay) "
        "all required, a missing one refused at start; lab: runs with whatever is set, after a WARNING banner naming "
        "what is off; null: secure when the TLS files are set, else lab",
    )


class MissionConfig(StageConfig):
    """Everything a run needs, one section per stage."""

    mission_id: str = "sim-mission"
    robot_id: str = "explorer-1"
    bag: BagConfig = Field(default_factory=BagConfig)
    see: SeeConfig = Field(default_factory=SeeConfig)
    locate: LocateConfig = Field(default_factory=LocateConfig)
    track: TrackConfig = Field(default_factory=TrackConfig)
    relocalise: RelocaliseConfig = Field(default_factory=RelocaliseConfig)
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    align: AlignConfig = Field(default_factory=AlignConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    plan: PlanConfig = Field(default_factory=PlanConfig)
    handover: HandoverConfig = Field(default_factory=HandoverConfig)
    nodes: NodesConfig = Field(default_factory=NodesConfig)
    perceive: PerceiveConfig = Field(default_factory=PerceiveConfig)
    inspector: InspectorConfig = Field(default_factory=InspectorConfig)
    relay: RelayConfig = Field(default_factory=RelayConfig)
    security: SecurityConfig = Field(default_factory=SecurityConfig)


def _set_dotted(tree: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = tree
    for key in keys[:-1]:
        child = node.setdefault(key, {})
        if not isinstance(child, dict):
            raise ValueError(f"override {dotted!r}: {key!r} is not a section")
        node = child
    node[keys[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """Split `section.field=value`; the value is parsed as YAML so numbers and lists work."""
    if "=" not in text:
        raise ValueError(f"override {text!r} must look like section.field=value")
    key, raw = text.split("=", 1)
    return key.strip(), yaml.safe_load(raw)


def load_config(path: Path | None = None, overrides: list[str] | None = None) -> MissionConfig:
    """Defaults, then the YAML file (if any), then each `a.b=value` override, validated once."""
    tree: dict[str, Any] = {}
    if path is not None:
        loaded = yaml.safe_load(Path(path).read_text()) or {}
        if not isinstance(loaded, dict):
            raise ValueError(f"{path}: top level must be a mapping, got {type(loaded).__name__}")
        tree = loaded
    for text in overrides or []:
        key, value = parse_override(text)
        _set_dotted(tree, key, value)
    return MissionConfig.model_validate(tree)


def dump_config(config: StageConfig, path: Path) -> None:
    """Write the config as used, as YAML, so the run can be repeated from its own output folder."""
    Path(path).write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
