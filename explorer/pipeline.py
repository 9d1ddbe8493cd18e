"""The Explorer pipeline in two halves: `Perception` (See + Locate per frame, the `perceive`
node's work) and `Mapping` (Track per frame, Model + Plan on demand, the `map` node's work),
and the conversion of their results into schema messages.

Neither holds files or transport; `explorer/run.py` (offline, both halves in one process) and
the nodes drive them. Mapping's whole state round-trips through `state()` / `restore()` so a
killed run resumes from its last checkpoint with the same result.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from explorer.config import MissionConfig
from explorer.evaluate import CondensationTrace
from explorer.frames import SensorFrame
from explorer.locate.project import AUGMENTED_CLOUD_DTYPE, LidarProjector, transform_points
from explorer.model.incremental import IncrementalModel
from explorer.model.polygon import Polygon
from explorer.plan.graph import SceneGraph as PlanGraph
from explorer.plan.graph import build_scene_graph
from explorer.see.labels import instance_map, label_map
from explorer.track.mapper import DepositMap
from schema import messages as msg

# Per-point confidence samples kept for the Fig. 5a histogram (a uniform subsample per frame).
CONFIDENCE_SAMPLES_PER_FRAME = 2000


class PipelineError(ValueError):
    """A frame the pipeline cannot use (missing pose or extrinsic, wrong image size, ...)."""


def check_transform(T: np.ndarray, what: str, tol: float = 1e-6) -> None:
    """Raise PipelineError unless T is a finite (4, 4) rigid transform (orthonormal rotation,
    determinant +1, last row 0 0 0 1)."""
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise PipelineError(f"{what} must be a finite (4, 4) transform, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol) or not np.allclose(R.T @ R, np.eye(3), atol=tol) or np.linalg.det(R) < 0:
        raise PipelineError(f"{what} is not a rigid transform")


@dataclass
class VoxelMap:
    """The accumulated point-cloud map: one point per occupied world voxel (its first hit's
    voxel centre), so memory follows the mine's surface, not the mission's length.

    keys: (K,) int64 packed voxel indices (21 bits per axis, offset so negatives fit)."""

    voxel_m: float
    keys: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    _pending: list[np.ndarray] = field(default_factory=list)

    OFFSET = 1 << 20

    def voxel_keys(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) finite world points -> their unique packed voxel keys; PipelineError (and no
        change to the map) for a non-finite point or one outside the representable range."""
        scaled = np.floor(np.asarray(points_world, np.float64) / self.voxel_m)
        if not np.all(np.isfinite(scaled)):
            raise PipelineError("map point is NaN or inf")
        if scaled.size and (scaled.min() < -self.OFFSET or scaled.max() >= self.OFFSET):
            raise PipelineError(f"map point beyond +-{self.OFFSET * self.voxel_m:.0f} m of the origin")
        idx = scaled.astype(np.int64) + self.OFFSET
        return np.unique((idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2])

    def add(self, points_world: np.ndarray) -> None:
        self.add_keys(self.voxel_keys(points_world))

    def add_keys(self, keys: np.ndarray) -> None:
        self._pending.append(keys)
        if len(self._pending) >= 16:
            self._compact()

    def _compact(self) -> None:
        if self._pending:
            self.keys = np.unique(np.concatenate([self.keys, *self._pending]))
            self._pending = []

    def points(self) -> np.ndarray:
        """(K, 3) float32 voxel centres, world frame, sorted by key."""
        self._compact()
        mask = (1 << 21) - 1
        idx = np.stack([(self.keys >> 42) & mask, (self.keys >> 21) & mask, self.keys & mask], axis=1) - self.OFFSET
        return ((idx + 0.5) * self.voxel_m).astype(np.float32)

    def points_in_aabb(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(n, 3) float32 voxel centres c with lo <= c <= hi (world metres, (3,) each), sorted by
        key: the same points, in the same order, as masking `points()`.

        The keys are sorted x-major, so every (x, y) column of the query is one contiguous key
        range: one binary search per column finds it, and only the voxels of those columns are
        decoded - the cost follows the box, not the map."""
        self._compact()
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        if self.keys.size == 0 or np.any(lo > hi):
            return np.zeros((0, 3), np.float32)
        # One voxel of margin each side: the exact test is on the float32 centres below.
        a = np.maximum(np.floor(lo / self.voxel_m).astype(np.int64) - 1 + self.OFFSET, 0)
        b = np.minimum(np.floor(hi / self.voxel_m).astype(np.int64) + 1 + self.OFFSET, (1 << 21) - 1)
        column = ((np.arange(a[0], b[0] + 1)[:, None] << 42) | (np.arange(a[1], b[1] + 1)[None, :] << 21)).ravel()
        start = np.searchsorted(self.keys, column | a[2], side="left")
        stop = np.searchsorted(self.keys, column | b[2], side="right")
        counts = stop - start
        if not counts.any():
            return np.zeros((0, 3), np.float32)
        # Gather the runs [start, stop) of every column, in key order.
        keep = counts > 0
        offsets = np.repeat(start[keep] - np.r_[0, np.cumsum(counts[keep])[:-1]], counts[keep])
        keys = self.keys[np.arange(int(counts.sum())) + offsets]
        mask = (1 << 21) - 1
        idx = np.stack([(keys >> 42) & mask, (keys >> 21) & mask, keys & mask], axis=1) - self.OFFSET
        pts = ((idx + 0.5) * self.voxel_m).astype(np.float32)
        return pts[np.all((pts >= lo) & (pts <= hi), axis=1)]


@dataclass
class PerceivedScan:
    """One scan after See + Locate. cloud: (N,) AUGMENTED_CLOUD_DTYPE, lidar frame, every finite
    point of the scan; points outside the image keep L = S = 0, c = 0, rgb = 0.
    confidence_samples: (n, 2) float64 (c, is_mineral) for the Fig. 5a histogram."""

    index: int
    stamp_ns: int
    T_world_lidar: np.ndarray
    cloud: np.ndarray
    in_image: np.ndarray  # (N,) bool: the point projected into the image
    confidence_samples: np.ndarray
    seconds: dict[str, float]


def full_scan_cloud(points: np.ndarray, projected: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """Locate's cloud of the projected points -> the whole scan with their semantics filled."""
    full = np.zeros(len(points), dtype=AUGMENTED_CLOUD_DTYPE)
    full["x"], full["y"], full["z"] = points[:, 0], points[:, 1], points[:, 2]
    full[kept] = projected
    return full


class Perception:
    """See + Locate for one camera-LiDAR rig (the `perceive` node's work).

    segmenter: anything with `segment(image, prompts) -> (P, H, W)`; the oracle (name
    "oracle") is also given the frame's ground-truth labels and its index, so a resumed run
    draws the same imperfections."""

    def __init__(self, config: MissionConfig, segmenter: Any):
        self.config = config
        self.segmenter = segmenter
        # Named in every message and output downstream (schema `segmenter`): oracle or model.
        self.segmenter_description = str(getattr(segmenter, "description", getattr(segmenter, "name", type(segmenter).__name__)))
        self.prompts = list(config.see.prompts)
        if not self.prompts:
            raise PipelineError("at least one prompt is needed")
        self._projectors: dict[tuple, LidarProjector] = {}

    def _projector(self, frame: SensorFrame) -> LidarProjector:
        cam = frame.image.camera
        key = (cam.width, cam.height, cam.K.tobytes(), cam.distortion_model, cam.distortion.tobytes(), np.asarray(frame.T_camera_lidar).tobytes())
        if key not in self._projectors:
            self._projectors[key] = LidarProjector(cam, frame.T_camera_lidar, self.config.locate)
        return self._projectors[key]

    def segment(self, frame: SensorFrame, index: int) -> np.ndarray:
        image = frame.image.image
        if getattr(self.segmenter, "name", "") == "oracle":
            if frame.image.labels is None:
                raise PipelineError("the oracle segmenter needs ground-truth label images; this recording has none (use --segmenter clipseg)")
            return self.segmenter.segment(image, self.prompts, labels=frame.image.labels, frame_index=index)
        return self.segmenter.segment(image, self.prompts)

    def perceive(self, frame: SensorFrame, index: int) -> PerceivedScan:
        """One paired frame. Raises PipelineError for a frame it cannot use."""
        if frame.T_world_lidar is None:
            raise PipelineError(f"frame {index}: no odometry pose at the scan's stamp")
        check_transform(frame.T_world_lidar, f"frame {index}: T_world_lidar")
        if frame.T_camera_lidar is None:
            raise PipelineError(f"frame {index}: no camera-LiDAR extrinsic (T_camera_lidar)")
        check_transform(frame.T_camera_lidar, f"frame {index}: T_camera_lidar")
        cam = frame.image.camera
        if frame.image.image.shape != (cam.height, cam.width, 3) or frame.image.image.dtype != np.uint8:
            raise PipelineError(f"frame {index}: image {frame.image.image.shape} {frame.image.image.dtype} contradicts the calibration {cam.height}x{cam.width}x3 uint8")
        points = np.asarray(frame.cloud.points, dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 3:
            raise PipelineError(f"frame {index}: LiDAR points must be (N, 3), got {points.shape}")
        points = points[np.all(np.isfinite(points), axis=1)]  # dropouts may come as NaN
        t = {}
        t0 = time.perf_counter()
        confidence = self.segment(frame, index)
        labels = label_map(confidence, self.config.see.tau)
        instances = instance_map(labels, len(self.prompts), self.config.see.a_min_px)
        t["see"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        projector = self._projector(frame)
        cloud, kept = projector.augment(points, confidence, labels, instances, frame.image.image, return_index=True)
        full = full_scan_cloud(points, cloud, kept)
        in_image = np.zeros(len(points), bool)
        in_image[kept] = True
        t["locate"] = time.perf_counter() - t0
        samples = self._sample_confidence(frame, projector, points, cloud, kept, index)
        return PerceivedScan(index, frame.cloud.stamp_ns, np.asarray(frame.T_world_lidar, np.float64), full, in_image, samples, t)

    def _sample_confidence(self, frame, projector, points, cloud, kept, index) -> np.ndarray:
        """Fig. 5a data: c of a subsample of projected points and whether the point is truly
        mineral (ground-truth label image when the recording has one, else the label L)."""
        if len(cloud) == 0:
            return np.zeros((0, 2))
        rng = np.random.default_rng([index, 5])
        pick = rng.choice(len(cloud), size=min(CONFIDENCE_SAMPLES_PER_FRAME, len(cloud)), replace=False)
        if frame.image.labels is not None:
            _, pix, _ = projector.project(points[kept[pick]])
            is_mineral = frame.image.labels[pix[:, 1], pix[:, 0]] > 0
        else:
            is_mineral = cloud["L"][pick] > 0
        return np.stack([cloud["c"][pick].astype(np.float64), is_mineral.astype(np.float64)], axis=1)


class Mapping:
    """Track + the accumulated map + Model + Plan (the `map` node's work). Its whole state
    round-trips through `state()` / `restore()`."""

    def __init__(self, config: MissionConfig, map_voxel_m: float = 0.05):
        self.config = config
        self.prompts = list(config.see.prompts)
        self.segmenter = ""  # what made the labels of the scans integrated (its driver sets it)
        self.deposit_map = DepositMap(config.track)
        self.world_map = VoxelMap(map_voxel_m)
        self.model = IncrementalModel(config.model)
        self.trace = CondensationTrace()
        self.frames_done = 0
        self.raw_mineral_points = 0
        self.raw_semantic_points = 0
        self.confidence_samples: list[np.ndarray] = []  # (n, 2): c, is_mineral
        self.stage_seconds: dict[str, list[float]] = defaultdict(list)

    @property
    def raw_semantic_bytes(self) -> int:
        """Bytes of Locate's semantic cloud over the mission (every projected point with c, L, S,
        rgb, in the augmented-cloud layout): what would cross the link without the abstraction."""
        return self.raw_semantic_points * AUGMENTED_CLOUD_DTYPE.itemsize

    @property
    def raw_mineral_bytes(self) -> int:
        """The part of it labelled as mineral (the paper's Fig. 5b 'raw mineral points')."""
        return self.raw_mineral_points * AUGMENTED_CLOUD_DTYPE.itemsize

    def check_scan(self, scan: PerceivedScan) -> np.ndarray:
        """Validate a scan before anything of it enters the persistent map; returns its world
        voxel keys. Raises PipelineError naming the fault (the map is untouched)."""
        cloud = scan.cloud
        if not isinstance(cloud, np.ndarray) or cloud.dtype != AUGMENTED_CLOUD_DTYPE or cloud.ndim != 1:
            raise PipelineError(f"scan {scan.index}: cloud must be a 1-D AUGMENTED_CLOUD_DTYPE array")
        if np.shape(scan.in_image) != cloud.shape:
            raise PipelineError(f"scan {scan.index}: in_image has {np.shape(scan.in_image)} entries for {cloud.shape} points")
        check_transform(scan.T_world_lidar, f"scan {scan.index}: T_world_lidar")
        xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1)
        bad = int(np.count_nonzero(~np.all(np.isfinite(xyz), axis=1)))
        if bad:
            raise PipelineError(f"scan {scan.index}: {bad} of {len(cloud)} points are NaN or inf")
        if not np.all(np.isfinite(cloud["c"])) or np.any(cloud["c"] < 0) or np.any(cloud["c"] > 1):
            raise PipelineError(f"scan {scan.index}: confidence outside [0, 1]")
        if len(cloud) and (cloud["L"].min() < 0 or cloud["L"].max() > len(self.prompts)):
            raise PipelineError(f"scan {scan.index}: labels must be in 0..{len(self.prompts)} (one per prompt), got {cloud['L'].min()}..{cloud['L'].max()}")
        if len(cloud) and cloud["S"].min() < 0:
            raise PipelineError(f"scan {scan.index}: negative instance id")
        return self.world_map.voxel_keys(transform_points(scan.T_world_lidar, xyz))

    def integrate(self, scan: PerceivedScan) -> None:
        """Add one scan. Raises PipelineError (map unchanged) for a scan that fails check_scan."""
        keys = self.check_scan(scan)
        t0 = time.perf_counter()
        self.deposit_map.add_cloud(scan.cloud, scan.T_world_lidar, scan.stamp_ns)
        self.world_map.add_keys(keys)
        self.stage_seconds["track"].append(time.perf_counter() - t0)
        self.raw_mineral_points += int(np.count_nonzero(scan.cloud["L"] > 0))
        self.raw_semantic_points += int(np.count_nonzero(scan.in_image))
        if len(scan.confidence_samples):
            self.confidence_samples.append(scan.confidence_samples)
        self.trace.append(scan.index, self.raw_mineral_points, len(self.deposit_map), 0)
        self.frames_done = scan.index + 1
        for stage, seconds in scan.seconds.items():
            self.stage_seconds[stage].append(seconds)

    def polygons(self) -> list[Polygon]:
        """Model over every Track box with at least `model.min_points` points, refitting only
        the deposits whose boxes (or, for surface-oriented ones, whose map neighbourhood)
        changed since the last call (`explorer.model.incremental`); equal to a from-scratch
        `model_boxes` on the same state. `model_fits` / `model_cache_hits` count the work."""
        t0 = time.perf_counter()
        pad = self.config.model.surface_radius_m + self.world_map.voxel_m

        def surface_of(box) -> np.ndarray:
            # Only the box's own region of the map is read, never the whole map.
            return self.world_map.points_in_aabb(box.aabb_min - pad, box.aabb_max + pad)

        # A map that keeps revisions per region (tiles) can name a neighbourhood's state without
        # reading it: `revision_in_aabb(lo, hi)` -> a hashable that changes whenever a point in
        # lo..hi may have. Without one, Model digests the neighbourhood's points instead.
        revision = getattr(self.world_map, "revision_in_aabb", None)
        surface_key = (lambda box: revision(box.aabb_min - pad, box.aabb_max + pad)) if revision is not None else None
        boxes = self.deposit_map.iter_boxes(min_points=self.config.model.min_points)
        polys = self.model.polygons(boxes, surface_of=surface_of, surface_key=surface_key)
        self.stage_seconds["model"].append(time.perf_counter() - t0)
        if self.trace.polygons:
            self.trace.polygons[-1] = len(polys)
        return polys

    @property
    def model_fits(self) -> int:
        """Deposits Model has fitted since this Mapping was made or restored."""
        return self.model.fits

    @property
    def model_cache_hits(self) -> int:
        """Deposits whose polygons Model took from its cache (nothing of them changed)."""
        return self.model.cache_hits

    def scene_graph(self, polygons: list[Polygon], mine_id: str) -> PlanGraph:
        t0 = time.perf_counter()
        graph = build_scene_graph(polygons, self.config.plan, mine_id)
        self.stage_seconds["plan"].append(time.perf_counter() - t0)
        return graph

    def mineral_of(self, label: int) -> str:
        """Class name of label p: the prompt's mineral class where the table knows it, else the prompt."""
        prompt = self.prompts[label - 1]
        return self.config.see.prompt_classes.get(prompt, prompt)

    def confidence_table(self) -> np.ndarray:
        return np.concatenate(self.confidence_samples) if self.confidence_samples else np.zeros((0, 2))

    def state(self) -> dict[str, np.ndarray]:
        """Everything needed to continue after frame `frames_done - 1`, as flat arrays."""
        self.world_map._compact()
        return {
            "deposit_map": np.frombuffer(self.deposit_map.to_bytes(), np.uint8),
            "world_keys": self.world_map.keys,
            "counters": np.array([self.frames_done, self.raw_mineral_points, self.raw_semantic_points], np.int64),
            "confidence": self.confidence_table(),
            "segmenter": np.array(self.segmenter),
            **{f"trace_{k}": v for k, v in self.trace.as_arrays().items()},
        }

    def restore(self, state: dict[str, np.ndarray]) -> None:
        self.deposit_map = DepositMap.from_bytes(state["deposit_map"].tobytes(), self.config.track)
        self.world_map.keys = state["world_keys"].astype(np.int64)
        self.world_map._pending = []
        self.model = IncrementalModel(self.config.model)  # its cache described the old boxes
        self.segmenter = str(state.get("segmenter", ""))  # absent in checkpoints older than 1.2
        self.frames_done, self.raw_mineral_points, self.raw_semantic_points = (int(v) for v in state["counters"])
        self.confidence_samples = [state["confidence"]] if len(state["confidence"]) else []
        self.trace = CondensationTrace(*(state[f"trace_{k}"].tolist() for k in ("frame", "raw_mineral_points", "deposits", "polygons")))


# -- conversion to the wire schema ---------------------------------------------------------------
def to_schema(graph: PlanGraph, pipeline: Mapping) -> tuple[msg.SceneGraph, list[msg.InspectionPolygon]]:
    """Plan's scene graph -> the schema's SceneGraph and its polygons. One DepositNode per
    deposit (its Track box id, stable across versions), holding every polygon of it (`part` =
    plane index within a split deposit), in the graph's order. Priority rank 0 = inspect first."""
    boxes = pipeline.deposit_map.boxes
    polygons: list[msg.InspectionPolygon] = []
    deposits: dict[int, msg.DepositNode] = {}
    for node in graph.deposits:
        p = node.polygon
        mineral = pipeline.mineral_of(node.label)
        poly = msg.InspectionPolygon(
            deposit_id=node.deposit_id, part=node.part, mineral=mineral, corners=p.corners, normal=p.normal / np.linalg.norm(p.normal),
            centroid=p.centroid, area_m2=p.area, n_points=p.n_points, inlier_ratio=min(max(p.inlier_ratio, 0.0), 1.0),
            bbox_min=p.bbox_min, bbox_max=p.bbox_max, area_id=node.area_id,
        )
        polygons.append(poly)
        if node.deposit_id in deposits:
            deposits[node.deposit_id].polygons.append(poly)
            continue
        # A vein fitted from several collinear Track boxes gets the union of its members' boxes
        # (points and observations summed: a frame that saw two of them counts twice).
        members = [boxes[i] for i in (p.member_box_ids or (node.box_id,)) if i in boxes]
        if members:
            box_msg = msg.DepositBox(
                bbox_min=np.min([b.aabb_min for b in members], axis=0), bbox_max=np.max([b.aabb_max for b in members], axis=0),
                n_points=sum(b.n_points for b in members), n_observations=sum(b.n_observations for b in members),
            )
        else:
            box_msg = msg.DepositBox(bbox_min=p.bbox_min, bbox_max=p.bbox_max, n_points=p.n_points, n_observations=0)
        deposits[node.deposit_id] = msg.DepositNode(deposit_id=node.deposit_id, mineral=mineral, area_id=node.area_id, box=box_msg, polygons=[poly])
    areas = [
        msg.AreaNode(
            area_id=a.area_id, deposit_ids=list(a.deposit_ids), centroid=a.centroid, extent=np.asarray(a.extent_max) - np.asarray(a.extent_min),
            density=a.density, priority_rank=a.priority - 1, assigned_inspector=a.inspector,
        )
        for a in graph.areas
    ]
    mine = msg.MineNode(mine_id=graph.mine.mine_id, bbox_min=graph.mine.extent_min, bbox_max=graph.mine.extent_max)
    return msg.SceneGraph(segmenter=pipeline.segmenter, mine=mine, areas=areas, deposits=list(deposits.values())), polygons
