"""The Explorer pipeline in two halves: `Perception` (See + Locate per frame, the `perceive`
node's work) and `Mapping` (Track per frame, Model + Plan on demand, the `map` node's work),
and the conversion of their results into schema messages.

Neither holds files or transport; `explorer/run.py` (offline, both halves in one process) and
the nodes drive them. Mapping's whole state round-trips through `state()` / `restore()` (or in
parts: `core_state()`, the world map's tiles, shards of deposit boxes, which
`explorer/map_checkpoint.py` writes incrementally) so a killed run resumes from its last
checkpoint with the same result. Nothing in Mapping grows with the number of scans, only with
the mapped surface and the deposits (docs/architecture.md, "Map-node state and checkpoint").
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from explorer.config import MissionConfig
from explorer.frames import SensorFrame
from explorer.locate.project import AUGMENTED_CLOUD_DTYPE, LidarProjector, transform_points
from explorer.map_stats import (
    CONFIDENCE_BINS,
    CondensationTrace,
    confidence_counts,
    histogram_from_counts,
)
from explorer.message_memo import MessageMemo, array_key, floats_key
from explorer.miss_trace import FrameTruth, frame_truth
from explorer.model.incremental import IncrementalModel
from explorer.model.polygon import Polygon
from explorer.plan.graph import SceneGraph as PlanGraph
from explorer.plan.graph import build_scene_graph
from explorer.see.labels import instance_map, label_map
from explorer.track.mapper import DepositMap, IntegrateResult
from explorer.track.relocalise import RevisitDetector, register_scan
from explorer.voxel_map import TiledVoxelMap, VoxelMapError
from schema import messages as msg

VoxelMap = TiledVoxelMap  # the world map; kept under its old name for callers

# Per-point confidence samples drawn per frame for the Fig. 5a histogram (a uniform subsample;
# Mapping adds them to fixed-size counts, so the number kept does not grow with the mission).
CONFIDENCE_SAMPLES_PER_FRAME = 2000


class StageTimes:
    """Wall time of one pipeline stage over a mission in fixed memory: count, sum and maximum,
    and a histogram over log-spaced bins (BINS_PER_DECADE per decade from 1 us to 1000 s, so a
    quantile is known to within half a bin, about 3 %) for the median and p95."""

    LOW_S, DECADES, BINS_PER_DECADE = 1e-6, 9, 40

    def __init__(self) -> None:
        self.n = 0
        self.total_s = 0.0
        self.max_s = 0.0
        self.counts = np.zeros(self.DECADES * self.BINS_PER_DECADE, np.int64)

    def add(self, seconds: float) -> None:
        s = max(float(seconds), 0.0)
        self.n += 1
        self.total_s += s
        self.max_s = max(self.max_s, s)
        b = int(np.floor(np.log10(max(s, self.LOW_S) / self.LOW_S) * self.BINS_PER_DECADE))
        self.counts[min(max(b, 0), len(self.counts) - 1)] += 1

    def mean(self) -> float:
        return self.total_s / self.n if self.n else float("nan")

    def quantile(self, q: float) -> float:
        """Seconds at quantile q in [0, 1]: the geometric centre of the bin holding it."""
        if not self.n:
            return float("nan")
        b = int(np.searchsorted(np.cumsum(self.counts), q * self.n, side="left"))
        b = min(b, len(self.counts) - 1)
        return min(self.LOW_S * 10 ** ((b + 0.5) / self.BINS_PER_DECADE), self.max_s)

    def copy(self) -> StageTimes:
        other = StageTimes()
        other.n, other.total_s, other.max_s, other.counts = self.n, self.total_s, self.max_s, self.counts.copy()
        return other

    def since(self, earlier: StageTimes) -> StageTimes:
        """The times added after `earlier` (a `copy()` of this one taken then): a window's
        count, sum and histogram (its max is the whole mission's)."""
        window = self.copy()
        window.n -= earlier.n
        window.total_s -= earlier.total_s
        window.counts -= earlier.counts
        return window

    def summary(self) -> dict[str, float | int]:
        return {
            "mean_ms": 1e3 * self.mean(),
            "median_ms": 1e3 * self.quantile(0.5),
            "p95_ms": 1e3 * self.quantile(0.95),
            "max_ms": 1e3 * self.max_s,
            "n": self.n,
        }


class PipelineError(ValueError):
    """A frame the pipeline cannot use (missing pose or extrinsic, wrong image size, ...)."""


def check_transform(T: np.ndarray, what: str, tol: float = 1e-6) -> None:
    """Raise PipelineError unless T is a finite (4, 4) rigid transform (orthonormal rotation,
    determinant +1, last row 0 0 0 1)."""
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise PipelineError(f"{what} must be a finite (4, 4) transform, got shape {T.shape}")
    R = T[:3, :3]
    if (
        not np.allclose(T[3], [0, 0, 0, 1], atol=tol)
        or not np.allclose(R.T @ R, np.eye(3), atol=tol)
        or np.linalg.det(R) < 0
    ):
        raise PipelineError(f"{what} is not a rigid transform")


@dataclass
class PerceivedScan:
    """One scan after See + Locate. cloud: (N,) AUGMENTED_CLOUD_DTYPE, lidar frame, every finite
    point of the scan; points outside the image keep L = S = 0, c = 0, rgb = 0.
    confidence_samples: (n, 2) float64 (c, is_mineral) for the Fig. 5a histogram.
    truth: the segmentation laid over the ground-truth label image (`Perception.trace_truth`
    on a simulated recording), else None."""

    index: int
    stamp_ns: int
    T_world_lidar: np.ndarray
    cloud: np.ndarray
    in_image: np.ndarray  # (N,) bool: the point projected into the image
    confidence_samples: np.ndarray
    seconds: dict[str, float]
    truth: FrameTruth | None = None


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
    draws the same imperfections. trace_truth: lay each frame's labels and instances over its
    ground-truth label image when it has one (`PerceivedScan.truth`, for `explorer.miss_trace`)."""

    def __init__(self, config: MissionConfig, segmenter: Any, trace_truth: bool = False):
        self.config = config
        self.segmenter = segmenter
        self.trace_truth = trace_truth
        # Named in every message and output downstream (schema `segmenter`): oracle or model.
        self.segmenter_description = str(
            getattr(segmenter, "description", getattr(segmenter, "name", type(segmenter).__name__))
        )
        self.prompts = list(config.see.prompts)
        if not self.prompts:
            raise PipelineError("at least one prompt is needed")
        self._projectors: dict[tuple, LidarProjector] = {}

    def _projector(self, frame: SensorFrame) -> LidarProjector:
        cam = frame.image.camera
        key = (
            cam.width,
            cam.height,
            cam.K.tobytes(),
            cam.distortion_model,
            cam.distortion.tobytes(),
            np.asarray(frame.T_camera_lidar).tobytes(),
        )
        if key not in self._projectors:
            self._projectors[key] = LidarProjector(cam, frame.T_camera_lidar, self.config.locate)
        return self._projectors[key]

    def segment(self, frame: SensorFrame, index: int) -> np.ndarray:
        image = frame.image.image
        if getattr(self.segmenter, "name", "") == "oracle":
            if frame.image.labels is None:
                raise PipelineError(
                    "the oracle segmenter needs ground-truth label images; this recording has none (use --segmenter clipseg)"
                )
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
            raise PipelineError(
                f"frame {index}: image {frame.image.image.shape} {frame.image.image.dtype} contradicts the calibration {cam.height}x{cam.width}x3 uint8"
            )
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
        truth = None
        if self.trace_truth and frame.image.labels is not None:
            truth = frame_truth(frame.image.labels, labels, instances, len(self.prompts))
        return PerceivedScan(
            index, frame.cloud.stamp_ns, np.asarray(frame.T_world_lidar, np.float64), full, in_image, samples, t, truth
        )

    def geometry_only(self, frame: SensorFrame, index: int) -> PerceivedScan:
        """A frame that is not segmented (online, between keyframes): the scan's points for the
        geometry map, with no semantics (L = S = 0, c = 0, in_image False), no See, no Locate.
        Raises PipelineError for a frame the map cannot use (no pose, broken points)."""
        if frame.T_world_lidar is None:
            raise PipelineError(f"frame {index}: no odometry pose at the scan's stamp")
        check_transform(frame.T_world_lidar, f"frame {index}: T_world_lidar")
        points = np.asarray(frame.cloud.points, dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 3:
            raise PipelineError(f"frame {index}: LiDAR points must be (N, 3), got {points.shape}")
        points = points[np.all(np.isfinite(points), axis=1)]
        cloud = np.zeros(len(points), dtype=AUGMENTED_CLOUD_DTYPE)
        cloud["x"], cloud["y"], cloud["z"] = points[:, 0], points[:, 1], points[:, 2]
        return PerceivedScan(
            index,
            frame.cloud.stamp_ns,
            np.asarray(frame.T_world_lidar, np.float64),
            cloud,
            np.zeros(len(points), bool),
            np.zeros((0, 2)),
            {},
        )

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


@dataclass
class RelocaliseCounts:
    """Over the mission: scans found to be revisits, registrations accepted and rejected, the
    last accepted correction's size (m) and the last registration's translation constraint."""

    revisit_scans: int = 0
    accepted: int = 0
    rejected: int = 0
    last_step_m: float = 0.0
    last_constraint: float = 0.0

    def as_tuple(self) -> tuple[float, ...]:
        return (self.revisit_scans, self.accepted, self.rejected, self.last_step_m, self.last_constraint)

    @classmethod
    def from_tuple(cls, values) -> RelocaliseCounts:
        if values is None:
            return cls()
        v = np.asarray(values, np.float64).reshape(5)
        return cls(int(v[0]), int(v[1]), int(v[2]), float(v[3]), float(v[4]))


class Mapping:
    """Track + the accumulated map + Model + Plan (the `map` node's work). Its whole state
    round-trips through `state()` / `restore()`."""

    def __init__(self, config: MissionConfig, map_voxel_m: float = 0.05):
        self.config = config
        self.prompts = list(config.see.prompts)
        self.segmenter = ""  # what made the labels of the scans integrated (its driver sets it)
        self.deposit_map = DepositMap(config.track)
        self.world_map = TiledVoxelMap(map_voxel_m, config.handover.tile_size_m)
        # Re-localisation on revisits: world-from-odometry correction (4, 4), applied to every
        # scan's pose before anything of it enters the maps, and where the sensor has been.
        self.pose_correction = np.eye(4)
        self.revisits = RevisitDetector(config.relocalise)
        self.relocalisation = RelocaliseCounts()
        self.model = IncrementalModel(config.model)
        self.trace = CondensationTrace()
        self.frames_done = 0
        self.raw_mineral_points = 0
        self.raw_semantic_points = 0
        # Fig. 5a: (CONFIDENCE_BINS, 2) int64 counts of the frames' samples, column 0 rock, 1 mineral.
        self.confidence_counts = np.zeros((CONFIDENCE_BINS, 2), np.int64)
        self.stage_seconds: dict[str, StageTimes] = defaultdict(StageTimes)  # not checkpointed (wall time)
        # Box id -> revision, bumped whenever Track changes the box: what an incremental
        # checkpoint compares to know which box shards to rewrite.
        self.box_revisions: dict[int, int] = {}
        # Serial of the checkpoint this object last wrote or restored (explorer.map_checkpoint):
        # a save writes only what changed since that one.
        self.checkpoint_serial: int | None = None
        # (folder, manifest file stamp, manifest) of the last save, so the next need not parse it
        self.checkpoint_written: tuple | None = None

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
        self._validate(scan)
        return self._world_keys(scan)

    def _validate(self, scan: PerceivedScan) -> None:
        cloud = scan.cloud
        if not isinstance(cloud, np.ndarray) or cloud.dtype != AUGMENTED_CLOUD_DTYPE or cloud.ndim != 1:
            raise PipelineError(f"scan {scan.index}: cloud must be a 1-D AUGMENTED_CLOUD_DTYPE array")
        if np.shape(scan.in_image) != cloud.shape:
            raise PipelineError(
                f"scan {scan.index}: in_image has {np.shape(scan.in_image)} entries for {cloud.shape} points"
            )
        check_transform(scan.T_world_lidar, f"scan {scan.index}: T_world_lidar")
        xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1)
        bad = int(np.count_nonzero(~np.all(np.isfinite(xyz), axis=1)))
        if bad:
            raise PipelineError(f"scan {scan.index}: {bad} of {len(cloud)} points are NaN or inf")
        if not np.all(np.isfinite(cloud["c"])) or np.any(cloud["c"] < 0) or np.any(cloud["c"] > 1):
            raise PipelineError(f"scan {scan.index}: confidence outside [0, 1]")
        if len(cloud) and (cloud["L"].min() < 0 or cloud["L"].max() > len(self.prompts)):
            raise PipelineError(
                f"scan {scan.index}: labels must be in 0..{len(self.prompts)} (one per prompt), got {cloud['L'].min()}..{cloud['L'].max()}"
            )
        if len(cloud) and cloud["S"].min() < 0:
            raise PipelineError(f"scan {scan.index}: negative instance id")
        samples = np.asarray(scan.confidence_samples)
        if samples.size and (samples.ndim != 2 or samples.shape[1] != 2 or not np.all(np.isfinite(samples))):
            raise PipelineError(
                f"scan {scan.index}: confidence samples must be finite (n, 2) rows (c, is_mineral), got {samples.shape}"
            )

    def _world_keys(self, scan: PerceivedScan) -> np.ndarray:
        xyz = np.stack([scan.cloud["x"], scan.cloud["y"], scan.cloud["z"]], axis=1)
        try:
            return self.world_map.voxel_keys(transform_points(scan.T_world_lidar, xyz))
        except VoxelMapError as exc:
            raise PipelineError(f"scan {scan.index}: {exc}") from exc

    def integrate(self, scan: PerceivedScan) -> IntegrateResult:
        """Add one scan; returns what Track did with it. Raises PipelineError (map unchanged)
        for a scan that fails check_scan. The scan's pose is the odometry's, corrected where a
        revisit re-localised it (`relocalise`)."""
        self._validate(scan)
        t0 = time.perf_counter()
        undo = (self.revisits.mark(), self.pose_correction, replace(self.relocalisation))
        scan = self._relocalised(scan)
        self.stage_seconds["relocalise"].add(time.perf_counter() - t0)
        try:
            keys = self._world_keys(scan)
        except PipelineError:  # the map is unchanged, and so is where the sensor has been
            self.revisits.rewind(undo[0])
            self.pose_correction, self.relocalisation = undo[1], undo[2]
            raise
        t0 = time.perf_counter()
        samples = np.asarray(scan.confidence_samples, np.float64).reshape(-1, 2)
        counts = confidence_counts(np.clip(samples[:, 0], 0.0, 1.0), samples[:, 1] > 0.5)  # before any change
        result = self.deposit_map.add_cloud(scan.cloud, scan.T_world_lidar, scan.stamp_ns)
        self.world_map.add_keys(keys)
        self.stage_seconds["track"].add(time.perf_counter() - t0)
        for box_id in (*result.created, *result.updated):
            self.box_revisions[box_id] = self.box_revisions.get(box_id, 0) + 1
        for box_id in result.absorbed:
            self.box_revisions.pop(box_id, None)
        self.raw_mineral_points += int(np.count_nonzero(scan.cloud["L"] > 0))
        self.raw_semantic_points += int(np.count_nonzero(scan.in_image))
        self.confidence_counts += counts
        # Polygons as of the latest Model run, carried forward (Model runs only at publishes).
        self.trace.append(
            scan.index,
            self.raw_mineral_points,
            len(self.deposit_map),
            self.trace.polygons[-1] if len(self.trace) else 0,
        )
        self.frames_done = scan.index + 1
        for stage, seconds in scan.seconds.items():
            self.stage_seconds[stage].add(seconds)
        return result

    def _relocalised(self, scan: PerceivedScan) -> PerceivedScan:
        """The scan with its pose corrected: by the last accepted registration, and on a revisit
        registered to the map there (explorer/track/relocalise.py)."""
        cfg = self.config.relocalise
        if not cfg.enabled:
            return scan
        T = self.pose_correction @ scan.T_world_lidar
        position = T[:3, 3]
        self.revisits.advance(position, scan.T_world_lidar[:3, 3])
        if self.revisits.is_revisit(position):
            self.relocalisation.revisit_scans += 1
            if not self.revisits.registration_due():
                return replace(scan, T_world_lidar=T)
            lo, hi = position - cfg.map_radius_m, position + cfg.map_radius_m
            xyz = np.stack([scan.cloud["x"], scan.cloud["y"], scan.cloud["z"]], axis=1)
            got = register_scan(xyz, T, self.world_map.points_in_aabb(lo, hi), cfg)
            self.revisits.registered(got)
            self.relocalisation.last_constraint = got.constraint
            if got.accepted:
                self.relocalisation.accepted += 1
                self.relocalisation.last_step_m = float(np.linalg.norm(got.T_world_lidar[:3, 3] - position))
                T = got.T_world_lidar
                self.pose_correction = T @ np.linalg.inv(scan.T_world_lidar)
            else:
                self.relocalisation.rejected += 1
        else:
            self.revisits.left_revisit()
        return replace(scan, T_world_lidar=T)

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
        self.stage_seconds["model"].add(time.perf_counter() - t0)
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
        self.stage_seconds["plan"].add(time.perf_counter() - t0)
        return graph

    def mineral_of(self, label: int) -> str:
        """Class name of label p: the prompt's mineral class where the table knows it, else the prompt."""
        prompt = self.prompts[label - 1]
        return self.config.see.prompt_classes.get(prompt, prompt)

    def confidence_histogram(self, tau: float, bins: int = 50) -> dict[str, Any]:
        """Fig. 5a of the frames integrated so far (`map_stats.histogram_from_counts`)."""
        return histogram_from_counts(self.confidence_counts, tau, bins)

    # --- state ----------------------------------------------------------------------------
    # Three parts, so a checkpoint can write each only when it changed: the core (counters,
    # Fig. 5 data, box revisions, the deposit map's map-wide fields; bounded), the world map's
    # tiles, and the deposit boxes (any grouping of box ids into shards).
    def core_state(self) -> dict[str, np.ndarray]:
        """Everything but the world map's tiles and the deposit boxes, as flat arrays; its size
        is fixed apart from the box revisions (16 bytes per box) and the merge record."""
        revisions = sorted(self.box_revisions.items())
        return {
            "counters": np.array([self.frames_done, self.raw_mineral_points, self.raw_semantic_points], np.int64),
            "segmenter": np.array(self.segmenter),
            "confidence_counts": self.confidence_counts.copy(),
            "box_revisions": np.array(revisions, np.int64).reshape(-1, 2),
            **{f"trace_{k}": v for k, v in self.trace.to_arrays().items()},
            **{f"dm_{k}": v for k, v in self.deposit_map.to_arrays(box_ids=()).items()},
            "pose_correction": self.pose_correction.copy(),
            "relocalise_counts": np.array(self.relocalisation.as_tuple(), np.float64),
            **{f"revisit_{k}": v for k, v in self.revisits.to_arrays().items()},
        }

    def box_arrays(self, box_ids: Iterable[int] | None = None) -> dict[str, np.ndarray]:
        """The deposit boxes `box_ids` (None: all) as `DepositMap.to_arrays` arrays."""
        return self.deposit_map.to_arrays(box_ids=box_ids)

    def state(self) -> dict[str, np.ndarray]:
        """Everything needed to continue after frame `frames_done - 1`, as flat arrays."""
        tiles = self.world_map.tiles()
        keys = [self.world_map.tile_keys(t) for t in tiles]
        return {
            **self.core_state(),
            "world_keys": np.concatenate(keys) if keys else np.zeros(0, np.int64),
            "world_tiles": np.array(
                [(*t, self.world_map.revisions[t], len(k)) for t, k in zip(tiles, keys, strict=True)], np.int64
            ).reshape(-1, 5),
            **{f"boxes_{k}": v for k, v in self.box_arrays().items()},
        }

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Inverse of `state()`."""
        rows = np.asarray(state["world_tiles"], np.int64).reshape(-1, 5)
        bounds = np.r_[0, np.cumsum(rows[:, 4])]
        keys = np.asarray(state["world_keys"], np.int64)
        tiles = [
            ((int(i), int(j), int(k)), keys[bounds[n] : bounds[n + 1]], int(r))
            for n, (i, j, k, r, _) in enumerate(rows)
        ]
        self.restore_parts(state, tiles, [{k[len("boxes_") :]: v for k, v in state.items() if k.startswith("boxes_")}])

    def restore_parts(
        self,
        core: dict[str, np.ndarray],
        tiles: Iterable[tuple[tuple[int, int, int], np.ndarray, int]],
        box_shards: Iterable[dict[str, np.ndarray]],
    ) -> None:
        """Restore from `core_state()`, the world map's tiles as (tile, (n,) int64 sorted keys,
        revision) and the deposit boxes in any number of `box_arrays` shards. PipelineError when
        the parts do not fit together (the mapping is then unchanged)."""
        deposit_map = DepositMap.from_arrays(
            {k[len("dm_") :]: v for k, v in core.items() if k.startswith("dm_")}, self.config.track
        )
        for shard in box_shards:
            deposit_map.add_boxes_from_arrays(shard)
        box_revisions = {int(i): int(r) for i, r in np.asarray(core["box_revisions"], np.int64).reshape(-1, 2)}
        if set(box_revisions) != set(deposit_map.boxes):
            raise PipelineError(
                f"checkpoint holds {len(deposit_map.boxes)} boxes but revisions for {len(box_revisions)}: the parts do not belong together"
            )
        tiles = list(tiles)
        world_map = TiledVoxelMap(self.world_map.voxel_m, self.world_map.tile_size_m)
        try:
            for tile, keys, revision in tiles:
                world_map.set_tile(tile, keys, revision)
        except VoxelMapError:
            # Tiled under another handover.tile_size_m: the keys are global, so re-tile them
            # (every tile starts again at revision 1).
            world_map = TiledVoxelMap(self.world_map.voxel_m, self.world_map.tile_size_m)
            try:
                world_map.add_keys(
                    np.concatenate(
                        [np.asarray(k, np.int64).reshape(-1) for _, k, _ in tiles] or [np.zeros(0, np.int64)]
                    )
                )
            except VoxelMapError as exc:
                raise PipelineError(f"checkpoint world map: {exc}") from exc
        self.deposit_map, self.world_map, self.box_revisions = deposit_map, world_map, box_revisions
        self.model = IncrementalModel(self.config.model)  # its cache described the old boxes
        self.segmenter = str(core.get("segmenter", ""))
        self.frames_done, self.raw_mineral_points, self.raw_semantic_points = (int(v) for v in core["counters"])
        self.confidence_counts = np.asarray(core["confidence_counts"], np.int64).reshape(CONFIDENCE_BINS, 2).copy()
        self.trace = CondensationTrace.from_arrays(
            {k[len("trace_") :]: v for k, v in core.items() if k.startswith("trace_")}
        )
        # A checkpoint from before re-localisation: no correction, no past positions.
        self.pose_correction = np.asarray(core.get("pose_correction", np.eye(4)), np.float64).reshape(4, 4).copy()
        self.relocalisation = RelocaliseCounts.from_tuple(core.get("relocalise_counts"))
        revisit = {k[len("revisit_") :]: v for k, v in core.items() if k.startswith("revisit_")}
        self.revisits = (
            RevisitDetector.from_arrays(revisit, self.config.relocalise)
            if revisit
            else RevisitDetector(self.config.relocalise)
        )


# -- conversion to the wire schema ---------------------------------------------------------------
def to_schema(
    graph: PlanGraph, pipeline: Mapping, memo: MessageMemo | None = None
) -> tuple[msg.SceneGraph, list[msg.InspectionPolygon]]:
    """Plan's scene graph -> the schema's SceneGraph and its polygons. One DepositNode per
    deposit (its Track box id, stable across versions), holding every polygon of it (`part` =
    plane index within a split deposit), in the graph's order. Priority rank 0 = inspect first.
    memo: optional `MessageMemo` carried between versions: every polygon and box message built
    from the same values as before is taken from it, not built and validated again (the same
    messages; they are then shared between versions and must not be modified)."""
    memo = MessageMemo() if memo is None else memo
    boxes = pipeline.deposit_map.boxes
    polygons: list[msg.InspectionPolygon] = []
    deposits: dict[int, msg.DepositNode] = {}
    for node in graph.deposits:
        p = node.polygon
        mineral = pipeline.mineral_of(node.label)
        fields = {
            "deposit_id": node.deposit_id,
            "part": node.part,
            "mineral": mineral,
            "corners": p.corners,
            "normal": p.normal / np.linalg.norm(p.normal),
            "centroid": p.centroid,
            "area_m2": p.area,
            "n_points": p.n_points,
            "inlier_ratio": min(max(p.inlier_ratio, 0.0), 1.0),
            "bbox_min": p.bbox_min,
            "bbox_max": p.bbox_max,
            "area_id": node.area_id,
        }
        poly = memo.get("polygon", _message_key(fields), lambda fields=fields: msg.InspectionPolygon(**fields))
        polygons.append(poly)
        if node.deposit_id in deposits:
            deposits[node.deposit_id].polygons.append(poly)
            continue
        # A vein fitted from several collinear Track boxes gets the union of its members' boxes
        # (points and observations summed: a frame that saw two of them counts twice).
        members = [boxes[i] for i in (p.member_box_ids or (node.box_id,)) if i in boxes]
        if members:
            fields = {
                "bbox_min": np.min([b.aabb_min for b in members], axis=0),
                "bbox_max": np.max([b.aabb_max for b in members], axis=0),
                "n_points": sum(b.n_points for b in members),
                "n_observations": sum(b.n_observations for b in members),
            }
        else:
            fields = {"bbox_min": p.bbox_min, "bbox_max": p.bbox_max, "n_points": p.n_points, "n_observations": 0}
        box_msg = memo.get("box", _message_key(fields), lambda fields=fields: msg.DepositBox(**fields))
        deposits[node.deposit_id] = msg.DepositNode(
            deposit_id=node.deposit_id, mineral=mineral, area_id=node.area_id, box=box_msg, polygons=[poly]
        )
    areas = [
        msg.AreaNode(
            area_id=a.area_id,
            deposit_ids=list(a.deposit_ids),
            centroid=a.centroid,
            extent=np.asarray(a.extent_max) - np.asarray(a.extent_min),
            density=a.density,
            priority_rank=a.priority - 1,
            assigned_inspector=a.inspector,
        )
        for a in graph.areas
    ]
    mine = msg.MineNode(mine_id=graph.mine.mine_id, bbox_min=graph.mine.extent_min, bbox_max=graph.mine.extent_max)
    memo.prune()
    return msg.SceneGraph(
        segmenter=pipeline.segmenter, mine=mine, areas=areas, deposits=list(deposits.values())
    ), polygons


def _message_key(fields: dict[str, Any]) -> tuple:
    """The exact values a message is built from, as a memo key (`explorer.message_memo`)."""
    key = []
    for name, value in fields.items():
        if isinstance(value, np.ndarray):
            key.append((name, array_key(value)))
        elif isinstance(value, float | np.floating):
            key.append((name, type(value).__name__, floats_key(value)))
        else:
            key.append((name, type(value).__name__, value))
    return tuple(key)
