"""Track stage: per-instance outlier rejection, world transform, persistent labelled boxes."""

from explorer.track.checkpoint import load_checkpoint, save_checkpoint, write_atomic
from explorer.track.cluster import (
    ClusterStats,
    Observation,
    TrackError,
    dbscan_labels,
    largest_cluster_mask,
    largest_cluster_mask_voxels,
    observations_from_cloud,
    observations_with_stats,
    weighted_dbscan_labels,
)
from explorer.track.mapper import (
    AabbGrid,
    DepositMap,
    IntegrateResult,
    LabelledBox,
    iomv,
    merge_voxels,
    voxel_keys,
    voxel_merge,
)
from explorer.track.pose import PoseBuffer, PoseError, interpolate_pose

__all__ = [
    "AabbGrid",
    "ClusterStats",
    "DepositMap",
    "IntegrateResult",
    "LabelledBox",
    "Observation",
    "PoseBuffer",
    "PoseError",
    "TrackError",
    "dbscan_labels",
    "interpolate_pose",
    "iomv",
    "largest_cluster_mask",
    "largest_cluster_mask_voxels",
    "load_checkpoint",
    "merge_voxels",
    "observations_from_cloud",
    "observations_with_stats",
    "save_checkpoint",
    "voxel_keys",
    "voxel_merge",
    "weighted_dbscan_labels",
    "write_atomic",
]
