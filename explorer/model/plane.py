"""Plane fitting: RANSAC hypothesis, least-squares refit on the inliers (paper III-D).

Two RANSAC back ends give the hypothesis:
- "open3d": `PointCloud.segment_plane`. Its iterations run in parallel threads, so even with
  `open3d.utility.random.seed` the chosen sample can differ between runs (measured: the same
  cloud gave 1502 and 1512 inliers on repeated calls). The refit below iterates to a fixed
  point, which removes almost all of that jitter but cannot promise bit-identical output.
- "numpy": a vectorised RANSAC drawing its samples from `numpy.random.default_rng(seed)`;
  bit-for-bit reproducible, for runs that must resume to the identical result.

Refit: the plane through the inlier centroid with the normal of the smallest singular value
of the centred inliers (total least squares), then the inliers are re-selected at the same
distance and refitted until the set stops changing (at most `refine_iterations`).

Bounded cost: RANSAC scores every hypothesis against every point, so on a deposit of a whole
drift wall (an over-labelling segmenter) it costs iterations x points. With `max_points` the
hypothesis comes from a seeded uniform subsample of at most that many points, and the refit
and the final inliers use all of them: a plane holding a fraction f of the points holds about f
of the subsample too, so the hypothesis is as good, and the refit makes it exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class PlaneFitError(ValueError):
    """Too few or degenerate points for a plane."""


@dataclass(frozen=True)
class Plane:
    """n . x + d = 0 with |n| = 1. normal: (3,) float64; d: metres; inliers: (K,) int64
    indices into the fitted points; centroid: (3,) mean of the inliers."""

    normal: np.ndarray
    d: float
    inliers: np.ndarray
    centroid: np.ndarray

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of points (N, 3) to the plane, metres."""
        return np.asarray(points, dtype=np.float64) @ self.normal + self.d


def refit_svd(points: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Total-least-squares plane of (N >= 3, 3) points -> (unit normal (3,), d, centroid (3,))."""
    p = np.asarray(points, dtype=np.float64)
    if p.shape[0] < 3:
        raise PlaneFitError(f"a plane needs at least 3 points, got {p.shape[0]}")
    centroid = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - centroid, full_matrices=False)
    if s.size < 3 or s[1] <= 1e-12 * max(s[0], 1e-300):
        raise PlaneFitError("points are collinear or coincident: no unique plane")
    n = vt[2]
    return n, float(-n @ centroid), centroid


def _ransac_open3d(points: np.ndarray, delta: float, iterations: int, seed: int) -> np.ndarray:
    import open3d as o3d

    o3d.utility.random.seed(seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, inliers = pcd.segment_plane(distance_threshold=delta, ransac_n=3, num_iterations=iterations)
    return np.asarray(inliers, dtype=np.int64)


def _ransac_numpy(points: np.ndarray, delta: float, iterations: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = points.shape[0]
    samples = np.sort(rng.integers(0, n, size=(iterations, 3)), axis=1)
    a, b, c = points[samples[:, 0]], points[samples[:, 1]], points[samples[:, 2]]
    normals = np.cross(b - a, c - a)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-12
    normals, a = normals[ok] / norm[ok, None], a[ok]
    if normals.shape[0] == 0:
        raise PlaneFitError("every RANSAC sample was degenerate (collinear points)")
    ds = -np.einsum("ij,ij->i", normals, a)
    best_count, best = -1, 0
    # Batches bound the (hypotheses x points) distance matrix to about 4 M entries.
    batch = max(1, 4_000_000 // n)
    for s in range(0, normals.shape[0], batch):
        dist = np.abs(points @ normals[s : s + batch].T + ds[s : s + batch])
        counts = (dist <= delta).sum(axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count, best = int(counts[k]), s + k
    return np.flatnonzero(np.abs(points @ normals[best] + ds[best]) <= delta)


def fit_plane(
    points: np.ndarray,
    delta: float,
    iterations: int = 1000,
    backend: str = "open3d",
    seed: int = 0,
    refine_iterations: int = 10,
    max_points: int = 0,
) -> Plane:
    """RANSAC plane with distance threshold delta (metres) + iterated total-least-squares refit.

    points: (N >= 3, 3). max_points > 0: RANSAC runs on a seeded subsample of at most that
    many points (the refit on all). Returns the refitted Plane; its inliers are the points
    within delta of the refitted plane. The normal's sign is arbitrary here (see `orient_normal`).
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise PlaneFitError(f"points must be (N, 3), got {p.shape}")
    if p.shape[0] < 3:
        raise PlaneFitError(f"a plane needs at least 3 points, got {p.shape[0]}")
    sample = p
    if 3 <= max_points < p.shape[0]:
        pick = np.sort(np.random.default_rng([seed, 11]).choice(p.shape[0], size=max_points, replace=False))
        sample = p[pick]
    if backend == "open3d":
        inliers = _ransac_open3d(sample, delta, iterations, seed)
    elif backend == "numpy":
        inliers = _ransac_numpy(sample, delta, iterations, seed)
    else:
        raise PlaneFitError(f"unknown RANSAC backend {backend!r}; use 'open3d' or 'numpy'")
    if sample is not p:
        inliers = pick[inliers]
    if inliers.size < 3:
        raise PlaneFitError(f"RANSAC found only {inliers.size} inliers at delta {delta} m")
    n, d, centroid = refit_svd(p[inliers])
    for _ in range(refine_iterations):
        new = np.flatnonzero(np.abs(p @ n + d) <= delta)
        if new.size < 3 or np.array_equal(new, inliers):
            break
        inliers = new
        n, d, centroid = refit_svd(p[inliers])
    final = np.flatnonzero(np.abs(p @ n + d) <= delta)
    if final.size >= 3:
        inliers = final
    # Canonical sign so that both back ends (and reruns) agree before orientation.
    k = int(np.argmax(np.abs(n)))
    if n[k] < 0:
        n, d = -n, -d
    return Plane(normal=n, d=d, inliers=inliers, centroid=centroid)


def orient_normal(normal: np.ndarray, d: float, viewpoint: np.ndarray) -> tuple[np.ndarray, float]:
    """Flip (normal, d) so that the viewpoint (3,) lies on the positive side: the normal points
    into the free space the surface was seen from."""
    n = np.asarray(normal, dtype=np.float64)
    if float(n @ np.asarray(viewpoint, dtype=np.float64) + d) < 0:
        return -n, -d
    return n, d
