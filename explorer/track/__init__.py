"""Track stage: per-instance outlier rejection, world transform, persistent labelled boxes."""

from explorer.track.checkpoint import load_checkpoint, save_checkpoint, write_atomic
from explorer.track.cluster import (
    Observation,
    TrackError,
    dbscan_labels,
    largest_cluster_mask,
    observations_from_cloud,
)
from explorer.track.mapper import (
    AabbGrid,
    DepositMap,
    IntegrateResult,
    LabelledBox,
    iomv,
    voxel_merge,
)
from explorer.track.pose import PoseBuffer, PoseError, interpolate_pose

__all__ = [
    "AabbGrid",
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
    "load_checkpoint",
    "observations_from_cloud",
    "save_checkpoint",
    "voxel_merge",
    "write_atomic",
]
