"""The Explorer pipeline as one in-process object: See + Locate + Track per frame, Model + Plan
on demand, and the conversion of its results into schema messages.

`ExplorerPipeline` holds no files and no transport; `explorer/run.py` (offline) and the
`map`/`perceive` nodes drive it. Its whole state round-trips through `state()` /
`from_state()` so a killed run resumes from its last checkpoint with the same result.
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
from explorer.locate.project import LidarProjector, transform_points
from explorer.model.polygon import Polygon, model_boxes
from explorer.plan.graph import SceneGraph as PlanGraph
from explorer.plan.graph import build_scene_graph
from explorer.see.labels import instance_map, label_map
from explorer.track.mapper import DepositMap
from schema import messages as msg

# Per-point confidence samples kept for the Fig. 5a histogram (a uniform subsample per frame).
CONFIDENCE_SAMPLES_PER_FRAME = 2000


class PipelineError(ValueError):
    """A frame the pipeline cannot use (missing pose or extrinsic, wrong image size, ...)."""


@dataclass
class VoxelMap:
    """The accumulated point-cloud map: one point per occupied world voxel (its first hit's
    voxel centre), so memory follows the mine's surface, not the mission's length.

    keys: (K,) int64 packed voxel indices (21 bits per axis, offset so negatives fit)."""

    voxel_m: float
    keys: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    _pending: list[np.ndarray] = field(default_factory=list)

    OFFSET = 1 << 20

    def add(self, points_world: np.ndarray) -> None:
        idx = np.floor(points_world / self.voxel_m).astype(np.int64) + self.OFFSET
        if idx.size and (idx.min() < 0 or idx.max() >= 2 * self.OFFSET):
            raise PipelineError(f"map point beyond +-{self.OFFSET * self.voxel_m:.0f} m of the origin")
        self._pending.append(np.unique((idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]))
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


@dataclass
class FrameResult:
    index: int
    n_points: int
    n_augmented: int
    n_mineral: int
    seconds: dict[str, float]


class ExplorerPipeline:
    """See + Locate + Track over a stream of `SensorFrame`s.

    segmenter: anything with `segment(image, prompts) -> (P, H, W)`; the oracle (name
    "oracle") is also given the frame's ground-truth labels and its index, so a resumed run
    draws the same imperfections.
    """

    def __init__(self, config: MissionConfig, segmenter: Any, map_voxel_m: float = 0.05):
        self.config = config
        self.segmenter = segmenter
        self.prompts = list(config.see.prompts)
        if not self.prompts:
            raise PipelineError("at least one prompt is needed")
        self.deposit_map = DepositMap(config.track)
        self.world_map = VoxelMap(map_voxel_m)
        self.trace = CondensationTrace()
        self.frames_done = 0
        self.raw_mineral_points = 0
        self.raw_semantic_bytes = 0
        self.confidence_samples: list[np.ndarray] = []  # (n, 2): c, is_mineral
        self.stage_seconds: dict[str, list[float]] = defaultdict(list)
        self._projectors: dict[tuple, LidarProjector] = {}

    # -- per frame ------------------------------------------------------------------------------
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

    def process(self, frame: SensorFrame, index: int) -> FrameResult:
        """One paired frame. Raises PipelineError for a frame it cannot use (nothing changes)."""
        if frame.T_world_lidar is None:
            raise PipelineError(f"frame {index}: no odometry pose at the scan's stamp")
        cam = frame.image.camera
        if frame.image.image.shape != (cam.height, cam.width, 3) or frame.image.image.dtype != np.uint8:
            raise PipelineError(f"frame {index}: image {frame.image.image.shape} {frame.image.image.dtype} contradicts the calibration {cam.height}x{cam.width}x3 uint8")
        points = np.asarray(frame.cloud.points, dtype=np.float32)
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
        t["locate"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        self.deposit_map.add_cloud(cloud, frame.T_world_lidar, frame.cloud.stamp_ns)
        self.world_map.add(transform_points(frame.T_world_lidar, points))
        t["track"] = time.perf_counter() - t0
        n_mineral = int(np.count_nonzero(cloud["L"] > 0))
        self.raw_mineral_points += n_mineral
        self.raw_semantic_bytes += n_mineral * cloud.dtype.itemsize
        self._sample_confidence(frame, projector, points, cloud, kept, index)
        self.trace.append(index, self.raw_mineral_points, len(self.deposit_map), 0)
        self.frames_done = index + 1
        for stage, seconds in t.items():
            self.stage_seconds[stage].append(seconds)
        return FrameResult(index, len(points), len(cloud), n_mineral, t)

    def _sample_confidence(self, frame, projector, points, cloud, kept, index) -> None:
        """Fig. 5a data: c of a subsample of projected points and whether the point is truly
        mineral (ground-truth label image when the recording has one, else the label L)."""
        if len(cloud) == 0:
            return
        rng = np.random.default_rng([index, 5])
        pick = rng.choice(len(cloud), size=min(CONFIDENCE_SAMPLES_PER_FRAME, len(cloud)), replace=False)
        if frame.image.labels is not None:
            _, pix, _ = projector.project(points[kept[pick]])
            is_mineral = frame.image.labels[pix[:, 1], pix[:, 0]] > 0
        else:
            is_mineral = cloud["L"][pick] > 0
        self.confidence_samples.append(np.stack([cloud["c"][pick].astype(np.float64), is_mineral.astype(np.float64)], axis=1))

    # -- model and plan ---------------------------------------------------------------------------
    def polygons(self) -> list[Polygon]:
        t0 = time.perf_counter()
        polys = model_boxes(self.deposit_map.iter_boxes(min_points=self.config.model.min_points), self.config.model)
        self.stage_seconds["model"].append(time.perf_counter() - t0)
        if self.trace.polygons:
            self.trace.polygons[-1] = len(polys)
        return polys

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

    # -- checkpoint ---------------------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        """Everything needed to continue after frame `frames_done - 1`, as flat arrays."""
        self.world_map._compact()
        return {
            "deposit_map": np.frombuffer(self.deposit_map.to_bytes(), np.uint8),
            "world_keys": self.world_map.keys,
            "counters": np.array([self.frames_done, self.raw_mineral_points, self.raw_semantic_bytes], np.int64),
            "confidence": self.confidence_table(),
            **{f"trace_{k}": v for k, v in self.trace.as_arrays().items()},
        }

    def restore(self, state: dict[str, np.ndarray]) -> None:
        self.deposit_map = DepositMap.from_bytes(state["deposit_map"].tobytes(), self.config.track)
        self.world_map.keys = state["world_keys"].astype(np.int64)
        self.world_map._pending = []
        self.frames_done, self.raw_mineral_points, self.raw_semantic_bytes = (int(v) for v in state["counters"])
        self.confidence_samples = [state["confidence"]] if len(state["confidence"]) else []
        self.trace = CondensationTrace(*(state[f"trace_{k}"].tolist() for k in ("frame", "raw_mineral_points", "deposits", "polygons")))


# -- conversion to the wire schema ---------------------------------------------------------------
def to_schema(graph: PlanGraph, pipeline: ExplorerPipeline) -> tuple[msg.SceneGraph, list[msg.InspectionPolygon]]:
    """Plan's scene graph -> the schema's SceneGraph and its polygons (one per deposit node;
    `part` = plane index within a split Track box). Priority rank 0 = inspect first."""
    boxes = {b.box_id: b for b in pipeline.deposit_map.iter_boxes()}
    polygons: list[msg.InspectionPolygon] = []
    deposits: list[msg.DepositNode] = []
    for node in graph.deposits:
        p = node.polygon
        mineral = pipeline.mineral_of(node.label)
        poly = msg.InspectionPolygon(
            deposit_id=node.deposit_id, part=p.plane_index, mineral=mineral, corners=p.corners, normal=p.normal / np.linalg.norm(p.normal),
            centroid=p.centroid, area_m2=p.area, n_points=p.n_points, inlier_ratio=min(max(p.inlier_ratio, 0.0), 1.0),
            bbox_min=p.bbox_min, bbox_max=p.bbox_max, area_id=node.area_id,
        )
        box = boxes.get(node.box_id)
        box_msg = msg.DepositBox(
            bbox_min=box.aabb_min if box is not None else p.bbox_min, bbox_max=box.aabb_max if box is not None else p.bbox_max,
            n_points=box.n_points if box is not None else p.n_points, n_observations=box.n_observations if box is not None else 0,
        )
        polygons.append(poly)
        deposits.append(msg.DepositNode(deposit_id=node.deposit_id, mineral=mineral, area_id=node.area_id, box=box_msg, polygons=[poly]))
    areas = [
        msg.AreaNode(
            area_id=a.area_id, deposit_ids=list(a.deposit_ids), centroid=a.centroid, extent=np.asarray(a.extent_max) - np.asarray(a.extent_min),
            density=a.density, priority_rank=a.priority - 1, assigned_inspector=a.inspector,
        )
        for a in graph.areas
    ]
    mine = msg.MineNode(mine_id=graph.mine.mine_id, bbox_min=graph.mine.extent_min, bbox_max=graph.mine.extent_max)
    return msg.SceneGraph(mine=mine, areas=areas, deposits=deposits), polygons
