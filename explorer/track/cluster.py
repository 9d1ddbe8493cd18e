"""Per-frame outlier rejection and observations (paper III-C, steps i-ii).

Each instance S of a class L in one augmented cloud is cleaned by DBSCAN (Open3D) and only its
largest cluster is kept: label bleeding across an object edge puts a few background points
far behind the instance, and those form small clusters or noise. The survivor is moved into the
world frame and becomes an `Observation`, the unit Track associates.

Bounded cost: DBSCAN on raw points costs about (points x neighbours within eps), and a
segmenter that labels most of an image makes one instance of a whole wall (tens of thousands of
points, hundreds of neighbours each near the sensor). An instance above
`cluster_downsample_above_points` points is therefore clustered on its voxel centroids
(`cluster_voxel_m`, about a third of eps), each weighted by the raw points it holds, with a
weighted DBSCAN (a centroid is core when the points of the centroids within eps, its own
included, reach min_points); the largest cluster by raw points is kept and every raw point of
its voxels goes on, with its own position and confidence. DBSCAN's input is then bounded by the
instance's surface in voxels, not by its points. Only the `max_instances_per_frame` largest
instances of a frame are clustered; the rest are counted (`ClusterStats`), never silently lost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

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


@dataclass
class ClusterStats:
    """What the outlier rejection of one frame did, in counts.

    instances: (L, S) instances with at least min_instance_points points; instances_capped /
    points_capped: those of them (and their points) left out by max_instances_per_frame, the
    smallest first; instances_downsampled / points_downsampled: instances (and their raw points)
    clustered on voxel centroids; dbscan_points: points DBSCAN ran on over the frame (raw points
    or voxel centroids)."""

    instances: int = 0
    instances_capped: int = 0
    points_capped: int = 0
    instances_downsampled: int = 0
    points_downsampled: int = 0
    dbscan_points: int = 0

    def add(self, other: ClusterStats) -> None:
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))


def weighted_dbscan_labels(points: np.ndarray, weights: np.ndarray, eps: float, min_weight: float) -> np.ndarray:
    """DBSCAN of weighted points: (N, 3) points, (N,) weights > 0 -> (N,) int32 labels, -1 = noise.

    A point is core when the weights of the points within eps, its own included, sum to at
    least min_weight (with unit weights: DBSCAN with min_points = min_weight). Clusters are the
    connected components of core points within eps of each other; a border point joins the
    cluster of its lowest-index core neighbour. Labels number clusters by their lowest index.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    n = pts.shape[0]
    if n == 0:
        return np.zeros(0, np.int32)
    pairs = cKDTree(pts).query_pairs(eps, output_type="ndarray")
    i, j = (pairs[:, 0], pairs[:, 1]) if pairs.size else (np.zeros(0, np.int64), np.zeros(0, np.int64))
    mass = w + np.bincount(i, weights=w[j], minlength=n) + np.bincount(j, weights=w[i], minlength=n)
    core = mass >= min_weight
    both = core[i] & core[j]
    graph = coo_matrix((np.ones(int(both.sum()), np.int8), (i[both], j[both])), shape=(n, n))
    _, component = connected_components(graph, directed=False)
    labels = np.full(n, -1, np.int64)
    labels[core] = component[core]
    # Border points: a non-core point within eps of a core one takes the lowest-index core's cluster.
    border, anchor = (
        np.r_[i[core[j] & ~core[i]], j[core[i] & ~core[j]]],
        np.r_[j[core[j] & ~core[i]], i[core[i] & ~core[j]]],
    )
    if border.size:
        order = np.lexsort((anchor, border))
        border, anchor = border[order], anchor[order]
        first = np.r_[True, border[1:] != border[:-1]]
        labels[border[first]] = labels[anchor[first]]
    valid = labels >= 0
    if valid.any():
        # Renumber by each cluster's lowest point index: stable whatever the graph numbering.
        ids, first_index = np.unique(labels[valid], return_index=True)
        rank = np.empty(ids.size, np.int64)
        rank[np.argsort(np.flatnonzero(valid)[first_index])] = np.arange(ids.size)
        labels[valid] = rank[np.searchsorted(ids, labels[valid])]
    return labels.astype(np.int32)


def voxel_centroids(points: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) points -> (centroids (V, 3) float64, counts (V,) int64, inverse (N,) int64: the
    voxel of each point), voxels of side voxel_m on a grid aligned with the points' frame."""
    pts = np.asarray(points, dtype=np.float64)
    q = np.floor(pts / voxel_m).astype(np.int64)
    q -= q.min(axis=0)
    span = q.max(axis=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0**62:
        raise TrackError(f"instance spans {span} voxels of {voxel_m} m: too large to key")
    # One packed int64 key per voxel: a 1-D unique is several times faster than unique(axis=0).
    key = (q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    centroids = (
        np.stack([np.bincount(inverse, weights=pts[:, k], minlength=counts.size) for k in range(3)], 1)
        / counts[:, None]
    )
    return centroids, counts, inverse


def largest_cluster_mask_voxels(
    points: np.ndarray, eps: float, min_points: int, voxel_m: float
) -> tuple[np.ndarray, int]:
    """The largest cluster, found on voxel centroids: (N, 3) points -> ((N,) bool mask of every
    point in the kept voxels, number of centroids DBSCAN ran on). Cluster size is counted in raw
    points; ties go to the cluster holding the lowest voxel. All False when every voxel is noise."""
    centroids, counts, inverse = voxel_centroids(points, voxel_m)
    labels = weighted_dbscan_labels(centroids, counts, eps, min_points)
    valid = labels >= 0
    if not valid.any():
        return np.zeros(inverse.size, bool), int(centroids.shape[0])
    size = np.bincount(labels[valid], weights=counts[valid])
    best = int(np.argmax(size))  # argmax takes the first maximum: clusters are numbered by lowest voxel
    return (labels == best)[inverse], int(centroids.shape[0])


def observations_from_cloud(
    cloud: np.ndarray, T_world_lidar: np.ndarray, config: TrackConfig, stamp_ns: int = 0
) -> list[Observation]:
    """Augmented cloud (M,) AUGMENTED_CLOUD_DTYPE in the lidar frame -> one Observation per
    (L, S) instance with L > 0, S > 0 and at least min_instance_points points both before and
    after DBSCAN. T_world_lidar: (4, 4) pose of the lidar at the scan's stamp. See
    `observations_with_stats` for what was capped or downsampled."""
    return observations_with_stats(cloud, T_world_lidar, config, stamp_ns)[0]


def observations_with_stats(
    cloud: np.ndarray, T_world_lidar: np.ndarray, config: TrackConfig, stamp_ns: int = 0
) -> tuple[list[Observation], ClusterStats]:
    """`observations_from_cloud` and the counts of what its cost bounds did (`ClusterStats`)."""
    if cloud.dtype != AUGMENTED_CLOUD_DTYPE:
        raise TrackError(f"cloud must have AUGMENTED_CLOUD_DTYPE, got {cloud.dtype}")
    T = np.asarray(T_world_lidar, dtype=np.float64)
    if T.shape != (4, 4):
        raise TrackError(f"T_world_lidar must be (4, 4), got {T.shape}")
    stats = ClusterStats()
    sel = np.flatnonzero((cloud["L"] > 0) & (cloud["S"] > 0))
    if sel.size == 0:
        return [], stats
    key = (cloud["L"][sel].astype(np.int64) << 32) | cloud["S"][sel].astype(np.int64)
    order = np.argsort(key, kind="stable")
    sel, key = sel[order], key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], key.size]
    big = (ends - starts) >= config.min_instance_points
    starts, ends = starts[big], ends[big]
    stats.instances = int(starts.size)
    if config.max_instances_per_frame and starts.size > config.max_instances_per_frame:
        # Keep the largest (ties: the lower (L, S) key), then go on in key order as before.
        by_size = np.lexsort((starts, -(ends - starts)))
        kept = np.sort(by_size[: config.max_instances_per_frame])
        dropped = by_size[config.max_instances_per_frame :]
        stats.instances_capped = int(dropped.size)
        stats.points_capped = int((ends[dropped] - starts[dropped]).sum())
        starts, ends = starts[kept], ends[kept]
    sensor = T[:3, 3].copy()
    out: list[Observation] = []
    for s, e in zip(starts, ends, strict=True):
        idx = sel[s:e]
        xyz = np.stack([cloud["x"][idx], cloud["y"][idx], cloud["z"][idx]], 1)
        if config.cluster_voxel_m > 0 and idx.size > config.cluster_downsample_above_points:
            keep, n_dbscan = largest_cluster_mask_voxels(
                xyz, config.dbscan_eps_m, config.dbscan_min_points, config.cluster_voxel_m
            )
            stats.instances_downsampled += 1
            stats.points_downsampled += int(idx.size)
        else:
            keep, n_dbscan = largest_cluster_mask(xyz, config.dbscan_eps_m, config.dbscan_min_points), int(idx.size)
        stats.dbscan_points += n_dbscan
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
    return out, stats
