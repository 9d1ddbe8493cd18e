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
so single-pass missions are untouched. On a revisit, once per `every_m` of path (the interval
doubling, up to `every_max_m`, while each registration finds the correction still holding),
`register_scan` runs point-to-plane ICP (Open3D) of the scan against the map around it, coarse
to fine, from the corrected odometry pose; an accepted result (enough of the scan on the map,
small residual, a correction of bounded size) updates the map-from-odometry correction, which
every later scan's pose then carries (the correction is what the drift was, so it holds until
drift grows again).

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
    of those pairs, whether it passed the acceptance tests (`reason` says which failed) and the
    smallest eigenvalue of its `translation_constraint` (how well its weakest direction is pinned),
    and the correction ICP proposed (after the pinning), accepted or not: moved_m (m), turned_deg."""

    T_world_lidar: np.ndarray
    fitness: float
    rmse_m: float
    accepted: bool
    reason: str = ""
    constraint: float = 0.0
    moved_m: float = 0.0
    turned_deg: float = 0.0


class RevisitDetector:
    """Where the sensor has been: (K, 3) world positions, one per `sample_every_m` of path, with
    the path length (m) at each; `is_revisit(position)` after `advance(position)` each scan, and
    `registration_due()` on a revisit, at most once per `interval_m` of path: `every_m` at first,
    doubled (up to `every_max_m`) by each `registered` step that says the correction holds, back
    to `every_m` after any other outcome or `left_revisit()`.

    The samples are indexed by a hash grid of `revisit_radius_m` cells, so a query reads the 27
    cells around the sensor: its cost does not grow with the path (a scan over every sample cost
    0.6 ms per scan after 1.35 km)."""

    def __init__(self, config: RelocaliseConfig):
        self.config = config
        self.path_m = 0.0
        self.registered_at_m = -np.inf  # path length at the last registration attempt
        self.interval_m = config.every_m  # path between registrations now
        self._last: np.ndarray | None = None
        self._xyz = np.empty((0, 3), np.float64)  # capacity grows by doubling; rows < _n are used
        self._path = np.empty(0, np.float64)
        self._n = 0
        self._cells: dict[tuple[int, int, int], list[int]] = {}

    def _cell(self, position: np.ndarray) -> tuple[int, int, int]:
        i, j, k = np.floor(position / self.config.revisit_radius_m).astype(np.int64)
        return int(i), int(j), int(k)

    def _append(self, position: np.ndarray, path_m: float) -> None:
        if self._n == len(self._path):
            capacity = max(64, 2 * self._n)
            self._xyz = np.resize(self._xyz, (capacity, 3))
            self._path = np.resize(self._path, capacity)
        self._xyz[self._n], self._path[self._n] = position, path_m
        self._cells.setdefault(self._cell(position), []).append(self._n)
        self._n += 1

    def advance(self, position: np.ndarray, odometry_position: np.ndarray | None = None) -> None:
        """The sensor's (3,) world position at this scan (remembered) and its (3,) position in
        the odometry frame, on which the path is measured (default: `position`): a correction
        that changes moves the corrected position by a jump, not by driving."""
        p = np.asarray(position, np.float64)
        o = p if odometry_position is None else np.asarray(odometry_position, np.float64)
        if self._last is not None:
            self.path_m += float(np.linalg.norm(o - self._last))
        self._last = o
        if self._n == 0 or self.path_m - self._path[self._n - 1] >= self.config.sample_every_m:
            self._append(p, self.path_m)

    def mark(self) -> tuple[float, float, np.ndarray | None, int]:
        """What `rewind` needs to undo the `advance` and `registration_due` calls after it."""
        return (self.path_m, self.registered_at_m, self._last, self._n, self.interval_m)

    def rewind(self, mark: tuple[float, float, np.ndarray | None, int, float]) -> None:
        self.path_m, self.registered_at_m, self._last, n, self.interval_m = mark
        for index in range(self._n - 1, n - 1, -1):  # newest first: each is the last of its cell
            key = self._cell(self._xyz[index])
            self._cells[key].pop()
            if not self._cells[key]:
                del self._cells[key]
        self._n = min(self._n, n)

    def is_revisit(self, position: np.ndarray) -> bool:
        """True when the sensor was within revisit_radius_m of here revisit_min_path_m of path ago."""
        p = np.asarray(position, np.float64)
        i, j, k = self._cell(p)
        near = [
            index
            for di in (-1, 0, 1)
            for dj in (-1, 0, 1)
            for dk in (-1, 0, 1)
            for index in self._cells.get((i + di, j + dj, k + dk), ())
        ]
        if not near:
            return False
        near = np.asarray(near)
        old = near[self._path[near] <= self.path_m - self.config.revisit_min_path_m]
        return bool(old.size) and bool(np.linalg.norm(self._xyz[old] - p, axis=1).min() <= self.config.revisit_radius_m)

    def registration_due(self) -> bool:
        """On a revisit scan: True (and noted) when `interval_m` of path lies since the last
        attempt, so the first revisit scan registers at once whatever the scan rate."""
        if self.path_m - self.registered_at_m < self.interval_m:
            return False
        self.registered_at_m = self.path_m
        return True

    def registered(self, got: Registration) -> None:
        """The outcome of the registration `registration_due` asked for. An accepted step within
        `steady_step_m` and `steady_step_deg` is the drift of the last interval: the correction
        holds, and the next interval doubles (to at most `every_max_m`), its drift expected
        within twice the step; anything else (a larger step, a refusal) starts again at `every_m`."""
        cfg = self.config
        steady = got.accepted and got.moved_m <= cfg.steady_step_m and got.turned_deg <= cfg.steady_step_deg
        self.interval_m = max(cfg.every_m, min(2.0 * self.interval_m, cfg.every_max_m)) if steady else cfg.every_m

    def left_revisit(self) -> None:
        """A scan that is no revisit: the next revisit starts at `every_m` again."""
        self.interval_m = self.config.every_m

    def to_arrays(self) -> dict[str, np.ndarray]:
        last = np.full(3, np.nan) if self._last is None else self._last
        return {
            "samples": self._xyz[: self._n].copy(),
            "sample_path": self._path[: self._n].copy(),
            "state": np.r_[self.path_m, last, self.registered_at_m, self.interval_m],
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], config: RelocaliseConfig) -> RevisitDetector:
        out = cls(config)
        state = np.asarray(arrays["state"], np.float64)
        out.path_m = float(state[0])
        out._last = None if np.isnan(state[1]) else state[1:4].copy()
        if state.size > 4:  # checkpoints before registered_at_m: the next revisit scan registers
            out.registered_at_m = float(state[4])
        if state.size > 5:  # checkpoints before interval_m: every_m
            out.interval_m = float(state[5])
        for position, path_m in zip(
            np.asarray(arrays["samples"], np.float64).reshape(-1, 3),
            np.asarray(arrays["sample_path"], np.float64),
            strict=True,
        ):
            out._append(position, float(path_m))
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
    distance in `max_correspondence_m` (coarse to fine), each from the last result.

    ICP's translation is kept only along the directions its pairs pin down: eigenvectors of
    mean(n n^T) over the pairs' map normals whose eigenvalue is >= `min_constraint`; along a
    weaker one (the axis of a straight drift, whose walls are nearly parallel to it) the guess
    stays, because there ICP slides to wherever the last iteration left it (0.1-0.9 m along the
    drift on the simulated revisits, with every pair on the map). Refused when fewer than two
    directions are pinned (a flat wall), or fitness < min_fitness, RMSE > max_rmse_m, or a
    correction beyond max_correction_m / max_correction_deg."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T_guess = np.asarray(T_guess, np.float64)
    converged = reg.ICPConvergenceCriteria(
        relative_fitness=config.relative_convergence,
        relative_rmse=config.relative_convergence,
        max_iteration=config.max_iterations,
    )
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
            converged,
        )
        T = np.asarray(result.transformation, np.float64)
    assert result is not None
    step = np.linalg.inv(T_guess) @ T  # the rotation of the step; its translation is pinned below
    turned_deg = float(np.degrees(np.arccos(np.clip((np.trace(step[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
    fitness, rmse = float(result.fitness), float(result.inlier_rmse)
    pinned, axes = translation_constraint(
        np.asarray(source.points) @ T[:3, :3].T + T[:3, 3],
        np.asarray(target.points),
        np.asarray(target.normals),
        config.max_correspondence_m[-1],
    )
    trusted = axes[:, pinned >= config.min_constraint]  # (3, k) unit directions ICP may move along
    T = T.copy()
    T[:3, 3] = T_guess[:3, 3] + trusted @ (trusted.T @ (T[:3, 3] - T_guess[:3, 3]))
    moved_m = float(np.linalg.norm(T[:3, 3] - T_guess[:3, 3]))
    reason = ""
    if trusted.shape[1] < 2:
        reason = f"degenerate: {trusted.shape[1]} direction(s) of translation pinned (eigenvalues {np.round(pinned, 4).tolist()})"
    elif fitness < config.min_fitness:
        reason = f"fitness {fitness:.2f} < {config.min_fitness}"
    elif rmse > config.max_rmse_m:
        reason = f"rmse {rmse:.3f} m > {config.max_rmse_m}"
    elif moved_m > config.max_correction_m or turned_deg > config.max_correction_deg:
        reason = f"correction {moved_m:.2f} m / {turned_deg:.2f} deg beyond the bound"
    return Registration(
        T if not reason else T_guess, fitness, rmse, not reason, reason, float(pinned[0]), moved_m, turned_deg
    )


def translation_constraint(
    source_world: np.ndarray, target: np.ndarray, normals: np.ndarray, distance: float
) -> tuple[np.ndarray, np.ndarray]:
    """How well point-to-plane pairs pin the translation down, direction by direction: the
    eigenvalues (3,) ascending and unit eigenvectors (3, 3) (columns) of mean(n n^T) over the
    source points (N, 3) paired with a target point (M, 3) within `distance` (n: that target
    point's unit normal, (M, 3)). Eigenvalues sum to 1: 1/3 each for normals spread evenly over
    all directions, 0 along a direction no normal has a component in (any shift along a flat
    wall, a shift along the axis of a smooth straight drift)."""
    from scipy.spatial import cKDTree

    d, i = cKDTree(target).query(source_world, distance_upper_bound=distance)
    n = normals[i[np.isfinite(d)]]
    if len(n) < 3:
        return np.zeros(3), np.eye(3)
    return np.linalg.eigh(n.T @ n / len(n))
