"""`explorer evaluate`: score a run's bundle against the recording's ground truth and draw the
paper's Fig. 5 panels (files at the edge; the scoring itself is `explorer.evaluate`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from explorer.evaluate import (
    Deposit,
    Fig5Data,
    SurfaceCells,
    confidence_histogram,
    evaluate,
    format_table,
    match_gate,
)
from explorer.map_stats import CondensationTrace, histogram_from_counts
from explorer.miss_trace import explain, format_explanations
from schema import codec
from schema.messages import HandoverBundle


def truth_deposits(truth_path: Path) -> list[Deposit]:
    from explorer.datasets.ground_truth import load_ground_truth

    gt = load_ground_truth(truth_path)
    return [
        Deposit(
            d.id,
            d.mineral,
            d.centroid,
            d.normal,
            d.rectangle,
            d.area_m2,
            SurfaceCells.from_dict(d.extra["surface_cells"]) if d.extra.get("surface_cells") else None,
        )
        for d in gt.deposits
    ]


def predicted_deposits(bundle: HandoverBundle) -> list[Deposit]:
    """The bundle's polygons in the mission frame: moved by its alignment's world_from_odom (schema
    1.5) when it states one that was not refused, as they are otherwise."""
    T = np.eye(4)
    if bundle.alignment is not None and bundle.alignment.status != "refused":
        T = np.asarray(bundle.alignment.world_from_odom, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return [
        Deposit(f"{p.deposit_id}.{p.part}", p.mineral, R @ p.centroid + t, R @ p.normal, p.corners @ R.T + t, p.area_m2)
        for p in bundle.polygons
    ]


def map_surface(run_dir: Path) -> np.ndarray | None:
    """(M, 3) float64 world-frame points of the run's map (RUN/map.pcd), or None without one."""
    from explorer.pcd import read_pcd

    path = run_dir / "map.pcd"
    if not path.exists():
        return None
    f = read_pcd(path)
    return np.stack([f["x"], f["y"], f["z"]], axis=1).astype(np.float64)


def fig5_data(run_dir: Path, tau: float) -> Fig5Data:
    with np.load(run_dir / "fig5.npz") as f:
        if "confidence_counts" in f.files:
            histogram = histogram_from_counts(f["confidence_counts"], tau)
        else:  # a run before the counts: the (n, 2) table of samples (c, is_mineral)
            conf = f["confidence"]
            histogram = confidence_histogram(conf[:, 0], conf[:, 1] > 0.5, tau)
        trace = CondensationTrace(*(f[f"trace_{k}"].tolist() for k in CondensationTrace.COLUMNS))
        area, points, inlier = f["polygon_area"], f["deposit_points"], f["inlier_ratio"]
    return Fig5Data(histogram, trace, area, points, inlier)


def evaluate_run(run_dir: Path, truth_path: Path, gate_m: float = 1.0) -> tuple[dict[str, Any], str]:
    """Writes RUN/metrics.json and RUN/plots/*.png; returns the metrics and the printed table
    (with, when the run traced the recording's ground truth, the reason for every miss). The
    strict score's off-plane offset is measured against the run's map (RUN/map.pcd) when it is
    there, else against the ground-truth planes."""
    from explorer.config import load_config
    from explorer.plots import plot_fig5

    bundle = codec.decode_as((run_dir / "handover.msgpack").read_bytes(), HandoverBundle)
    pred, truth = predicted_deposits(bundle), truth_deposits(truth_path)
    metrics = evaluate(pred, truth, gate_m, map_surface(run_dir))
    config = load_config(run_dir / "config.yaml")
    table = format_table(metrics)
    if (run_dir / "miss_trace.json").exists():
        trace = json.loads((run_dir / "miss_trace.json").read_text())
        gaps = {
            (p.deposit_id, t.deposit_id): (float(np.linalg.norm(p.centroid - t.centroid)), match_gate(t, gate_m))
            for p in pred
            for t in truth
            if p.mineral == t.mineral
        }
        metrics["explanations"] = explain(
            metrics,
            [t.deposit_id for t in truth],
            [t.mineral for t in truth],
            [p.deposit_id for p in pred],
            gaps,
            trace,
            config.see.a_min_px,
        )
        table += "\n" + format_explanations(metrics["explanations"])
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
    plot_fig5(fig5_data(run_dir, config.see.tau), run_dir / "plots")
    return metrics, table
