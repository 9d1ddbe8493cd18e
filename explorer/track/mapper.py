"""The persistent deposit map: labelled boxes, association, transitive merges (paper III-C iii).

Rules chosen here:
- Overlap is the intersection over the minimum volume (IoMV) of two axis-aligned boxes; a
  box side shorter than `min_box_extent_m` is padded (about its centre) to that length first,
  because a wall patch is nearly flat and its true volume tends to zero.
- An observation is merged into every same-class box with IoMV > rho; if several match they
  all become one box (the observation bridges them). The grown box is then tested again
  against its neighbours until nothing more overlaps: merging is transitive. The surviving id
  is the smallest (oldest) one; absorbed ids stay resolvable through a union-find
  (`resolve`), so anything that recorded an old id can still find its deposit.
- Proximity: IoMV on axis-aligned boxes depends on the deposit's orientation to the world
  axes: the AABB of a vein at 45 degrees is mostly empty, and two parallel veins a metre apart,
  or deposits on both walls of a diagonal drift, overlap by IoMV. Two boxes that pass the gate
  associate only if their points also come within `association_max_gap_m` of each other (the
  closest pair of points, box voxel centroids or the observation's raw points), which does not
  depend on orientation and costs only the points near the overlap.
- Points are kept per box as voxel centroids (`voxel_m` grid, world aligned) with the number
  of raw points each averages: a merge re-bins both sets and the centroid of a voxel is the
  exact mean of every point that ever fell in it, independent of merge order, while memory is
  bounded by the deposit's surface, not by how often it was seen.
- Bounded cost: a box keeps its centroids sorted by voxel key (the keys are cached, and always
  equal `voxel_keys` of the centroids), so a merge bins only the new points and merges them
  into the sorted set (`merge_voxels`: a binary search per new voxel, an insertion for the new
  ones) instead of re-sorting the whole box. An over-labelling segmenter makes one box of a
  whole drift wall (hundreds of thousands of voxels) that nearly every observation merges into:
  a re-sort of it per observation was most of Track's time.
- Sensor positions: the exact mean is kept (sum and count); at most `max_sensor_positions`
  samples are kept, thinned by dropping every other one when full.
- Spatial index: a uniform hash grid (cell `index_cell_m`) per class maps cells to the boxes
  whose AABB touches them, so associating an observation costs the boxes near it, not the map.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from explorer.config import TrackConfig
from explorer.track.cluster import ClusterStats, Observation, TrackError, observations_with_stats

CHECKPOINT_FORMAT = "persephone.deposit_map"
CHECKPOINT_VERSION = 1
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


def voxel_keys(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N, 3) points, metres -> (N,) int64 packed keys of their world-aligned voxels of side
    voxel_m (21 bits per axis; TrackError beyond the representable +/- 2^20 voxels)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[0] == 0:
        return np.zeros(0, np.int64)
    q = np.floor(pts / voxel_m).astype(np.int64)
    if np.abs(q).max() >= _KEY_OFFSET:
        raise TrackError(
            f"points beyond +/-{_KEY_OFFSET * voxel_m:.0f} m do not fit the voxel key at voxel {voxel_m} m"
        )
    q += _KEY_OFFSET
    return (q[:, 0] << (2 * _KEY_BITS)) | (q[:, 1] << _KEY_BITS) | q[:, 2]


def voxel_merge(
    points: np.ndarray, weights: np.ndarray, confidence: np.ndarray, voxel_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted voxel downsampling.

    points (N, 3) float32 metres, weights (N,) raw-point counts, confidence (N,) -> one point
    per occupied voxel of side voxel_m: the weighted mean position (float32), the summed weight
    (float32) and the weighted mean confidence (float32), ordered by voxel key.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[0] == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32)
    _, inverse = np.unique(voxel_keys(pts, voxel_m), return_inverse=True)
    n = int(inverse.max()) + 1
    w = np.asarray(weights, dtype=np.float64)
    wsum = np.bincount(inverse, weights=w, minlength=n)
    mean = np.stack([np.bincount(inverse, weights=w * pts[:, i], minlength=n) for i in range(3)], 1) / wsum[:, None]
    conf = np.bincount(inverse, weights=w * np.asarray(confidence, dtype=np.float64), minlength=n) / wsum
    return mean.astype(np.float32), wsum.astype(np.float32), conf.astype(np.float32)


def merge_voxels(
    keys: np.ndarray,
    points: np.ndarray,
    weights: np.ndarray,
    confidence: np.ndarray,
    new_points: np.ndarray,
    new_weights: np.ndarray,
    new_confidence: np.ndarray,
    voxel_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A voxel set plus more voxel entries -> the merged voxel set, without re-sorting it.

    keys (N,) int64 strictly increasing, equal to `voxel_keys(points)`; points (N, 3) float32,
    weights (N,), confidence (N,) float32 as `voxel_merge` returns them; new_*: another such set
    (M entries, any order). Returns (keys, points, weights, confidence) of the union: a voxel in
    both gets the weighted mean, in the arithmetic `voxel_merge` uses on the two entries (old
    first), so merging in turn and re-binning the concatenation agree wherever a voxel gets at
    most one entry per merge. Cost: O(M log N) searches plus an O(N + M) insertion. If a merged
    centroid rounds across its voxel's face (float32; the key of its position changes), the
    union is re-binned whole with `voxel_merge`, as every merge was before.
    """
    new_keys = voxel_keys(new_points, voxel_m)
    if new_keys.size and np.any(np.diff(new_keys) <= 0):
        order = np.argsort(new_keys, kind="stable")
        new_keys, new_points, new_weights, new_confidence = (
            new_keys[order],
            new_points[order],
            new_weights[order],
            new_confidence[order],
        )
        if np.any(np.diff(new_keys) == 0):
            return _rebin(
                np.r_[points, new_points], np.r_[weights, new_weights], np.r_[confidence, new_confidence], voxel_m
            )
    pos = np.searchsorted(keys, new_keys)
    hit = pos < keys.size
    hit[hit] = keys[pos[hit]] == new_keys[hit]
    points, weights, confidence = points.copy(), weights.copy(), confidence.copy()
    if hit.any():
        at = pos[hit]
        w_old, w_new = weights[at].astype(np.float64), new_weights[hit].astype(np.float64)
        w_sum = w_old + w_new
        mean = (
            w_old[:, None] * points[at].astype(np.float64) + w_new[:, None] * new_points[hit].astype(np.float64)
        ) / w_sum[:, None]
        points[at] = mean.astype(np.float32)
        confidence[at] = (
            (w_old * confidence[at].astype(np.float64) + w_new * new_confidence[hit].astype(np.float64)) / w_sum
        ).astype(np.float32)
        weights[at] = w_sum.astype(np.float32)
        if not np.array_equal(voxel_keys(points[at], voxel_m), keys[at]):
            return _rebin(
                np.r_[points, new_points[~hit]],
                np.r_[weights, new_weights[~hit]],
                np.r_[confidence, new_confidence[~hit]],
                voxel_m,
            )
    miss = ~hit
    if miss.any():
        # Slots of the inserted entries in the merged arrays; the old ones fill the rest in order.
        dest = pos[miss] + np.arange(int(miss.sum()))
        old = np.ones(keys.size + dest.size, bool)
        old[dest] = False
        keys = _interleave(keys, new_keys[miss], dest, old)
        points = _interleave(points, new_points[miss].astype(np.float32), dest, old)
        weights = _interleave(weights, new_weights[miss].astype(np.float32), dest, old)
        confidence = _interleave(confidence, new_confidence[miss].astype(np.float32), dest, old)
    return keys, points, weights, confidence


def _interleave(old_values: np.ndarray, new_values: np.ndarray, dest: np.ndarray, old_slots: np.ndarray) -> np.ndarray:
    """np.insert by precomputed slots, column by column: on this machine a row-wise copy of an
    (N, 3) float32 array took 6x as long as three column copies."""
    out = np.empty((old_slots.size, *old_values.shape[1:]), old_values.dtype)
    if old_values.ndim == 1:
        out[dest], out[old_slots] = new_values, old_values
        return out
    for k in range(old_values.shape[1]):
        column = out[:, k]
        column[dest], column[old_slots] = new_values[:, k], old_values[:, k]
    return out


def _rebin(points, weights, confidence, voxel_m) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    pts, w, c = voxel_merge(points, weights, confidence, voxel_m)
    return voxel_keys(pts, voxel_m), pts, w, c


def points_within(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """True when some point of a (N, 3) lies within gap (metres, Euclidean) of some point of b
    (M, 3), both in one frame. Only the points of each inside the other's AABB grown by gap
    can be that close, so the KD-tree is built on those alone."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return False
    a = a[_inside(a, b.min(axis=0) - gap, b.max(axis=0) + gap)]
    if a.shape[0] == 0:
        return False
    b = b[_inside(b, a.min(axis=0) - gap, a.max(axis=0) + gap)]
    if b.shape[0] == 0:
        return False
    # Quick yes: two points in one cube of side gap / sqrt(3) are within gap of each other. Views
    # of one surface share such cubes nearly always, and a set intersection of cube keys costs a
    # fraction of the KD-tree query (0.5 vs 4 ms for 2,000 against 5,000 overlapping points).
    cube = gap / np.sqrt(3.0)
    origin = np.minimum(a.min(axis=0), b.min(axis=0))
    ka = _cube_keys(a, origin, cube)
    kb = _cube_keys(b, origin, cube)
    if np.intersect1d(ka, kb, assume_unique=False).size:
        return True
    from scipy.spatial import cKDTree

    small, large = (a, b) if a.shape[0] <= b.shape[0] else (b, a)
    dist, _ = cKDTree(small).query(large, k=1, distance_upper_bound=gap)
    return bool(np.any(dist <= gap))


def _cube_keys(points: np.ndarray, origin: np.ndarray, cube: float) -> np.ndarray:
    """(N,) int64 keys of the cubes of side `cube` (from `origin` (3,)) holding points (N, 3);
    the points lie within a few metres of origin, so 21 bits per axis always suffice."""
    q = np.floor((points - origin) / cube).astype(np.int64)
    return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]


def _inside(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N,) bool: points (N, 3) within the closed box lo..hi (3,)."""
    return np.all((points >= lo) & (points <= hi), axis=1)


def padded_aabb(aabb_min: np.ndarray, aabb_max: np.ndarray, min_extent: float) -> tuple[np.ndarray, np.ndarray]:
    """Grow every side shorter than min_extent to min_extent about its centre."""
    centre = 0.5 * (aabb_min + aabb_max)
    half = np.maximum(0.5 * (aabb_max - aabb_min), 0.5 * min_extent)
    return centre - half, centre + half


def iomv(a_min: np.ndarray, a_max: np.ndarray, b_min: np.ndarray, b_max: np.ndarray, min_extent: float = 0.0) -> float:
    """Intersection over minimum volume of two AABBs (each (3,) metres), after padding."""
    a_min, a_max = padded_aabb(np.asarray(a_min, float), np.asarray(a_max, float), min_extent)
    b_min, b_max = padded_aabb(np.asarray(b_min, float), np.asarray(b_max, float), min_extent)
    inter = np.prod(np.clip(np.minimum(a_max, b_max) - np.maximum(a_min, b_min), 0.0, None))
    vmin = min(np.prod(a_max - a_min), np.prod(b_max - b_min))
    return float(inter / vmin) if vmin > 0 else 0.0


@dataclass
class LabelledBox:
    """A persistent deposit region.

    points: (N, 3) float32 world-frame voxel centroids, metres; weights: (N,) float32 raw points
    per centroid; confidence: (N,) float32 mean c per centroid; sensor_positions: (K, 3)
    float64 world positions it was seen from (thinned sample); sensor_sum: (3,) float64 sum of
    all n_observations sensor positions; aabb_min/aabb_max: (3,) float64 of the points.
    revision: bumped whenever the box's contents change (an observation merged into it, another
    box absorbed), so (box_id, revision) names one exact content: Model caches its polygons by it.
    A new box starts at 0.
    """

    box_id: int
    label: int
    points: np.ndarray
    weights: np.ndarray
    confidence: np.ndarray
    sensor_positions: np.ndarray
    sensor_sum: np.ndarray
    n_observations: int
    first_stamp_ns: int
    last_stamp_ns: int
    revision: int = 0
    aabb_min: np.ndarray = field(init=False)
    aabb_max: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.refresh_aabb()

    def refresh_aabb(self) -> None:
        # Column by column: min(axis=0) of an (N, 3) array took 9x as long here (260k points).
        columns = [self.points[:, k] for k in range(3)]
        self.aabb_min = np.array([c.min() for c in columns], np.float64)
        self.aabb_max = np.array([c.max() for c in columns], np.float64)

    @property
    def viewpoint(self) -> np.ndarray:
        """(3,) mean world position of the sensor over every observation: the free-space side."""
        return self.sensor_sum / self.n_observations

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])


class AabbGrid:
    """Uniform hash grid over AABBs: cell (i, j, k) -> ids of the boxes whose AABB touches it."""

    def __init__(self, cell_m: float):
        self.cell_m = float(cell_m)
        self._cells: dict[tuple[int, int, int], set[int]] = {}
        self._of: dict[int, list[tuple[int, int, int]]] = {}

    def _span(self, lo: np.ndarray, hi: np.ndarray) -> list[tuple[int, int, int]]:
        a = np.floor(lo / self.cell_m).astype(np.int64)
        b = np.floor(hi / self.cell_m).astype(np.int64)
        return [(i, j, k) for i in range(a[0], b[0] + 1) for j in range(a[1], b[1] + 1) for k in range(a[2], b[2] + 1)]

    def insert(self, box_id: int, lo: np.ndarray, hi: np.ndarray) -> None:
        self.remove(box_id)
        cells = self._span(lo, hi)
        self._of[box_id] = cells
        for c in cells:
            self._cells.setdefault(c, set()).add(box_id)

    def remove(self, box_id: int) -> None:
        for c in self._of.pop(box_id, ()):
            ids = self._cells[c]
            ids.discard(box_id)
            if not ids:
                del self._cells[c]

    def query(self, lo: np.ndarray, hi: np.ndarray) -> set[int]:
        found: set[int] = set()
        for c in self._span(lo, hi):
            ids = self._cells.get(c)
            if ids:
                found |= ids
        return found

    def __len__(self) -> int:
        return len(self._of)


@dataclass
class IntegrateResult:
    """What one `integrate` call did: ids created, ids that received an observation, and
    absorbed -> surviving id for every merge of existing boxes; observed: (instance S, id of the
    box that took it, its points) per observation, in order; clustering: what the per-frame
    outlier rejection capped and downsampled (`add_cloud` only; zeros after `integrate`)."""

    created: list[int] = field(default_factory=list)
    updated: list[int] = field(default_factory=list)
    absorbed: dict[int, int] = field(default_factory=dict)
    observed: list[tuple[int, int, int]] = field(default_factory=list)
    clustering: ClusterStats = field(default_factory=ClusterStats)


class DepositMap:
    """The persistent map of labelled boxes; see the module docstring for the rules."""

    def __init__(self, config: TrackConfig | None = None):
        self.config = config or TrackConfig()
        self.boxes: dict[int, LabelledBox] = {}
        self.frames = 0
        self._next_id = 1
        self._parent: dict[int, int] = {}
        self._grids: dict[int, AabbGrid] = {}
        self._keys: dict[int, np.ndarray] = {}  # box id -> voxel keys of its points (a cache)
        # Totals over every add_cloud of the mission (checkpointed): what the cost bounds did.
        self.cluster_stats = ClusterStats()

    # --- queries -------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.boxes)

    def resolve(self, box_id: int) -> int:
        """The id a (possibly absorbed) box id now lives under."""
        root = box_id
        while root in self._parent:
            root = self._parent[root]
        while box_id in self._parent:  # path compression
            self._parent[box_id], box_id = root, self._parent[box_id]
        return root

    def candidates(self, label: int, lo: np.ndarray, hi: np.ndarray) -> set[int]:
        grid = self._grids.get(label)
        if grid is None:
            return set()
        lo, hi = padded_aabb(lo, hi, self.config.min_box_extent_m)
        return grid.query(lo, hi)

    # --- updates -------------------------------------------------------------------------
    def add_cloud(self, cloud: np.ndarray, T_world_lidar: np.ndarray, stamp_ns: int = 0) -> IntegrateResult:
        """Locate's augmented cloud of one scan (lidar frame) + the lidar pose -> map update."""
        observations, stats = observations_with_stats(cloud, T_world_lidar, self.config, stamp_ns)
        result = self.integrate(observations)
        result.clustering = stats
        self.cluster_stats.add(stats)
        return result

    def integrate(self, observations: Sequence[Observation]) -> IntegrateResult:
        """Associate one frame's observations with the map; counts as one frame."""
        result = IntegrateResult()
        cfg = self.config
        for obs in observations:
            if obs.points.shape[0] == 0:
                continue
            if obs.label < 1:
                raise TrackError(f"observation label must be >= 1 (0 is background), got {obs.label}")
            lo = obs.points.min(axis=0).astype(np.float64)
            hi = obs.points.max(axis=0).astype(np.float64)
            matched = sorted(
                i
                for i in self.candidates(obs.label, lo, hi)
                if iomv(lo, hi, self.boxes[i].aabb_min, self.boxes[i].aabb_max, cfg.min_box_extent_m) > cfg.rho
                and self._near(obs.points, lo, hi, self.boxes[i])
            )
            pts, w, c = voxel_merge(obs.points, np.ones(obs.points.shape[0]), obs.confidence, cfg.voxel_m)
            if not matched:
                box = LabelledBox(
                    box_id=self._next_id,
                    label=obs.label,
                    points=pts,
                    weights=w,
                    confidence=c,
                    sensor_positions=obs.sensor_position[None, :].astype(np.float64),
                    sensor_sum=obs.sensor_position.astype(np.float64).copy(),
                    n_observations=1,
                    first_stamp_ns=obs.stamp_ns,
                    last_stamp_ns=obs.stamp_ns,
                )
                self._next_id += 1
                self.boxes[box.box_id] = box
                self._grid(box.label).insert(box.box_id, *padded_aabb(box.aabb_min, box.aabb_max, cfg.min_box_extent_m))
                result.created.append(box.box_id)
                result.observed.append((obs.instance, box.box_id, int(obs.points.shape[0])))
                continue
            target = self.boxes[matched[0]]
            self._merge_points(target, pts, w, c)
            target.sensor_positions = np.concatenate([target.sensor_positions, obs.sensor_position[None, :]])
            target.sensor_sum = target.sensor_sum + obs.sensor_position
            target.n_observations += 1
            target.first_stamp_ns = min(target.first_stamp_ns, obs.stamp_ns)
            target.last_stamp_ns = max(target.last_stamp_ns, obs.stamp_ns)
            target.revision += 1
            for other in matched[1:]:
                self._absorb(target, other, result)
            target = self._settle(target, result)
            result.observed.append((obs.instance, target.box_id, int(obs.points.shape[0])))
            if target.box_id not in result.updated and target.box_id not in result.created:
                result.updated.append(target.box_id)
        self.frames += 1
        return result

    def _near(self, points: np.ndarray, lo: np.ndarray, hi: np.ndarray, box: LabelledBox) -> bool:
        """The proximity condition of association: some of points (N, 3), whose AABB is lo..hi,
        lies within `association_max_gap_m` of some of box's points (always true when it is 0)."""
        gap = self.config.association_max_gap_m
        if gap <= 0.0:
            return True
        return points_within(points, self._points_near(box, lo, hi), gap)

    def _points_near(self, box: LabelledBox, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """The box's points within `association_max_gap_m` of the AABB lo..hi (at least those):
        the voxel keys are sorted with x most significant, so the x range is one slice found by
        binary search, and only that slice is filtered. Costs O(log N + slice), not the box."""
        gap = self.config.association_max_gap_m
        keys = self._box_keys(box)
        if keys.size and np.all(np.diff(keys) > 0):
            v = self.config.voxel_m
            qx = np.floor(np.array([lo[0] - gap, hi[0] + gap]) / v).astype(np.int64) + _KEY_OFFSET
            qx = np.clip(qx, 0, (1 << _KEY_BITS) - 1)
            a, b = np.searchsorted(keys, [qx[0] << (2 * _KEY_BITS), (qx[1] + 1) << (2 * _KEY_BITS)])
            points = box.points[a:b]
        else:
            points = box.points
        return points[_inside(points, np.asarray(lo) - gap, np.asarray(hi) + gap)]

    def _grid(self, label: int) -> AabbGrid:
        if label not in self._grids:
            self._grids[label] = AabbGrid(self.config.index_cell_m)
        return self._grids[label]

    def _box_keys(self, box: LabelledBox) -> np.ndarray:
        """The box's voxel keys (cached; always `voxel_keys(box.points)`, so a restored map
        rebuilds the same cache)."""
        keys = self._keys.get(box.box_id)
        if keys is None or keys.size != box.n_points:
            keys = self._keys[box.box_id] = voxel_keys(box.points, self.config.voxel_m)
        return keys

    def _merge_points(self, box: LabelledBox, points: np.ndarray, weights: np.ndarray, confidence: np.ndarray) -> None:
        """Bin voxel entries into the box (`merge_voxels`); its AABB is refreshed by `_settle`."""
        keys = self._box_keys(box)
        if keys.size and np.any(np.diff(keys) <= 0):
            # Not a voxel set sorted by key (never written so by this map): re-bin it once.
            keys, box.points, box.weights, box.confidence = _rebin(
                box.points, box.weights, box.confidence, self.config.voxel_m
            )
        self._keys[box.box_id], box.points, box.weights, box.confidence = merge_voxels(
            keys, box.points, box.weights, box.confidence, points, weights, confidence, self.config.voxel_m
        )

    def _absorb(self, target: LabelledBox, other_id: int, result: IntegrateResult) -> None:
        """Move box other_id's contents into target (its voxels merged into target's)."""
        other = self.boxes.pop(other_id)
        self._grids[other.label].remove(other_id)
        self._merge_points(target, other.points, other.weights, other.confidence)
        self._keys.pop(other_id, None)
        target.sensor_positions = np.concatenate([target.sensor_positions, other.sensor_positions])
        target.sensor_sum = target.sensor_sum + other.sensor_sum
        target.n_observations += other.n_observations
        target.first_stamp_ns = min(target.first_stamp_ns, other.first_stamp_ns)
        target.last_stamp_ns = max(target.last_stamp_ns, other.last_stamp_ns)
        target.revision += 1
        self._parent[other_id] = target.box_id
        for k, v in list(result.absorbed.items()):
            if v == other_id:
                result.absorbed[k] = target.box_id
        result.absorbed[other_id] = target.box_id
        if other_id in result.updated:
            result.updated.remove(other_id)
        if other_id in result.created:
            result.created.remove(other_id)

    def _settle(self, target: LabelledBox, result: IntegrateResult) -> LabelledBox:
        """Merge every same-class box the grown box now overlaps, repeatedly; returns the
        surviving box. (Its voxels are already merged: `_merge_points`.)"""
        cfg = self.config
        grid = self._grid(target.label)
        while True:
            self._thin_sensors(target)
            target.refresh_aabb()
            grid.insert(target.box_id, *padded_aabb(target.aabb_min, target.aabb_max, cfg.min_box_extent_m))
            overlapping = sorted(
                i
                for i in self.candidates(target.label, target.aabb_min, target.aabb_max)
                if i != target.box_id
                and iomv(
                    target.aabb_min,
                    target.aabb_max,
                    self.boxes[i].aabb_min,
                    self.boxes[i].aabb_max,
                    cfg.min_box_extent_m,
                )
                > cfg.rho
                and self._near(
                    self._points_near(target, self.boxes[i].aabb_min, self.boxes[i].aabb_max),
                    target.aabb_min,
                    target.aabb_max,
                    self.boxes[i],
                )
            )
            if not overlapping:
                return target
            if overlapping[0] < target.box_id:
                # Keep the oldest id: move target into the older box and carry on from there.
                older = self.boxes[overlapping[0]]
                self._absorb(older, target.box_id, result)
                overlapping = overlapping[1:]
                target = older
            for other in overlapping:
                self._absorb(target, other, result)
            if target.box_id not in result.updated and target.box_id not in result.created:
                result.updated.append(target.box_id)

    def _thin_sensors(self, box: LabelledBox) -> None:
        while box.sensor_positions.shape[0] > self.config.max_sensor_positions:
            box.sensor_positions = box.sensor_positions[::2]

    # --- checkpoint ----------------------------------------------------------------------
    def to_arrays(self, box_ids: Iterable[int] | None = None) -> dict[str, np.ndarray]:
        """The map as flat numpy arrays (for `np.savez`), boxes in id order: all of them, or
        only `box_ids` (a shard of an incremental checkpoint; the map-wide fields come along)."""
        ids = sorted(self.boxes) if box_ids is None else sorted(box_ids)
        boxes = [self.boxes[i] for i in ids]
        n_pts = np.array([b.n_points for b in boxes], np.int64)
        n_sen = np.array([b.sensor_positions.shape[0] for b in boxes], np.int64)
        cat = lambda xs, shape, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(shape, dt)  # noqa: E731
        return {
            "header": np.array(json.dumps({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION})),
            "config": np.array(self.config.model_dump_json()),
            "frames": np.array(self.frames, np.int64),
            "next_id": np.array(self._next_id, np.int64),
            "box_id": np.array(ids, np.int64),
            "label": np.array([b.label for b in boxes], np.int64),
            "n_observations": np.array([b.n_observations for b in boxes], np.int64),
            "first_stamp_ns": np.array([b.first_stamp_ns for b in boxes], np.int64),
            "last_stamp_ns": np.array([b.last_stamp_ns for b in boxes], np.int64),
            "revision": np.array([b.revision for b in boxes], np.int64),
            "sensor_sum": cat([b.sensor_sum[None] for b in boxes], (0, 3), np.float64),
            "point_offsets": np.r_[0, np.cumsum(n_pts)].astype(np.int64),
            "points": cat([b.points for b in boxes], (0, 3), np.float32),
            "weights": cat([b.weights for b in boxes], (0,), np.float32),
            "confidence": cat([b.confidence for b in boxes], (0,), np.float32),
            "sensor_offsets": np.r_[0, np.cumsum(n_sen)].astype(np.int64),
            "sensor_positions": cat([b.sensor_positions for b in boxes], (0, 3), np.float64),
            "parent_from": np.array(sorted(self._parent), np.int64),
            "parent_to": np.array([self._parent[k] for k in sorted(self._parent)], np.int64),
            "cluster_stats": np.array(
                [getattr(self.cluster_stats, k) for k in ClusterStats.__dataclass_fields__], np.int64
            ),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], config: TrackConfig | None = None) -> DepositMap:
        """Inverse of `to_arrays`. With config None the checkpoint's own config is used."""
        try:
            header = json.loads(str(arrays["header"]))
        except (KeyError, ValueError) as exc:
            raise TrackError(f"not a deposit map checkpoint: {exc}") from exc
        if header.get("format") != CHECKPOINT_FORMAT or header.get("version") != CHECKPOINT_VERSION:
            raise TrackError(f"unsupported checkpoint {header}; expected {CHECKPOINT_FORMAT} v{CHECKPOINT_VERSION}")
        if config is None:
            config = TrackConfig.model_validate_json(str(arrays["config"]))
        m = cls(config)
        m.frames = int(arrays["frames"])
        m._next_id = int(arrays["next_id"])
        m._parent = dict(zip(arrays["parent_from"].tolist(), arrays["parent_to"].tolist(), strict=True))
        m.add_boxes_from_arrays(arrays)
        if "cluster_stats" in arrays:  # absent in checkpoints written before the cost bounds
            m.cluster_stats = ClusterStats(*(int(v) for v in arrays["cluster_stats"]))
        return m

    def add_boxes_from_arrays(self, arrays: dict[str, np.ndarray]) -> list[int]:
        """Insert the boxes of a `to_arrays` dict (a checkpoint shard); returns their ids.
        TrackError for an id the map already holds."""
        po, so = arrays["point_offsets"], arrays["sensor_offsets"]
        # Checkpoints written before revisions existed load with revision 0 (a fresh process has
        # no Model cache to confuse).
        revision = arrays["revision"] if "revision" in arrays else np.zeros(len(arrays["box_id"]), np.int64)
        ids = arrays["box_id"].tolist()
        for k, box_id in enumerate(ids):
            if box_id in self.boxes:
                raise TrackError(f"box {box_id} is in two checkpoint shards")
            box = LabelledBox(
                box_id=box_id,
                label=int(arrays["label"][k]),
                points=arrays["points"][po[k] : po[k + 1]].copy(),
                weights=arrays["weights"][po[k] : po[k + 1]].copy(),
                confidence=arrays["confidence"][po[k] : po[k + 1]].copy(),
                sensor_positions=arrays["sensor_positions"][so[k] : so[k + 1]].copy(),
                sensor_sum=arrays["sensor_sum"][k].copy(),
                n_observations=int(arrays["n_observations"][k]),
                first_stamp_ns=int(arrays["first_stamp_ns"][k]),
                last_stamp_ns=int(arrays["last_stamp_ns"][k]),
                revision=int(revision[k]),
            )
            self.boxes[box_id] = box
            self._grid(box.label).insert(box_id, *padded_aabb(box.aabb_min, box.aabb_max, self.config.min_box_extent_m))
        return ids

    def to_bytes(self) -> bytes:
        """Compressed npz of `to_arrays` (no pickles)."""
        buf = io.BytesIO()
        np.savez_compressed(buf, **self.to_arrays())
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, config: TrackConfig | None = None) -> DepositMap:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return cls.from_arrays({k: z[k] for k in z.files}, config)

    def iter_boxes(self, min_points: int = 0) -> Iterable[LabelledBox]:
        """Boxes in id order with at least min_points points."""
        for i in sorted(self.boxes):
            if self.boxes[i].n_points >= min_points:
                yield self.boxes[i]
