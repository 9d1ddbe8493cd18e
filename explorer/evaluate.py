"""Scoring predicted inspection polygons against ground-truth deposits, and the data of the
paper's Fig. 5. Pure: dicts and arrays in, dicts and arrays out (files are the CLI's job).

Matching rule (one-to-one, per mineral class): Hungarian assignment (scipy
`linear_sum_assignment`) on centroid distance between predictions and ground truths of the same
mineral; an assigned pair counts only when its distance is within the gate of that ground
truth, gate = max(gate_m, half the ground-truth rectangle's diagonal) -- a prediction must sit
inside the circle around the deposit's rectangle (or within gate_m of a small deposit's centre).
Unmatched predictions are false positives (a deposit split into several polygons matches once;
its other pieces count against precision), unmatched truths are misses.

Per match: centroid error (m), normal angle error (degrees, between oriented normals, so a
normal pointing into the rock is a 180 degree error), polygon IoU in the ground-truth plane:
both rectangles projected orthogonally onto the GT plane, expressed in the GT plane's
(e1, e2) basis, intersected as convex polygons (`cv2.intersectConvexConvex`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from explorer.map_stats import CondensationTrace
from explorer.model.polygon import Polygon, overlap_in_plane


class EvaluationError(ValueError):
    """Malformed ground truth or predictions."""


@dataclass
class Deposit:
    """A rectangle to score, world frame, metres. corners: (4, 3) in order around the
    rectangle; normal: (3,) unit; centroid: (3,); area: m^2."""

    deposit_id: int | str
    mineral: str
    centroid: np.ndarray
    normal: np.ndarray
    corners: np.ndarray
    area: float

    def __post_init__(self) -> None:
        self.centroid = np.asarray(self.centroid, dtype=np.float64).reshape(3)
        n = np.asarray(self.normal, dtype=np.float64).reshape(3)
        norm = np.linalg.norm(n)
        if not norm > 0:
            raise EvaluationError(f"deposit {self.deposit_id}: normal must be non-zero")
        self.normal = n / norm
        self.corners = np.asarray(self.corners, dtype=np.float64)
        if self.corners.shape != (4, 3):
            raise EvaluationError(f"deposit {self.deposit_id}: corners must be (4, 3), got {self.corners.shape}")
        self.area = float(self.area)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Deposit:
        """From a JSON object with id (or deposit_id), mineral, centroid, normal, corners and
        optionally area (else computed from the corners)."""
        try:
            corners = np.asarray(d["corners"], dtype=np.float64)
            area = d.get("area")
            if area is None:
                area = _area_3d(corners)
            return cls(d.get("id", d.get("deposit_id")), str(d["mineral"]), d["centroid"], d["normal"], corners, area)
        except KeyError as exc:
            raise EvaluationError(f"ground-truth deposit lacks field {exc}") from exc

    @classmethod
    def from_polygon(cls, polygon: Polygon, mineral: str, deposit_id: int | str | None = None) -> Deposit:
        return cls(
            polygon.deposit_id if deposit_id is None else deposit_id,
            mineral,
            polygon.centroid,
            polygon.normal,
            polygon.corners,
            polygon.area,
        )


def _area_3d(corners: np.ndarray) -> float:
    c = np.asarray(corners, dtype=np.float64)
    return float(0.5 * np.linalg.norm(sum(np.cross(c[i], c[(i + 1) % len(c)]) for i in range(len(c)))))


def iou_in_plane(
    pred_corners: np.ndarray, gt_corners: np.ndarray, gt_normal: np.ndarray, gt_centroid: np.ndarray
) -> float:
    """IoU of two convex quadrilaterals ((4, 3) each) after orthogonal projection onto the plane
    through gt_centroid with normal gt_normal."""
    inter, area_a, area_b = overlap_in_plane(pred_corners, gt_corners, gt_normal, gt_centroid)
    if area_a <= 0 or area_b <= 0:
        return 0.0
    return inter / (area_a + area_b - inter)


def normal_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two oriented unit normals, degrees in [0, 180]."""
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


@dataclass
class Match:
    pred_index: int
    gt_index: int
    mineral: str
    centroid_error_m: float
    normal_error_deg: float
    iou: float


def match_gate(truth: Deposit, gate_m: float) -> float:
    """How far (m) a prediction's centroid may lie from this ground truth's: max(gate_m, half its diagonal)."""
    return max(gate_m, 0.5 * float(np.linalg.norm(truth.corners[2] - truth.corners[0])))


def match_deposits(pred: Sequence[Deposit], truth: Sequence[Deposit], gate_m: float = 1.0) -> list[Match]:
    """One-to-one matches (see the module docstring for the rule), sorted by gt_index."""
    matches: list[Match] = []
    for mineral in sorted({d.mineral for d in truth} | {d.mineral for d in pred}):
        pi = [i for i, d in enumerate(pred) if d.mineral == mineral]
        gi = [i for i, d in enumerate(truth) if d.mineral == mineral]
        if not pi or not gi:
            continue
        P = np.array([pred[i].centroid for i in pi])
        G = np.array([truth[i].centroid for i in gi])
        dist = np.linalg.norm(P[:, None] - G[None], axis=2)
        gates = np.array([match_gate(truth[i], gate_m) for i in gi])
        allowed = dist <= gates[None, :]
        # Forbidden pairs cost more than any allowed assignment could, and all the same: were
        # their distances added, the pairs forced onto a truth that no prediction reaches would
        # steer which prediction matches a deposit (a far fragment taking it from a near one).
        big = 1.0 + dist[allowed].sum() if allowed.any() else 1.0
        rows, cols = linear_sum_assignment(np.where(allowed, dist, big))
        for r, c in zip(rows, cols, strict=True):
            if not allowed[r, c]:
                continue
            p, g = pred[pi[r]], truth[gi[c]]
            matches.append(
                Match(
                    pi[r],
                    gi[c],
                    mineral,
                    float(dist[r, c]),
                    normal_error_deg(p.normal, g.normal),
                    iou_in_plane(p.corners, g.corners, g.normal, g.centroid),
                )
            )
    return sorted(matches, key=lambda m: m.gt_index)


def _summary(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "median": None, "max": None}
    v = np.asarray(values)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max())}


def _scores(n_pred: int, n_gt: int, ms: list[Match]) -> dict[str, Any]:
    tp = len(ms)
    return {
        "n_pred": n_pred,
        "n_truth": n_gt,
        "true_positives": tp,
        "precision": tp / n_pred if n_pred else None,
        "recall": tp / n_gt if n_gt else None,
        "centroid_error_m": _summary([m.centroid_error_m for m in ms]),
        "normal_error_deg": _summary([m.normal_error_deg for m in ms]),
        "iou": _summary([m.iou for m in ms]),
    }


def evaluate(pred: Sequence[Deposit], truth: Sequence[Deposit], gate_m: float = 1.0) -> dict[str, Any]:
    """Scores overall and per mineral, plus the list of matches: a JSON-ready dict."""
    ms = match_deposits(pred, truth, gate_m)
    minerals = sorted({d.mineral for d in truth} | {d.mineral for d in pred})
    return {
        "rule": "per mineral, Hungarian on centroid distance; gate = max(gate_m, half GT diagonal)",
        "gate_m": gate_m,
        "overall": _scores(len(pred), len(truth), ms),
        "per_mineral": {
            m: _scores(
                sum(d.mineral == m for d in pred), sum(d.mineral == m for d in truth), [x for x in ms if x.mineral == m]
            )
            for m in minerals
        },
        "matches": [
            {
                "pred": int(x.pred_index),
                "truth": int(x.gt_index),
                "truth_id": truth[x.gt_index].deposit_id,
                "mineral": x.mineral,
                "centroid_error_m": x.centroid_error_m,
                "normal_error_deg": x.normal_error_deg,
                "iou": x.iou,
            }
            for x in ms
        ],
    }


def format_table(metrics: Mapping[str, Any]) -> str:
    """The metrics as a plain-text table, one row per mineral and one overall."""

    def cell(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    head = f"{'class':<14}{'pred':>6}{'truth':>6}{'TP':>5}{'prec':>7}{'recall':>7}{'c.err m':>9}{'n.err deg':>10}{'IoU':>6}"
    rows = [head, "-" * len(head)]
    items = list(metrics["per_mineral"].items()) + [("overall", metrics["overall"])]
    for name, s in items:
        rows.append(
            f"{name:<14}{s['n_pred']:>6}{s['n_truth']:>6}{s['true_positives']:>5}"
            f"{cell(s['precision'], '.3f'):>7}{cell(s['recall'], '.3f'):>7}"
            f"{cell(s['centroid_error_m']['median'], '.3f'):>9}{cell(s['normal_error_deg']['median'], '.2f'):>10}"
            f"{cell(s['iou']['median'], '.3f'):>6}"
        )
    rows.append("(medians over matched deposits)")
    return "\n".join(rows)


# --- Fig. 5 data ---------------------------------------------------------------------------


def confidence_histogram(confidence: np.ndarray, is_mineral: np.ndarray, tau: float, bins: int = 50) -> dict[str, Any]:
    """Fig. 5a: histograms over [0, 1] of c for mineral vs rock points (N,) each; is_mineral
    (N,) bool (ground truth where known)."""
    c = np.asarray(confidence, dtype=np.float64)
    m = np.asarray(is_mineral, dtype=bool)
    if c.shape != m.shape:
        raise EvaluationError(f"confidence {c.shape} and is_mineral {m.shape} differ in shape")
    edges = np.linspace(0.0, 1.0, bins + 1)
    return {
        "bin_edges": edges,
        "mineral": np.histogram(c[m], edges)[0],
        "rock": np.histogram(c[~m], edges)[0],
        "tau": float(tau),
    }


@dataclass
class Fig5Data:
    """Everything the four panels need. confidence: output of `confidence_histogram`;
    polygon_area: (M,) m^2; deposit_points / inlier_ratio: (M,) per polygon."""

    confidence: dict[str, Any]
    condensation: CondensationTrace
    polygon_area: np.ndarray
    deposit_points: np.ndarray
    inlier_ratio: np.ndarray

    @classmethod
    def from_run(
        cls,
        confidence: np.ndarray,
        is_mineral: np.ndarray,
        tau: float,
        condensation: CondensationTrace,
        polygons: Sequence[Polygon],
    ) -> Fig5Data:
        return cls(
            confidence_histogram(confidence, is_mineral, tau),
            condensation,
            np.array([p.area for p in polygons], np.float64),
            np.array([p.n_points / max(p.inlier_ratio, 1e-12) for p in polygons], np.float64),
            np.array([p.inlier_ratio for p in polygons], np.float64),
        )
