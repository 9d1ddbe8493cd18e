"""Locate stage: pair images with scans, project scans into images, build augmented clouds."""

from explorer.locate.project import (
    AUGMENTED_CLOUD_DTYPE,
    LidarProjector,
    LocateError,
    augment_cloud,
    cloud_xyz,
    pack_rgb,
    transform_points,
    unpack_rgb,
)
from explorer.locate.sync import ApproximateTimeSync, SyncStats

__all__ = [
    "AUGMENTED_CLOUD_DTYPE",
    "ApproximateTimeSync",
    "LidarProjector",
    "LocateError",
    "SyncStats",
    "augment_cloud",
    "cloud_xyz",
    "pack_rgb",
    "transform_points",
    "unpack_rgb",
]
