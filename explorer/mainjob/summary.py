"""The main job's scoring and summary: the bundle the Inspector received against the ground
truth, the map node's final state (Fig. 5 data, map confidence), keyframes for the report, and
the summary table."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from explorer.config import MissionConfig
from explorer.mainjob.common import MainJobError
from explorer.mainjob.mission import _bag_scans


def segmenter_description(config: MissionConfig) -> str:
    """One honest line on what produced the confidence maps."""
    see = config.see
    if see.segmenter == "oracle":
        return (
            "oracle: the simulator's ground-truth masks degraded the way CLIPSeg errs (no learned model ran); "
            "for the real CLIPSeg export a bundle (docs/models.md) and pass --segmenter clipseg --model DIR"
        )
    weights = "?"
    try:
        from explorer.see.bundle import MODEL_JSON

        weights = json.loads((Path(see.model_dir) / MODEL_JSON).read_text()).get("weights", "?")
    except (OSError, ValueError, TypeError):
        pass
    note = " -- RANDOM weights: the scores below say nothing about the real model" if weights == "random" else ""
    return f"clipseg: ONNX bundle {see.model_dir} ({weights} weights){note}"


def restore_mapping(config: MissionConfig, state: Path):
    """The map node's final state (its checkpoint, written on stop): Fig. 5 data, the raw
    semantic cloud size and the deposit points with their confidence."""
    from explorer import map_checkpoint
    from explorer.pipeline import Mapping

    mapping = Mapping(config, config.nodes.map_voxel_m)
    folder = state / "map" / map_checkpoint.CHECKPOINT_DIR
    if map_checkpoint.load(folder, mapping, map_checkpoint.config_digest(config)) is None:
        raise MainJobError(f"the map node left no checkpoint in {state / 'map'}")
    return mapping


def map_confidence(map_xyz: np.ndarray, mapping, radius_m: float) -> np.ndarray:
    """(N,) float32 confidence per map point: that of the nearest deposit point within
    radius_m (deposit points carry c), else 0 (rock or never labelled)."""
    from scipy.spatial import cKDTree

    boxes = list(mapping.deposit_map.iter_boxes())
    out = np.zeros(len(map_xyz), np.float32)
    if not boxes or not len(map_xyz):
        return out
    pts = np.concatenate([b.points for b in boxes])
    conf = np.concatenate([b.confidence for b in boxes]).astype(np.float32)
    dist, idx = cKDTree(pts).query(map_xyz, distance_upper_bound=radius_m)
    hit = np.isfinite(dist)
    out[hit] = conf[idx[hit]]
    return out


def keyframes(recording: Path, config: MissionConfig, n: int) -> list[dict[str, Any]]:
    """n frames spread over the recording, segmented again with the mission's segmenter (same
    frame index, so the oracle draws the same imperfections as the perceive node did)."""
    from explorer.datasets.rosbag import open_recording
    from explorer.inputs import make_segmenter, resolve_input
    from explorer.pipeline import Perception

    if n <= 0:
        return []
    bag, truth = resolve_input(recording)
    perception = Perception(config, make_segmenter(config, truth))
    total = _bag_scans(bag)
    wanted = {int(i) for i in np.linspace(0, max(total - 2, 0), n).round()}
    frames = []
    with open_recording(bag, config) as dataset:
        for index, frame in enumerate(dataset.frames()):
            if index in wanted and frame.T_world_lidar is not None:
                conf = perception.segment(frame, index)
                T_world_camera = np.asarray(frame.T_world_lidar) @ np.linalg.inv(np.asarray(frame.T_camera_lidar))
                frames.append(
                    {
                        "index": index,
                        "stamp_ns": frame.image.stamp_ns,
                        "image": frame.image.image,
                        "confidence": conf,
                        "K": frame.image.camera.K,
                        "T_world_camera": T_world_camera,
                    }
                )
            if index >= max(wanted):
                break
    return frames


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:,.0f} {unit}" if unit == "B" else f"{n:,.1f} {unit}"
        n /= 1000
    return str(n)


def summarise(
    out: Path, recording: Path, config: MissionConfig, mission: dict[str, Any], gate_m: float = 1.0
) -> tuple[dict[str, Any], Any, Any, Any]:
    """Evaluate the received bundle and gather bytes, link and pose statistics (JSON-ready).
    Returns (summary, bundle, plan, mapping)."""
    from explorer.evaluate import evaluate
    from explorer.handover.bundle import content_digest
    from explorer.report import predicted_deposits, truth_deposits
    from explorer.status import read_status_file
    from schema import codec
    from schema.messages import HandoverBundle, StandoffPlan

    state, insp = out / "explorer_state", out / "inspector"
    received = HandoverBundle.model_validate_json((insp / "bundle.json").read_text())
    sent = codec.decode_as((state / "handover" / "latest_bundle.msgpack").read_bytes(), HandoverBundle)
    plan = StandoffPlan.model_validate_json((insp / "plan.json").read_text())
    mapping = restore_mapping(config, state)
    # The strict offset is measured against the Explorer's own map (docs/evaluation.md).
    surface = mapping.world_map.points()
    metrics = evaluate(predicted_deposits(received), truth_deposits(recording / "ground_truth.json"), gate_m, surface)
    # The nodes' final counters, through their typed status (an unreadable file is logged, left out).
    statuses = {p.stem: read_status_file(p) for p in sorted((state / "stats").glob("*.json"))}
    node_stats = {name: status.model_dump() for name, status in statuses.items() if status is not None}
    inspector = read_status_file(insp / "inspector_stats.json")
    inspector_stats = inspector.as_wire() if inspector is not None else {}
    graph_bytes = len(
        codec.encode(
            received.model_copy(update={"tiles": []}),
            mission_id=received.mission_id,
            sender=received.explorer_id,
            seq=0,
            stamp_ns=0,
        )
    )
    bundle_bytes = len(
        codec.encode(received, mission_id=received.mission_id, sender=received.explorer_id, seq=0, stamp_ns=0)
    )
    tiles_bytes = sum(t.n_bytes for t in received.tiles)
    map_points = sum(t.n_points for t in received.tiles)
    raw = mapping.raw_semantic_bytes
    perceive = statuses.get("perceive")
    summary = {
        "segmenter": segmenter_description(config),
        "recording": str(recording),
        "received_equals_sent": content_digest(received.scene_graph, received.polygons, received.tiles)
        == content_digest(sent.scene_graph, sent.polygons, sent.tiles)
        and received.bundle_version == sent.bundle_version,
        "bundle_version": received.bundle_version,
        "evaluation": metrics,
        "counts": {
            "scans_integrated": mapping.frames_done,
            "deposits": len(received.scene_graph.deposits),
            "polygons": len(received.polygons),
            "areas": len(received.scene_graph.areas),
            "map_points": map_points,
            "map_tiles": len(received.tiles),
        },
        "bytes": {
            "raw_semantic_cloud": raw,
            "perceive_to_map_on_wire": perceive.bytes_out if perceive is not None else None,
            "bundle_graph_and_polygons": graph_bytes,
            "bundle_with_tile_list": bundle_bytes,
            "map_tiles_compressed": tiles_bytes,
            "map_raw_float32": 12 * map_points,
            "raw_over_bundle": raw / max(graph_bytes, 1),
            "raw_over_bundle_and_map": raw / max(graph_bytes + tiles_bytes, 1),
            "map_compression": 12 * map_points / max(tiles_bytes, 1),
        },
        "link": {
            "endpoint": mission["endpoint"],
            "nodes": node_stats,
            "inspector": inspector_stats,
            "security": (
                "mutual TLS, access control by certificate name, Ed25519-signed bundles"
                if config.nodes.access_control and config.nodes.signing_key is not None
                else "none (plain TCP)"
            ),
        },
        "seconds": mission["seconds"],
        "inspector_poses": [
            {
                "order": t.order,
                "deposit": f"{t.deposit_id}.{t.part}",
                "area": t.area_id,
                "position": [round(float(v), 3) for v in t.position],
                "heading": [round(float(v), 3) for v in t.heading],
                "viewpoints": len(t.viewpoints),
            }
            for t in sorted(plan.targets, key=lambda t: t.order)
        ],
        "areas": [
            {
                "area": a.area_id,
                "priority_rank": a.priority_rank,
                "deposits": len(a.deposit_ids),
                "density": a.density,
                "inspector": a.assigned_inspector,
            }
            for a in sorted(received.scene_graph.areas, key=lambda a: a.priority_rank)
        ],
    }
    return summary, received, plan, mapping


def format_summary(summary: dict[str, Any]) -> str:
    """The printed table: fidelity, sizes, link, poses."""
    from explorer.evaluate import format_table

    b, c, link = summary["bytes"], summary["counts"], summary["link"]
    lines = [
        f"segmenter: {summary['segmenter']}",
        "",
        "== deposits found vs ground truth (received bundle v{}; identical to the one sent: {})".format(
            summary["bundle_version"], "yes" if summary["received_equals_sent"] else "NO"
        ),
        format_table(summary["evaluation"]),
        "",
        f"== scene graph: {c['deposits']} deposits, {c['polygons']} polygons, {c['areas']} areas; map {c['map_points']:,} points in {c['map_tiles']} tiles",
        "== bytes",
        f"  raw semantic cloud (all projected points, {c['scans_integrated']} scans) {_fmt_bytes(b['raw_semantic_cloud']):>12}",
        f"  bundle: graph + polygons                   {_fmt_bytes(b['bundle_graph_and_polygons']):>12}   raw/bundle {b['raw_over_bundle']:,.0f}x",
        f"  map tiles (compressed)                     {_fmt_bytes(b['map_tiles_compressed']):>12}   vs float32 "
        f"{_fmt_bytes(b['map_raw_float32'])} ({b['map_compression']:.1f}x)",
        f"  raw / (bundle + map)                       {b['raw_over_bundle_and_map']:>11,.0f}x",
        "== link (loopback Zenoh, separate processes and sessions: " + link["endpoint"] + ")",
        f"  security: {link['security']}",
    ]
    lines.append(f"  {'process':<10}{'recv':>7}{'sent':>7}{'bytes in':>12}{'bytes out':>12}{'max lag s':>10}  errors")
    rows = [*link["nodes"].values(), link["inspector"]]
    for s in rows:
        lines.append(
            f"  {s.get('node', '?'):<10}{s.get('received', 0):>7}{s.get('sent', 0):>7}"
            f"{_fmt_bytes(s.get('bytes_in', 0)):>12}{_fmt_bytes(s.get('bytes_out', 0)):>12}"
            f"{s.get('max_lag_s', 0.0):>10.2f}  {s.get('errors') or '-'}"
        )
    lines.append(
        f"  inspector fetched {link['inspector'].get('fetched', 0)} chunks, planned versions {link['inspector'].get('planned_versions')}"
    )
    sec = summary["seconds"]
    lines.append(f"  mission wall time {sec['mission']:.1f} s (replay over after {sec['replay']:.1f} s)")
    lines.append("== Inspector stand-off poses (visit order)")
    lines.append(f"  {'#':>3} {'deposit':>8} {'area':>5}  {'position (m)':<26} {'heading':<22} {'views':>5}")
    for p in summary["inspector_poses"]:
        pos = "({:7.2f} {:7.2f} {:6.2f})".format(*p["position"])
        hd = "({:5.2f} {:5.2f} {:5.2f})".format(*p["heading"])
        lines.append(f"  {p['order']:>3} {p['deposit']:>8} {p['area']:>5}  {pos:<26} {hd:<22} {p['viewpoints']:>5}")
    return "\n".join(lines)


FIG5_CAPTIONS = (
    "(a) Confidence of labelled vs unlabelled projected points (the map node sees no ground truth, so 'mineral' = labelled here).",
    "(b) Condensation: raw mineral points vs persistent deposits vs polygons over the scans.",
    "(c) Polygon area distribution of the received bundle.",
    "(d) RANSAC inlier ratio vs deposit size.",
)


def fig5_from_mapping(mapping, bundle, tau: float):
    from explorer.evaluate import Fig5Data

    polygons = bundle.polygons
    # The map node runs Model only when it publishes; Mapping's trace carries the polygon count
    # of the latest Model run forward between those scans.
    return Fig5Data(
        mapping.confidence_histogram(tau),
        mapping.trace,
        np.array([p.area_m2 for p in polygons], np.float64),
        np.array([p.n_points / max(p.inlier_ratio, 1e-12) for p in polygons], np.float64),
        np.array([p.inlier_ratio for p in polygons], np.float64),
    )
