"""Per-frame outlier rejection and observations (paper III-C, steps i-ii).

Each instance S of a class L in one augmented cloud is cleaned by DBSCAN (Open3D) and only its
largest cluster is kept: label bleeding across an object edge puts a few background points
far behind the instance, and those form small clusters or noise. The survivor is moved into the
world frame and becomes an `Observation`, the unit Track associates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from explorer.config import TrackConfig
from explorer.locate.project import AUGMENTED_CLOUD_DTYPE, transform_points


class TrackError(ValueError):
    """Inputs of Track are malformed."""


@dataclass
class Observation:
    """One instance seen in one frame, after outlier rejection.

    points: (N, 3) float32 world frame, metres. confidence: (N,) float32. sensor_position:
    (3,) float64 world position of the LiDAR that saw it. label: class id (>= 1).
    instance: the frame's instance id S (only meaningful within its frame).
    """

    label: int
    instance: int
    points: np.ndarray
    confidence: np.ndarray
    sensor_position: np.ndarray
    stamp_ns: int = 0


def dbscan_labels(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """Open3D DBSCAN: (N, 3) points -> (N,) int32 labels, -1 = noise.

    A point is core when at least min_points points (itself included) lie within eps, as in
    scikit-learn's `min_samples`.
    """
    import open3d as o3d

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise TrackError(f"points must be (N, 3), got {pts.shape}")
    if pts.shape[0] == 0:
        return np.zeros(0, np.int32)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    return np.asarray(pcd.cluster_dbscan(eps=eps, min_points=min_points, print_progress=False), dtype=np.int32)


def largest_cluster_mask(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """(N,) bool mask of the largest DBSCAN cluster; ties go to the cluster holding the lowest
    point index, so the answer does not depend on how clusters are numbered. All False when
    every point is noise."""
    labels = dbscan_labels(points, eps, min_points)
    mask = np.zeros(labels.size, bool)
    valid = labels >= 0
    if not valid.any():
        return mask
    ids, first, counts = np.unique(labels[valid], return_index=True, return_counts=True)
    first = np.flatnonzero(valid)[first]
    best = ids[np.lexsort((first, -counts))[0]]
    return labels == best


def observations_from_cloud(
    cloud: np.ndarray, T_world_lidar: np.ndarray, config: TrackConfig, stamp_ns: int = 0
) -> list[Observation]:
    """Augmented cloud (M,) AUGMENTED_CLOUD_DTYPE in the lidar frame -> one Observation per
    (L, S) instance with L > 0, S > 0 and at least min_instance_points points both before and
    after DBSCAN. T_world_lidar: (4, 4) pose of the lidar at the scan's stamp."""
    if cloud.dtype != AUGMENTED_CLOUD_DTYPE:
        raise TrackError(f"cloud must have AUGMENTED_CLOUD_DTYPE, got {cloud.dtype}")
    T = np.asarray(T_world_lidar, dtype=np.float64)
    if T.shape != (4, 4):
        raise TrackError(f"T_world_lidar must be (4, 4), got {T.shape}")
    sel = np.flatnonzero((cloud["L"] > 0) & (cloud["S"] > 0))
    if sel.size == 0:
        return []
    key = (cloud["L"][sel].astype(np.int64) << 32) | cloud["S"][sel].astype(np.int64)
    order = np.argsort(key, kind="stable")
    sel, key = sel[order], key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], key.size]
    sensor = T[:3, 3].copy()
    out: list[Observation] = []
    for s, e in zip(starts, ends, strict=True):
        if e - s < config.min_instance_points:
            continue
        idx = sel[s:e]
        xyz = np.stack([cloud["x"][idx], cloud["y"][idx], cloud["z"][idx]], 1)
        keep = largest_cluster_mask(xyz, config.dbscan_eps_m, config.dbscan_min_points)
        if keep.sum() < config.min_instance_points:
            continue
        out.append(
            Observation(
                label=int(key[s] >> 32),
                instance=int(key[s] & 0xFFFFFFFF),
                points=transform_points(T, xyz[keep]).astype(np.float32),
                confidence=cloud["c"][idx][keep].astype(np.float32),
                sensor_position=sensor,
                stamp_ns=int(stamp_ns),
            )
        )
    return out
