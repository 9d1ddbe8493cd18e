"""The orientation of thin deposits from the surface they lie on.

A vein is a strip a few centimetres wide. Any plane containing the strip's axis fits its points
about equally well, so RANSAC on the strip alone picks a rotation about that axis almost at
random (on the GM-KUM mesh's curved walls: 16-33 degrees from the wall, and sequential RANSAC
then cut one vein into several polygons). The wall around the strip is seen by the same LiDAR
and sits in the accumulated map; its local normal is well conditioned and is the direction an
Inspector must face. So a strip-like deposit (and a small patch too curved for one RANSAC
plane) takes the normal of the map surface under it.

Pure numpy / scipy: the caller passes the map points near the deposit.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def elongation(points: np.ndarray, weights: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """sqrt(lambda2 / lambda1) of the point covariance and the principal axis (3,) unit.

    points: (N >= 2, 3) metres. About width / length for a strip (a uniform strip of
    length L and width W gives W / L), about 1 for a round patch, 0 for collinear points."""
    p = np.asarray(points, dtype=np.float64)
    w = np.ones(p.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    mean = np.average(p, axis=0, weights=w)
    rel = p - mean
    cov = (w[:, None] * rel).T @ rel / w.sum()
    lam, vec = np.linalg.eigh(cov)
    return float(np.sqrt(max(lam[1], 0.0) / max(lam[2], 1e-300))), vec[:, 2]


def flatness(points: np.ndarray, weights: np.ndarray | None = None) -> float:
    """sqrt(lambda3 / lambda2) of the point covariance: a deposit's thickness off its best plane
    against its breadth. About 0 for a flat patch, 0.1-0.25 for a patch on a gently curved
    wall (GM-KUM), 0.7 for a deposit folded 90 degrees over a corner (two equal faces); a
    two-face fold of dihedral turn theta gives about 0.26 at 30 degrees, 0.37 at 45, 0.51 at 60.
    points: (N >= 3, 3) metres."""
    p = np.asarray(points, dtype=np.float64)
    w = np.ones(p.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    rel = p - np.average(p, axis=0, weights=w)
    lam = np.linalg.eigvalsh((w[:, None] * rel).T @ rel / w.sum())
    return float(np.sqrt(max(lam[0], 0.0) / max(lam[1], 1e-300)))


def _local_normals_mean(
    q: np.ndarray, s: np.ndarray, lists: list, viewpoint: np.ndarray, min_neighbours: int
) -> np.ndarray | None:
    """Mean of the TLS normals of each query point's own neighbourhood, each towards the viewpoint."""
    counts = np.array([len(x) for x in lists], dtype=np.int64)
    ok = counts >= min_neighbours
    if not ok.any():
        return None
    idx = np.concatenate([np.asarray(lists[i], dtype=np.int64) for i in np.flatnonzero(ok)])
    starts = np.concatenate([[0], np.cumsum(counts[ok])[:-1]])
    # Relative to each query point: world coordinates of ~100 m would cost the one-pass
    # covariance below its precision.
    pts = s[idx] - np.repeat(q[ok], counts[ok], axis=0)
    n = counts[ok][:, None].astype(np.float64)
    mean = np.add.reduceat(pts, starts, axis=0) / n
    outer = np.add.reduceat(pts[:, :, None] * pts[:, None, :], starts, axis=0) / n[:, :, None]
    _, vec = np.linalg.eigh(outer - mean[:, :, None] * mean[:, None, :])
    normals = vec[:, :, 0]
    normals[np.einsum("ij,ij->i", normals, viewpoint - q[ok]) < 0] *= -1
    total = normals.sum(axis=0)
    norm = np.linalg.norm(total)
    return None if norm < 1e-6 * normals.shape[0] else total / norm


def surface_normal(
    query: np.ndarray,
    surface: np.ndarray,
    radius: float,
    viewpoint: np.ndarray,
    min_neighbours: int = 10,
    max_queries: int = 512,
    max_flatness: float = 0.5,
) -> np.ndarray | None:
    """Normal of the surface under a deposit, towards the viewpoint.

    query: (N, 3) points of the deposit, world metres; surface: (M, 3) map points near it
    (they may include the deposit's own points); radius: metres; viewpoint: (3,) the
    free-space side. The surface points within radius of any query point (at most
    `max_queries` evenly strided ones) - the deposit's footprint widened by radius - get one
    total-least-squares plane, and its normal (3,) unit is returned. Where that footprint is
    itself too curved for one plane to be determined (singular values s3 / s2 > max_flatness: a
    long vein along a tight bend), the mean of the local planes' normals (each query point's
    neighbours within radius) is returned instead. None with fewer than `min_neighbours`
    points or collinear ones.

    One plane over the whole widened footprint first, rather than always a mean of small local
    fits: the map is voxel centres (5 cm grid), and a fit over a few decimetres of it tilts
    towards the grid's stair steps (measured on GM-KUM: median normal error 4.7 degrees as a
    mean of 0.5 m local fits, 3.6 as one fit at 0.3 m; 6.3 as a mean of 0.3 m local fits).
    """
    q = np.asarray(query, dtype=np.float64)
    s = np.asarray(surface, dtype=np.float64)
    v = np.asarray(viewpoint, dtype=np.float64)
    if q.shape[0] == 0 or s.shape[0] < min_neighbours:
        return None
    q = q[:: max(1, int(np.ceil(q.shape[0] / max_queries)))]
    lists = cKDTree(s).query_ball_point(q, radius)
    idx = np.unique(np.concatenate([np.asarray(x, dtype=np.int64) for x in lists]))
    if idx.size < min_neighbours:
        return None
    pts = s[idx]
    centroid = pts.mean(axis=0)
    _, sv, vt = np.linalg.svd(pts - centroid, full_matrices=False)
    if sv[1] <= 1e-9 * max(sv[0], 1e-300):
        return None
    if sv[2] > max_flatness * sv[1]:
        return _local_normals_mean(q, s, lists, v, min_neighbours)
    n = vt[2]
    return n if n @ (v - centroid) >= 0 else -n
