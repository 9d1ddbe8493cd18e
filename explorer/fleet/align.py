"""A common frame for a fleet's maps (issue 23, part 4).

The default is a shared mission frame: each Explorer's odometry started from a surveyed pose,
configured as `AlignConfig.world_from_odom`. When a start was not surveyed, this Explorer's map
(odometry frame) is registered to a reference Explorer's map (mission frame) where they overlap:

1. both maps downsampled to `voxel_m` (and to `coarse_voxel_m` for step 2);
2. coarse: a global match of FPFH features by RANSAC (Open3D), or the caller's guess;
3. the overlap: this map's points within `overlap_margin_m` of the reference under the coarse
   transform (the tiles both maps hold); fewer than `min_overlap_points`: refused;
4. fine: `track.relocalise.register_scan` (point-to-plane ICP, coarse to fine, with its fitness,
   RMSE and pinned-direction checks), then one more check: ICP's pairs must pin the translation in
   all three directions (relocalise asks two; a map-to-map transform has no guess to fall back on
   along a third, so a straight drift, pinned across but not along, is refused).

A refusal names its reason (`REFUSALS`), so a node counts them by name. Pure: numpy arrays and
Open3D in memory, no files, no transport.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from explorer.config import AlignConfig, RelocaliseConfig
from explorer.track.relocalise import register_scan

# Why an alignment was refused, by name: the counters a node keeps (`not_registered`: the start
# was not surveyed and nothing registered the map, as in the live handover node).
REFUSALS = ("too_few_points", "too_little_overlap", "degenerate", "poor_fit", "not_registered")


@dataclass
class Alignment:
    """T_ref_odom (4, 4) float64: the reference frame (the mission world) from this Explorer's
    odometry frame; status `surveyed` (configured), `registered` (map-to-map, accepted) or `refused`
    (then T_ref_odom is the coarse guess or identity and must not be used); reason one of REFUSALS
    with a sentence in `detail`; fitness and RMSE (m) of the final ICP; overlap_points, downsampled
    points of this map in the overlap; constraint, the smallest eigenvalue of mean(n n^T) over the
    ICP pairs' normals (how well the weakest direction of translation is pinned)."""

    T_ref_odom: np.ndarray
    status: str
    reason: str = ""
    detail: str = ""
    fitness: float = 0.0
    rmse_m: float = float("inf")
    overlap_points: int = 0
    constraint: float = 0.0

    @property
    def usable(self) -> bool:
        return self.status in ("surveyed", "registered")


def surveyed(config: AlignConfig) -> Alignment:
    """The configured world_from_odom as an Alignment (status `surveyed`). Raises ValueError when it
    is not a rigid 4x4 transform."""
    T = np.asarray(config.world_from_odom, np.float64)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"world_from_odom must be a 4x4 rigid transform with last row 0 0 0 1, got {T.tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("world_from_odom's rotation is not orthonormal with determinant +1")
    return Alignment(T, "surveyed")


def _downsample(points: np.ndarray, voxel_m: float):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64).reshape(-1, 3)))
    return pcd.voxel_down_sample(voxel_m)


def global_match(moving, reference, config: AlignConfig) -> np.ndarray:
    """T_ref_moving (4, 4) from FPFH features matched by RANSAC between two downsampled Open3D clouds
    (normals estimated here). Identity when either cloud is too small to describe."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    features = []
    for pcd in (moving, reference):
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * config.coarse_voxel_m, max_nn=30))
        features.append(
            reg.compute_fpfh_feature(
                pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=config.feature_radius_m, max_nn=100)
            )
        )
    # Open3D's RANSAC draws from its own generator: seeded, so one input gives one answer.
    o3d.utility.random.seed(0)
    result = reg.registration_ransac_based_on_feature_matching(
        moving,
        reference,
        features[0],
        features[1],
        True,
        config.ransac_distance_m,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(config.ransac_distance_m),
        ],
        reg.RANSACConvergenceCriteria(config.ransac_iterations, 0.999),
    )
    return np.asarray(result.transformation, np.float64)


def register_maps(
    moving_odom: np.ndarray, reference_world: np.ndarray, config: AlignConfig, guess: np.ndarray | None = None
) -> Alignment:
    """Register this Explorer's map to the reference map where they overlap.

    moving_odom: (N, 3) float points of this Explorer's map, its odometry frame, metres;
    reference_world: (M, 3) the reference Explorer's map in the mission world frame; guess: optional
    (4, 4) T_world_odom to start from instead of the global feature match. Returns an Alignment,
    `registered` or `refused` with its reason (see the module docstring for the steps)."""
    from scipy.spatial import cKDTree

    moving = _downsample(moving_odom, config.voxel_m)
    reference = _downsample(reference_world, config.voxel_m)
    n_moving, n_reference = len(moving.points), len(reference.points)
    if min(n_moving, n_reference) < config.min_overlap_points:
        return Alignment(
            np.eye(4), "refused", "too_few_points", f"maps of {n_moving} and {n_reference} points at {config.voxel_m} m"
        )
    if guess is None:
        T0 = global_match(
            _downsample(moving_odom, config.coarse_voxel_m), _downsample(reference_world, config.coarse_voxel_m), config
        )
    else:
        T0 = np.asarray(guess, np.float64)
    src = np.asarray(moving.points)
    ref = np.asarray(reference.points)
    src_world = src @ T0[:3, :3].T + T0[:3, 3]
    near_ref, _ = cKDTree(ref).query(src_world, distance_upper_bound=config.overlap_margin_m)
    overlap = src[np.isfinite(near_ref)]
    if len(overlap) < config.min_overlap_points:
        return Alignment(
            T0,
            "refused",
            "too_little_overlap",
            f"{len(overlap)} of {n_moving} points within {config.overlap_margin_m} m of the reference "
            f"(at least {config.min_overlap_points})",
            overlap_points=len(overlap),
        )
    # The reference around the overlap only: ICP's pairs, fitness and pinned directions then speak
    # of what both maps hold, not of drifts only the reference mapped.
    near_src, _ = cKDTree(src_world).query(
        ref, distance_upper_bound=config.overlap_margin_m + config.max_correspondence_m[0]
    )
    target = ref[np.isfinite(near_src)]
    icp = RelocaliseConfig(
        voxel_m=config.voxel_m,
        normal_radius_m=config.normal_radius_m,
        max_correspondence_m=config.max_correspondence_m,
        max_iterations=config.max_iterations,
        min_points=min(config.min_overlap_points, 200),
        min_constraint=config.min_constraint,
        min_fitness=config.min_fitness,
        max_rmse_m=config.max_rmse_m,
        # The coarse match is within the RANSAC distance; ICP may move it by its first round's reach.
        max_correction_m=config.max_correspondence_m[0] * 2,
        max_correction_deg=10.0,
    )
    result = register_scan(overlap.astype(np.float32), T0, target, icp)

    common = dict(
        fitness=result.fitness, rmse_m=result.rmse_m, overlap_points=len(overlap), constraint=result.constraint
    )
    if not result.accepted:
        code = "degenerate" if result.reason.startswith("degenerate") else "poor_fit"
        if result.reason.startswith("too few"):
            code = "too_little_overlap"
        return Alignment(T0, "refused", code, result.reason, **common)
    if result.constraint < config.min_constraint:
        return Alignment(
            T0,
            "refused",
            "degenerate",
            f"degenerate: the weakest direction of translation is pinned {result.constraint:.4f} < {config.min_constraint}",
            **common,
        )
    return Alignment(result.T_world_lidar, "registered", **common)


def alignment_error(T_est: np.ndarray, T_true: np.ndarray, at: np.ndarray) -> tuple[float, float]:
    """How far an estimated T_world_odom (4, 4) is from the true one: metres between where they put
    the point `at` (3,) of the odometry frame (the overlap's centre: where the maps are used), and
    degrees of the rotation between them."""
    p = np.asarray(at, np.float64)
    moved = (T_est[:3, :3] @ p + T_est[:3, 3]) - (T_true[:3, :3] @ p + T_true[:3, 3])
    R = T_est[:3, :3].T @ T_true[:3, :3]
    angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
    return float(np.linalg.norm(moved)), angle


def frame_alignment(alignment: Alignment, reference_explorer: str = ""):
    """The schema's FrameAlignment (1.5) for a bundle, or None for a surveyed identity (the
    Explorer's frame is the mission frame: the bundle stays as a one-Explorer mission's was). A
    refused alignment carries the identity, as the schema asks, and its reason."""
    from schema.messages import FrameAlignment

    if alignment.status == "surveyed":
        if np.array_equal(alignment.T_ref_odom, np.eye(4)):
            return None
        return FrameAlignment(world_from_odom=alignment.T_ref_odom, status="surveyed")
    registered = alignment.status == "registered"
    return FrameAlignment(
        world_from_odom=alignment.T_ref_odom if registered else np.eye(4),
        status=alignment.status,
        reason=alignment.reason,
        reference_explorer=reference_explorer,
        fitness=float(np.clip(alignment.fitness, 0.0, 1.0)),
        rmse_m=float(alignment.rmse_m) if np.isfinite(alignment.rmse_m) else 0.0,
    )


def explorer_alignment(config: AlignConfig, map_odom: np.ndarray, reference_world: np.ndarray | None) -> Alignment:
    """This Explorer's alignment: the configured surveyed pose, or (config.surveyed false) its map
    (N, 3), odometry frame, registered to the reference map (M, 3), mission frame; refused as
    `too_few_points` when there is no reference map to register to."""
    if config.surveyed:
        return surveyed(config)
    if reference_world is None or len(reference_world) == 0:
        return Alignment(np.eye(4), "refused", "too_few_points", "no reference map to register to")
    return register_maps(map_odom, reference_world, config)
