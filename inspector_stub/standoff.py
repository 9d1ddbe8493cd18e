"""Stand-off and coverage poses for the Inspector (paper section III-D, last paragraph).

For a polygon with centroid c and unit normal n (pointing into free space), the nominal pose is
v = c + eta * n looking along -n. Coverage viewpoints tile the rectangle at the payload
footprint's spacing, each stood off by eta along n, in boustrophedon order. Targets are visited by
area priority (rank 0 first) and, within an area, along a short tour (nearest neighbour from the
previous stop, improved by 2-opt).

Orientation convention (ROS body frame): the pose's x axis is the viewing direction, z is as
close to world up (+z) as the view allows, y = z cross x. Quaternions are (x, y, z, w). All
positions in metres, world frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


def look_rotation(heading: np.ndarray) -> np.ndarray:
    """Unit heading (3,) -> rotation matrix (3, 3) whose x column is the heading, z near world up."""
    x = np.asarray(heading, dtype=np.float64)
    x = x / np.linalg.norm(x)
    up = np.array([0.0, 0.0, 1.0])
    if abs(x @ up) > 0.99:  # looking straight up or down (a roof or floor deposit)
        up = np.array([1.0, 0.0, 0.0])
    y = np.cross(up, x)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=1)


def look_quaternion(heading: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternion of `look_rotation(heading)`, w >= 0."""
    q = Rotation.from_matrix(look_rotation(heading)).as_quat()
    return q if q[3] >= 0 else -q


def nominal_pose(centroid: np.ndarray, normal: np.ndarray, eta_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """v = centroid + eta * n, heading = -n. Returns position (3,), quaternion xyzw (4,), heading (3,)."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    heading = -n
    return np.asarray(centroid, dtype=np.float64) + eta_m * n, look_quaternion(heading), heading


def coverage_positions(corners: np.ndarray, normal: np.ndarray, eta_m: float, footprint_m: float) -> np.ndarray:
    """Viewpoint positions (M, 3) over the rectangle `corners` (4, 3), ordered corner 0 -> 1 -> ...

    The rectangle is cut into ceil(side / footprint) cells along each side; one viewpoint stands
    off each cell centre by eta along n. Rows are swept back and forth (boustrophedon)."""
    if footprint_m <= 0:
        raise ValueError(f"footprint must be positive, got {footprint_m}")
    p = np.asarray(corners, dtype=np.float64)
    a, b = p[1] - p[0], p[3] - p[0]
    n_a = max(1, int(np.ceil(np.linalg.norm(a) / footprint_m - 1e-9)))
    n_b = max(1, int(np.ceil(np.linalg.norm(b) / footprint_m - 1e-9)))
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    out = []
    for j in range(n_b):
        columns = range(n_a) if j % 2 == 0 else range(n_a - 1, -1, -1)
        for i in columns:
            out.append(p[0] + (i + 0.5) / n_a * a + (j + 0.5) / n_b * b + eta_m * n)
    return np.array(out)


def tour_order(points: np.ndarray, start: np.ndarray | None = None) -> list[int]:
    """A short open tour through `points` (K, 3) from `start` (or from the first point):
    nearest neighbour, then 2-opt until no swap shortens it. Returns indices."""
    k = len(points)
    if k <= 1:
        return list(range(k))
    pts = np.asarray(points, dtype=np.float64)
    origin = pts[0] if start is None else np.asarray(start, dtype=np.float64)
    remaining = set(range(k))
    order: list[int] = []
    here = origin
    while remaining:
        nearest = min(remaining, key=lambda i: (float(np.linalg.norm(pts[i] - here)), i))
        order.append(nearest)
        remaining.remove(nearest)
        here = pts[nearest]

    def stop(i: int) -> np.ndarray:
        return origin if i < 0 else pts[order[i]]

    improved = True
    while improved:
        improved = False
        for i in range(0, k - 1):
            for j in range(i + 1, k):
                # Reverse order[i..j]: replaces edges (i-1, i) and (j, j+1) by (i-1, j) and (i, j+1).
                before = np.linalg.norm(stop(i - 1) - stop(i)) + (
                    np.linalg.norm(stop(j) - stop(j + 1)) if j + 1 < k else 0.0
                )
                after = np.linalg.norm(stop(i - 1) - stop(j)) + (
                    np.linalg.norm(stop(i) - stop(j + 1)) if j + 1 < k else 0.0
                )
                if after < before - 1e-9:
                    order[i : j + 1] = order[i : j + 1][::-1]
                    improved = True
    return order


@dataclass(frozen=True)
class PlannedTarget:
    """One polygon's plan. index: position of the polygon in the input list."""

    index: int
    order: int
    position: np.ndarray  # (3,)
    orientation_xyzw: np.ndarray  # (4,)
    heading: np.ndarray  # (3,)
    viewpoints: np.ndarray  # (M, 3)


def plan_targets(
    centroids: np.ndarray,
    normals: np.ndarray,
    corners: np.ndarray,
    area_ranks: np.ndarray,
    eta_m: float,
    footprint_m: float,
    start: np.ndarray | None = None,
) -> list[PlannedTarget]:
    """Plan every polygon. centroids/normals (K, 3), corners (K, 4, 3), area_ranks (K,) int
    (priority rank of each polygon's area, 0 first; -1 = unassigned, visited last).
    Returns the targets in visit order."""
    centroids = np.asarray(centroids, dtype=np.float64).reshape(-1, 3)
    k = len(centroids)
    ranks = np.asarray(area_ranks, dtype=np.int64).reshape(k)
    ranks = np.where(ranks < 0, np.iinfo(np.int64).max, ranks)
    poses = [nominal_pose(centroids[i], normals[i], eta_m) for i in range(k)]
    here = None if start is None else np.asarray(start, dtype=np.float64)
    visit: list[int] = []
    for rank in sorted(set(ranks.tolist())):
        members = np.flatnonzero(ranks == rank)
        stops = np.array([poses[i][0] for i in members])
        for local in tour_order(stops, here):
            visit.append(int(members[local]))
        here = poses[visit[-1]][0]
    return [
        PlannedTarget(
            index=i,
            order=order,
            position=poses[i][0],
            orientation_xyzw=poses[i][1],
            heading=poses[i][2],
            viewpoints=coverage_positions(corners[i], normals[i], eta_m, footprint_m),
        )
        for order, i in enumerate(visit)
    ]
