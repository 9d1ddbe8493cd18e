"""Re-localisation on revisits: the scan registered to the map it comes back to (issue 14, part 1).

Odometry drifts (wheel or LiDAR odometry alike): the pose error grows with the path driven. Within
one pass the views of a deposit are a few metres of path apart and their drift is centimetres,
well inside Track's association gap; but a route that comes back through a drift it mapped a
hundred metres of path ago sees every deposit again about a metre away from its box, and Track
makes a second box of each (docs/geometry.md, "Odometry drift"). No association tolerance fixes
that: a metre is the distance between neighbouring deposits. What does is putting the scan back
where the map says it is.

`RevisitDetector` remembers where the sensor has been (one sample per `sample_every_m` of path,
with the path length then) and says a scan is a revisit when a sample at least
`revisit_min_path_m` of path older lies within `revisit_radius_m` of the sensor: in a single
pass that never happens (the LiDAR maps ahead of the robot, but the robot has not *been* there),
so single-pass missions are untouched. On a revisit `register_scan` runs point-to-plane ICP
(Open3D) of the scan against the map around it, coarse to fine, from the corrected odometry
pose; an accepted result (enough of the scan on the map, small residual, a correction of bounded
size) updates the map-from-odometry correction, which every later scan's pose then carries (the
correction is what the drift was, so it holds until drift grows again).

Pure: numpy arrays and Open3D in memory, no files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from explorer.config import RelocaliseConfig


@dataclass
class Registration:
    """What one ICP of a scan against the map gave: T_world_lidar (4, 4) float64, the fraction
    of the (downsampled) scan within the last correspondence distance of the map, the RMSE (m)
    of those pairs, whether it passed the acceptance tests (`reason` says which failed) and its
    `translation_constraint`."""

    T_world_lidar: np.ndarray
    fitness: float
    rmse_m: float
    accepted: bool
    reason: str = ""
    constraint: float = 0.0


class RevisitDetector:
    """Where the sensor has been: (K, 3) positions, one per `sample_every_m` of path, with the
    path length (m) at each; `is_revisit(position)` after `advance(position)` each scan."""

    def __init__(self, config: RelocaliseConfig):
        self.config = config
        self.path_m = 0.0
        self._last: np.ndarray | None = None
        self._samples: list[np.ndarray] = []
        self._sample_path: list[float] = []

    def advance(self, position: np.ndarray) -> None:
        """The sensor's (3,) world position at this scan: adds the path since the last one."""
        p = np.asarray(position, np.float64)
        if self._last is not None:
            self.path_m += float(np.linalg.norm(p - self._last))
        self._last = p
        if not self._sample_path or self.path_m - self._sample_path[-1] >= self.config.sample_every_m:
            self._samples.append(p)
            self._sample_path.append(self.path_m)

    def mark(self) -> tuple[float, np.ndarray | None, int]:
        """What `rewind` needs to undo the `advance` calls after it."""
        return (self.path_m, self._last, len(self._samples))

    def rewind(self, mark: tuple[float, np.ndarray | None, int]) -> None:
        self.path_m, self._last, n = mark
        del self._samples[n:], self._sample_path[n:]

    def is_revisit(self, position: np.ndarray) -> bool:
        """True when the sensor was within revisit_radius_m of here revisit_min_path_m of path ago."""
        if not self._samples:
            return False
        old = np.asarray(self._sample_path) <= self.path_m - self.config.revisit_min_path_m
        if not old.any():
            return False
        d = np.linalg.norm(np.asarray(self._samples)[old] - np.asarray(position, np.float64), axis=1)
        return bool(d.min() <= self.config.revisit_radius_m)

    def to_arrays(self) -> dict[str, np.ndarray]:
        samples = np.asarray(self._samples, np.float64).reshape(-1, 3)
        last = np.full(3, np.nan) if self._last is None else self._last
        return {
            "samples": samples,
            "sample_path": np.asarray(self._sample_path, np.float64),
            "state": np.r_[self.path_m, last],
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], config: RelocaliseConfig) -> RevisitDetector:
        out = cls(config)
        state = np.asarray(arrays["state"], np.float64)
        out.path_m = float(state[0])
        out._last = None if np.isnan(state[1]) else state[1:4].copy()
        out._samples = [row.copy() for row in np.asarray(arrays["samples"], np.float64).reshape(-1, 3)]
        out._sample_path = [float(v) for v in np.asarray(arrays["sample_path"], np.float64)]
        return out


def _cloud(points: np.ndarray, voxel_m: float):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    return pcd.voxel_down_sample(voxel_m) if voxel_m > 0 else pcd


def register_scan(
    scan_lidar: np.ndarray, T_guess: np.ndarray, map_world: np.ndarray, config: RelocaliseConfig
) -> Registration:
    """Point-to-plane ICP of a scan against the map around it.

    scan_lidar: (N, 3) float32 points, lidar frame, metres; T_guess: (4, 4) float64 world-from-
    lidar pose to start from; map_world: (M, 3) map points, world frame. Both are downsampled to
    `voxel_m`; the map's normals from `normal_radius_m` neighbourhoods. ICP runs once per
    distance in `max_correspondence_m` (coarse to fine), each from the last result. Accepted when
    the pairs pin every direction of translation (`translation_constraint` >= min_constraint: a
    flat wall or a smooth drift lets ICP slide), fitness >= min_fitness, RMSE <= max_rmse_m and
    the pose moved by at most max_correction_m / max_correction_deg from the guess."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T_guess = np.asarray(T_guess, np.float64)
    source = _cloud(scan_lidar, config.voxel_m)
    target = _cloud(map_world, config.voxel_m)
    if len(source.points) < config.min_points or len(target.points) < config.min_points:
        return Registration(T_guess, 0.0, float("inf"), False, "too few points")
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius_m, max_nn=30))
    T = T_guess
    result = None
    for distance in config.max_correspondence_m:
        result = reg.registration_icp(
            source,
            target,
            distance,
            T,
            reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(max_iteration=config.max_iterations),
        )
        T = np.asarray(result.transformation, np.float64)
    assert result is not None
    step = np.linalg.inv(T_guess) @ T
    moved_m = float(np.linalg.norm(T[:3, 3] - T_guess[:3, 3]))
    turned_deg = float(np.degrees(np.arccos(np.clip((np.trace(step[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
    fitness, rmse = float(result.fitness), float(result.inlier_rmse)
    constraint = translation_constraint(
        np.asarray(source.points) @ T[:3, :3].T + T[:3, 3],
        np.asarray(target.points),
        np.asarray(target.normals),
        config.max_correspondence_m[-1],
    )
    reason = ""
    if constraint < config.min_constraint:
        reason = f"degenerate: weakest translation constraint {constraint:.4f} < {config.min_constraint}"
    elif fitness < config.min_fitness:
        reason = f"fitness {fitness:.2f} < {config.min_fitness}"
    elif rmse > config.max_rmse_m:
        reason = f"rmse {rmse:.3f} m > {config.max_rmse_m}"
    elif moved_m > config.max_correction_m or turned_deg > config.max_correction_deg:
        reason = f"correction {moved_m:.2f} m / {turned_deg:.2f} deg beyond the bound"
    return Registration(T if not reason else T_guess, fitness, rmse, not reason, reason, constraint)


def translation_constraint(source_world: np.ndarray, target: np.ndarray, normals: np.ndarray, distance: float) -> float:
    """How well point-to-plane pairs pin the translation down in its weakest direction: the
    smallest eigenvalue of mean(n n^T) over the source points (N, 3) paired with a target point
    (M, 3) within `distance` (n: that target point's unit normal, (M, 3)). 1/3 for normals spread
    evenly over all directions, 0 along a direction no normal has a component in: a flat wall
    (any shift along it), a smooth straight drift (a shift along its axis)."""
    from scipy.spatial import cKDTree

    d, i = cKDTree(target).query(source_world, distance_upper_bound=distance)
    n = normals[i[np.isfinite(d)]]
    if len(n) < 3:
        return 0.0
    return float(np.linalg.eigvalsh(n.T @ n / len(n))[0])
