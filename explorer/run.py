"""`explorer run`: the whole Explorer pipeline offline, from a recording (any format
`explorer.datasets.detect` knows) to the handover bundle, with a progress bar, checkpoints and
resume. A run that maps nothing fails without writing a map; one whose input is damaged maps
the frames before the damage and says where it stopped (`explorer.run_outcome`).

Outputs in OUT/: handover.msgpack (the HandoverBundle), handover.json (same, arrays as lists),
map.pcd (accumulated map), chunks/ (its tiles, as the handover serves them), semantic_map.pcd (mineral points of every deposit with confidence,
label and deposit id), config.yaml (as used), fig5.npz (the data of the paper's Fig. 5 panels),
stats.json (per-stage time per frame, counts,
bytes of the raw semantic cloud vs the bundle), miss_trace.json (on a simulated recording: how far
each ground-truth deposit got, for `explorer evaluate`'s reasons; `explorer.miss_trace`), checkpoint/ (the incremental checkpoint folder,
removed when the run ends).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from explorer import map_checkpoint
from explorer.config import MissionConfig, dump_config
from explorer.handover.bundle import make_bundle, store_map_tiles
from explorer.handover.chunk_store import ChunkStore
from explorer.inputs import InputError, make_segmenter, resolve_input
from explorer.map_checkpoint import CHECKPOINT_DIR, config_digest
from explorer.miss_trace import MissTrace
from explorer.pipeline import Mapping, Perception, PipelineError, to_schema
from explorer.track.lidar_odometry import OdometryError, odometry_frames
from schema import codec
from schema.messages import HandoverBundle

log = logging.getLogger(__name__)


# The offline run's errors are its inputs' (a recording, ground truth, a model, a checkpoint it
# can continue): one class, so the CLI turns each into a one-line message.
RunError = InputError


def run_offline(
    input_path: Path, out: Path, config: MissionConfig, progress: bool = True, say=log.info
) -> dict[str, Any]:
    """Run the pipeline over a recording, resuming from OUT/checkpoint/ when present. say: where
    the run's first line (the odometry it uses) goes."""
    from tqdm import tqdm

    from explorer.datasets.recording import open_recording
    from explorer.run_outcome import SkipLog, check_mapped

    bag, truth = resolve_input(input_path)
    out.mkdir(parents=True, exist_ok=True)
    dump_config(config, out / "config.yaml")
    segmenter = make_segmenter(config, truth)
    perception = Perception(config, segmenter, trace_truth=truth is not None)
    mapping = Mapping(config, config.nodes.map_voxel_m)
    trace = _miss_trace(config, truth, mapping) if truth is not None else None
    digest = config_digest(config)
    checkpoint = out / CHECKPOINT_DIR
    try:
        errors = map_checkpoint.load(checkpoint, mapping, digest)
    except map_checkpoint.CheckpointError as exc:
        raise RunError(str(exc)) from exc
    resumed_at = mapping.frames_done if errors is not None else None
    mapping.segmenter = perception.segmenter_description
    errors = errors or {}
    every = config.track.checkpoint_every_frames
    saves = bytes_written = 0
    skips, placed, seen = SkipLog(), 0, 0
    t_start = time.perf_counter()
    geometry_only = 0
    with open_recording(bag, config) as dataset:
        try:
            scans, odometry_source, odometry_counts = odometry_frames(dataset, config, say)
        except OdometryError as exc:
            raise RunError(str(exc)) from exc
        if config.locate.unpaired_scans == "drop":
            scans = (f for f in scans if f.image is not None)
        frames = tqdm(
            scans,
            desc=f"explorer run ({getattr(segmenter, 'name', type(segmenter).__name__)})",
            unit="frame",
            disable=not progress,
        )
        # Scans are counted over every scan (the map's frame count, checkpoints), images over the
        # paired ones only: the segmenter's per-image draws (the oracle's) and so the labels are
        # those of the paired images whatever scans come between them.
        image_index = -1
        for index, frame in enumerate(frames):
            image_index += int(frame.image is not None)
            seen = index + 1
            if index < mapping.frames_done:
                continue  # done before the checkpoint
            try:
                if frame.image is None:  # no image paired with this scan: geometry, no labels
                    scan = perception.geometry_only(frame, index)
                else:
                    scan = dataclasses.replace(perception.perceive(frame, image_index), index=index)
                result = mapping.integrate(scan)
                placed += 1
                geometry_only += int(frame.image is None)
                if trace is not None and scan.truth is not None:
                    trace.add(scan.truth, scan.cloud["S"], result.observed)
            except (PipelineError, ValueError) as exc:
                errors[type(exc).__name__] = errors.get(type(exc).__name__, 0) + 1
                mapping.frames_done = index + 1
                skips.skipped(index, exc)
            if mapping.frames_done % every == 0:
                written = map_checkpoint.save(checkpoint, mapping, digest, errors)
                saves, bytes_written = saves + 1, bytes_written + written.bytes_written
        sync = dataset.sync_stats
        try:  # no scan placed: no result to write (and no checkpoint to resume)
            lidar_refused = odometry_counts.refused if odometry_source == "lidar" else None
            check_mapped(len(mapping.world_map.points()), placed, seen, skips, dataset, input_path.name, lidar_refused)
        except RunError:
            shutil.rmtree(checkpoint, ignore_errors=True)
            raise
        damage = dataset.damage
    polygons = mapping.polygons()
    graph = mapping.scene_graph(polygons, mine_id=bag.parent.name if bag.name == "bag" else bag.name)
    scene_graph, inspection_polygons = to_schema(graph, mapping)
    tiles = store_map_tiles(mapping.world_map.points(), config.handover, ChunkStore(out / "chunks"))
    alignment = run_alignment(config, mapping.world_map.points())
    bundle = make_bundle(
        1,
        config.mission_id,
        config.robot_id,
        time.time_ns(),
        scene_graph,
        inspection_polygons,
        tiles,
        config.handover,
        alignment=alignment,
    )
    stats = write_outputs(out, mapping, bundle, polygons)
    if trace is not None:
        deposit_of_box = {m: p.deposit_id for p in polygons for m in p.member_box_ids}
        traced = trace.to_dict(mapping.deposit_map.resolve, deposit_of_box)
        traced["from_frame"] = resumed_at or 0  # a resumed run traces the frames after its checkpoint only
        (out / "miss_trace.json").write_text(json.dumps(traced, indent=1))
    stats.update(
        {
            "segmenter": getattr(segmenter, "name", type(segmenter).__name__),
            "input": str(bag),
            "frames": mapping.frames_done,
            "input_format": getattr(dataset, "kind", None),
            "input_damage": damage,
            "resumed_at_frame": resumed_at,
            "frame_errors": errors,
            "sync": vars(sync) if sync is not None else None,
            "wall_s": time.perf_counter() - t_start,
            "checkpoint": {"saves": saves, "bytes_written": bytes_written},
            "relocalise": dataclasses.asdict(mapping.relocalisation),
            "odometry": {"source": odometry_source, **dataclasses.asdict(odometry_counts)},
            # Scans this run put into the map, and of them those without a paired image.
            "scans_integrated": placed,
            "geometry_only_scans": geometry_only,
            "alignment": bundle.alignment.model_dump(mode="json") if bundle.alignment else None,
        }
    )
    (out / "stats.json").write_text(json.dumps(stats, indent=1))
    shutil.rmtree(checkpoint, ignore_errors=True)
    return stats


def run_alignment(config: MissionConfig, map_odom: np.ndarray):
    """The bundle's FrameAlignment (explorer/fleet/align.py): the surveyed world_from_odom, or this
    map registered to the reference Explorer's, read from its run folder (`align.reference_run`:
    its map.pcd, odometry frame, put in the mission frame by its own bundle's alignment)."""
    from explorer.fleet.align import explorer_alignment, frame_alignment

    reference = None
    if not config.align.surveyed and config.align.reference_run:
        from explorer.pcd import read_pcd

        folder = Path(config.align.reference_run)
        ref_bundle = codec.decode_as((folder / "handover.msgpack").read_bytes(), HandoverBundle)
        fields = read_pcd(folder / "map.pcd")
        reference = np.column_stack([fields["x"], fields["y"], fields["z"]]).astype(np.float64)
        if ref_bundle.alignment is not None:
            if ref_bundle.alignment.status == "refused":
                raise RunError(f"{folder}: the reference Explorer's own alignment was refused")
            T = np.asarray(ref_bundle.alignment.world_from_odom, np.float64)
            reference = reference @ T[:3, :3].T + T[:3, 3]
    result = explorer_alignment(config.align, map_odom, reference)
    if result.status == "refused":
        log.warning("alignment refused (%s): %s", result.reason, result.detail)
    return frame_alignment(result, config.align.reference_explorer)


def _miss_trace(config: MissionConfig, truth: Path, mapping: Mapping) -> MissTrace:
    """The trace of a simulated recording: each ground-truth deposit's label is its mineral's prompt."""
    from explorer.datasets.ground_truth import load_ground_truth

    labels = {mapping.mineral_of(p): p for p in range(len(mapping.prompts), 0, -1)}  # the first prompt wins
    classes = load_ground_truth(truth).classes
    return MissTrace({d: labels.get(m, 0) for d, m in classes.items()}, config.track.min_instance_points)


def write_outputs(out: Path, mapping: Mapping, bundle: HandoverBundle, polygons) -> dict[str, Any]:
    from explorer.pcd import write_pcd

    blob = codec.encode(
        bundle,
        mission_id=bundle.mission_id,
        sender=bundle.explorer_id,
        seq=bundle.bundle_version,
        stamp_ns=bundle.created_ns,
    )
    (out / "handover.msgpack").write_bytes(blob)
    (out / "handover.json").write_text(bundle.model_dump_json(indent=1))
    world = mapping.world_map.points()
    map_bytes = write_pcd(out / "map.pcd", {"x": world[:, 0], "y": world[:, 1], "z": world[:, 2]})
    boxes = list(mapping.deposit_map.iter_boxes())
    if boxes:
        pts = np.concatenate([b.points for b in boxes])
        conf = np.concatenate([b.confidence for b in boxes]).astype(np.float32)
        label = np.concatenate([np.full(b.n_points, b.label, np.int32) for b in boxes])
        # The deposit id the bundle uses: a vein joined from fragments is its smallest member's.
        deposit_of = {m: p.deposit_id for p in polygons for m in p.member_box_ids}
        deposit = np.concatenate([np.full(b.n_points, deposit_of.get(b.box_id, b.box_id), np.int32) for b in boxes])
    else:
        pts, conf, label, deposit = (
            np.zeros((0, 3), np.float32),
            np.zeros(0, np.float32),
            np.zeros(0, np.int32),
            np.zeros(0, np.int32),
        )
    write_pcd(
        out / "semantic_map.pcd",
        {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "confidence": conf, "label": label, "deposit": deposit},
    )
    np.savez(
        out / "fig5.npz",
        confidence_counts=mapping.confidence_counts,
        polygon_area=np.array([p.area for p in polygons]),
        deposit_points=np.array([p.n_points / max(p.inlier_ratio, 1e-12) for p in polygons]),
        inlier_ratio=np.array([p.inlier_ratio for p in polygons]),
        **{f"trace_{k}": v for k, v in mapping.trace.as_arrays().items()},
    )
    per_frame = {stage: times.summary() for stage, times in mapping.stage_seconds.items()}
    graph_bytes = len(
        codec.encode(
            bundle.model_copy(update={"tiles": []}),
            mission_id=bundle.mission_id,
            sender=bundle.explorer_id,
            seq=0,
            stamp_ns=0,
        )
    )
    return {
        "stage_time": per_frame,
        "counts": {
            "boxes": len(boxes),
            "polygons": len(polygons),
            "areas": len(bundle.scene_graph.areas),
            "map_points": len(world),
            "map_tiles": len(bundle.tiles),
            "raw_mineral_points": mapping.raw_mineral_points,
        },
        # What Track's cost bounds did over the mission (instances capped, points clustered on voxels).
        "track_bounds": dataclasses.asdict(mapping.deposit_map.cluster_stats),
        "bytes": {
            "raw_semantic_cloud": mapping.raw_semantic_bytes,
            "raw_mineral_points": mapping.raw_mineral_bytes,
            "bundle": len(blob),
            "bundle_without_tiles": graph_bytes,
            "map_pcd": map_bytes,
            "map_tiles": sum(t.n_bytes for t in bundle.tiles),
            "map_raw_float32": 12 * len(world),
            "raw_over_bundle": mapping.raw_semantic_bytes / max(graph_bytes, 1),
            "mineral_over_bundle": mapping.raw_mineral_bytes / max(graph_bytes, 1),
        },
    }
