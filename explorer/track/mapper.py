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
- Points are kept per box as voxel centroids (`voxel_m` grid, world aligned) with the number
  of raw points each averages: a merge re-bins both sets and the centroid of a voxel is the
  exact mean of every point that ever fell in it, independent of merge order, while memory is
  bounded by the deposit's surface, not by how often it was seen.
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
from explorer.track.cluster import Observation, TrackError, observations_from_cloud

CHECKPOINT_FORMAT = "persephone.deposit_map"
CHECKPOINT_VERSION = 1
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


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
    q = np.floor(pts / voxel_m).astype(np.int64)
    if np.abs(q).max() >= _KEY_OFFSET:
        raise TrackError(f"points beyond +/-{_KEY_OFFSET * voxel_m:.0f} m do not fit the voxel key at voxel {voxel_m} m")
    q += _KEY_OFFSET
    key = (q[:, 0] << (2 * _KEY_BITS)) | (q[:, 1] << _KEY_BITS) | q[:, 2]
    _, inverse = np.unique(key, return_inverse=True)
    n = int(inverse.max()) + 1
    w = np.asarray(weights, dtype=np.float64)
    wsum = np.bincount(inverse, weights=w, minlength=n)
    mean = np.stack([np.bincount(inverse, weights=w * pts[:, i], minlength=n) for i in range(3)], 1) / wsum[:, None]
    conf = np.bincount(inverse, weights=w * np.asarray(confidence, dtype=np.float64), minlength=n) / wsum
    return mean.astype(np.float32), wsum.astype(np.float32), conf.astype(np.float32)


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
    aabb_min: np.ndarray = field(init=False)
    aabb_max: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.refresh_aabb()

    def refresh_aabb(self) -> None:
        self.aabb_min = self.points.min(axis=0).astype(np.float64)
        self.aabb_max = self.points.max(axis=0).astype(np.float64)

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
    absorbed -> surviving id for every merge of existing boxes."""

    created: list[int] = field(default_factory=list)
    updated: list[int] = field(default_factory=list)
    absorbed: dict[int, int] = field(default_factory=dict)


class DepositMap:
    """The persistent map of labelled boxes; see the module docstring for the rules."""

    def __init__(self, config: TrackConfig | None = None):
        self.config = config or TrackConfig()
        self.boxes: dict[int, LabelledBox] = {}
        self.frames = 0
        self._next_id = 1
        self._parent: dict[int, int] = {}
        self._grids: dict[int, AabbGrid] = {}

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
        return self.integrate(observations_from_cloud(cloud, T_world_lidar, self.config, stamp_ns))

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
                continue
            target = self.boxes[matched[0]]
            target.points = np.concatenate([target.points, pts])
            target.weights = np.concatenate([target.weights, w])
            target.confidence = np.concatenate([target.confidence, c])
            target.sensor_positions = np.concatenate([target.sensor_positions, obs.sensor_position[None, :]])
            target.sensor_sum = target.sensor_sum + obs.sensor_position
            target.n_observations += 1
            target.first_stamp_ns = min(target.first_stamp_ns, obs.stamp_ns)
            target.last_stamp_ns = max(target.last_stamp_ns, obs.stamp_ns)
            for other in matched[1:]:
                self._absorb(target, other, result)
            target = self._settle(target, result)
            if target.box_id not in result.updated and target.box_id not in result.created:
                result.updated.append(target.box_id)
        self.frames += 1
        return result

    def _grid(self, label: int) -> AabbGrid:
        if label not in self._grids:
            self._grids[label] = AabbGrid(self.config.index_cell_m)
        return self._grids[label]

    def _absorb(self, target: LabelledBox, other_id: int, result: IntegrateResult) -> None:
        """Move box other_id's contents into target (no re-binning yet)."""
        other = self.boxes.pop(other_id)
        self._grids[other.label].remove(other_id)
        target.points = np.concatenate([target.points, other.points])
        target.weights = np.concatenate([target.weights, other.weights])
        target.confidence = np.concatenate([target.confidence, other.confidence])
        target.sensor_positions = np.concatenate([target.sensor_positions, other.sensor_positions])
        target.sensor_sum = target.sensor_sum + other.sensor_sum
        target.n_observations += other.n_observations
        target.first_stamp_ns = min(target.first_stamp_ns, other.first_stamp_ns)
        target.last_stamp_ns = max(target.last_stamp_ns, other.last_stamp_ns)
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
        """Re-bin the grown box, then merge every same-class box it now overlaps, repeatedly;
        returns the surviving box."""
        cfg = self.config
        grid = self._grid(target.label)
        while True:
            target.points, target.weights, target.confidence = voxel_merge(
                target.points, target.weights, target.confidence, cfg.voxel_m
            )
            self._thin_sensors(target)
            target.refresh_aabb()
            grid.insert(target.box_id, *padded_aabb(target.aabb_min, target.aabb_max, cfg.min_box_extent_m))
            overlapping = sorted(
                i
                for i in self.candidates(target.label, target.aabb_min, target.aabb_max)
                if i != target.box_id
                and iomv(target.aabb_min, target.aabb_max, self.boxes[i].aabb_min, self.boxes[i].aabb_max, cfg.min_box_extent_m) > cfg.rho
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
            "sensor_sum": cat([b.sensor_sum[None] for b in boxes], (0, 3), np.float64),
            "point_offsets": np.r_[0, np.cumsum(n_pts)].astype(np.int64),
            "points": cat([b.points for b in boxes], (0, 3), np.float32),
            "weights": cat([b.weights for b in boxes], (0,), np.float32),
            "confidence": cat([b.confidence for b in boxes], (0,), np.float32),
            "sensor_offsets": np.r_[0, np.cumsum(n_sen)].astype(np.int64),
            "sensor_positions": cat([b.sensor_positions for b in boxes], (0, 3), np.float64),
            "parent_from": np.array(sorted(self._parent), np.int64),
            "parent_to": np.array([self._parent[k] for k in sorted(self._parent)], np.int64),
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
        return m

    def add_boxes_from_arrays(self, arrays: dict[str, np.ndarray]) -> list[int]:
        """Insert the boxes of a `to_arrays` dict (a checkpoint shard); returns their ids.
        TrackError for an id the map already holds."""
        po, so = arrays["point_offsets"], arrays["sensor_offsets"]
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
