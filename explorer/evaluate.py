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

That lenient score lets through what an Inspector could not use: a 0.5 m fragment 2.2 m from a
5 m vein's centre with its normal flipped matches (IoU 0.10, 180 degrees), and a polygon 0.3 m
off the wall has IoU 1.0 (the projection removes the offset). So beside it, per deposit, a
*strict* score (`strict_deposits`, bars in `StrictBars`):

- the deposit's *pieces*: its lenient match, and every unmatched prediction of its mineral whose
  centroid is within its gate and nearer to it than to any other such deposit (a split piece, an
  extra part, a fragment; each prediction is a piece of at most one deposit);
- the pieces' *union IoU* in the ground-truth plane (exact for one piece, a fine raster of the
  convex pieces for several: `union_iou_in_plane`);
- their *area-weighted normal error* (degrees, oriented normals);
- their *off-plane offset* (m): each piece's height along its own normal above the map's
  surface under it (`surface_offset`: the median over the mapped points under its rectangle),
  area-weighted over the pieces in absolute value. Measured against the map's own surface, the
  drift of the whole map along the wall's normal (which moves the map's wall and the polygon on
  it together, and already costs centroid error and IoU) is not counted again; the truth's own
  offset from that surface, the map's displacement along the normal there, is reported beside
  it (`map_offset_m`). Without a map the offset is taken from the ground-truth plane.

A deposit is *strictly found* when its pieces reach IoU >= 0.5, normal error <= 10 degrees and
offset <= 0.10 m; strict recall = strictly found / deposits. A piece with no mapped surface
within `StrictBars.surface_slab_m` of its plane under it floats in free space: the deposit fails.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from explorer.map_stats import CondensationTrace
from explorer.model.polygon import Polygon, overlap_in_plane, plane_basis


class EvaluationError(ValueError):
    """Malformed ground truth or predictions."""


@dataclass
class SurfaceCells:
    """A ground-truth deposit's true surface, coarsely (the simulator's `surface_cells`): per
    cell its mean point xyz (K, 3) world metres, mean unit normal (K, 3), area (K,) m^2."""

    xyz: np.ndarray
    normal: np.ndarray
    area: np.ndarray

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SurfaceCells:
        xyz = np.asarray(d["xyz"], dtype=np.float64).reshape(-1, 3)
        normal = np.asarray(d["normal"], dtype=np.float64).reshape(-1, 3)
        area = np.asarray(d["area"], dtype=np.float64).reshape(-1)
        if not xyz.shape[0] == normal.shape[0] == area.shape[0]:
            raise EvaluationError(f"surface cells differ in length: {xyz.shape}, {normal.shape}, {area.shape}")
        return cls(xyz, normal, area)


@dataclass
class Deposit:
    """A rectangle to score, world frame, metres. corners: (4, 3) in order around the
    rectangle; normal: (3,) unit; centroid: (3,); area: m^2. cells: optional true surface of a
    ground-truth deposit (`SurfaceCells`), whose normal under a polygon the normal error is
    taken against (module docstring)."""

    deposit_id: int | str
    mineral: str
    centroid: np.ndarray
    normal: np.ndarray
    corners: np.ndarray
    area: float
    cells: SurfaceCells | None = None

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
            cells = SurfaceCells.from_dict(d["surface_cells"]) if d.get("surface_cells") else None
            return cls(
                d.get("id", d.get("deposit_id")), str(d["mineral"]), d["centroid"], d["normal"], corners, area, cells
            )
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


def truth_normal_under(
    truth: Deposit, corners: np.ndarray, normal: np.ndarray, margin_m: float = 0.05, slab_m: float = 0.5
) -> np.ndarray:
    """The true normal of the part of a ground-truth deposit a polygon covers: the area-weighted
    mean normal of the deposit's surface cells under the polygon (corners (4, 3) in order round
    it, normal (3,) unit: cells whose centre projects inside it, widened by margin_m, within
    slab_m of its plane). The deposit's own normal without cells or with none under it. Unit (3,)."""
    cells = truth.cells
    if cells is None or cells.area.size == 0:
        return truth.normal
    c = np.asarray(corners, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64)
    u, v = c[1] - c[0], c[3] - c[0]
    lu, lv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
    if lu <= 0 or lv <= 0:
        return truth.normal
    rel = cells.xyz - c[0]
    a, b = rel @ (u / lu), rel @ (v / lv)
    h = (cells.xyz - c.mean(axis=0)) @ (n / np.linalg.norm(n))
    under = (a >= -margin_m) & (a <= lu + margin_m) & (b >= -margin_m) & (b <= lv + margin_m) & (np.abs(h) <= slab_m)
    if not under.any():
        return truth.normal
    mean = (cells.area[under, None] * cells.normal[under]).sum(axis=0)
    norm = np.linalg.norm(mean)
    return mean / norm if norm > 0 else truth.normal


@dataclass
class Match:
    """normal_error_deg: against the true normal of the part of the deposit the prediction covers
    (`truth_normal_under`); whole_normal_error_deg: against the deposit's mean normal (the two
    are equal for a ground truth without surface cells)."""

    pred_index: int
    gt_index: int
    mineral: str
    centroid_error_m: float
    normal_error_deg: float
    iou: float
    whole_normal_error_deg: float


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
                    normal_error_deg(p.normal, truth_normal_under(g, p.corners, p.normal)),
                    iou_in_plane(p.corners, g.corners, g.normal, g.centroid),
                    normal_error_deg(p.normal, g.normal),
                )
            )
    return sorted(matches, key=lambda m: m.gt_index)


# --- Strict scoring -----------------------------------------------------------------------------


@dataclass(frozen=True)
class StrictBars:
    """What a deposit's pieces must reach together to count as strictly found (see the module
    docstring), and how the map's surface under a polygon is read.

    surface_margin_m: how far past a rectangle's edges mapped points still count as under it (a
    5 cm vein's rectangle holds few voxel centres of its own); surface_slab_m: how far off the
    rectangle's plane they may lie (beyond it, another wall or the floor); surface_min_points:
    fewer under a rectangle and its offset is not measured."""

    min_iou: float = 0.5
    max_normal_deg: float = 10.0
    max_offset_m: float = 0.10
    surface_margin_m: float = 0.05
    surface_slab_m: float = 0.5
    surface_min_points: int = 5


def union_iou_in_plane(
    pieces: Sequence[np.ndarray],
    gt_corners: np.ndarray,
    gt_normal: np.ndarray,
    gt_centroid: np.ndarray,
    raster_px: int = 2048,
) -> float:
    """IoU of the union of convex quadrilaterals (each (4, 3)) with the ground-truth rectangle
    ((4, 3)), all projected orthogonally onto the plane through gt_centroid with normal
    gt_normal. One piece: exact (`iou_in_plane`); several: rasterised over their joint bounding
    box with raster_px cells along its longer side (sub-cell edges by OpenCV's fixed point), so
    a 5 x 0.05 m vein is resolved to about 2.5 mm."""
    if not pieces:
        return 0.0
    if len(pieces) == 1:
        return iou_in_plane(pieces[0], gt_corners, gt_normal, gt_centroid)
    e1, e2 = plane_basis(gt_normal)
    origin = np.asarray(gt_centroid, dtype=np.float64)

    def flat(c: np.ndarray) -> np.ndarray:
        rel = np.asarray(c, dtype=np.float64) - origin
        return np.stack([rel @ e1, rel @ e2], 1)

    polys = [flat(c) for c in pieces]
    truth = flat(gt_corners)
    every = np.concatenate([truth, *polys])
    lo, hi = every.min(axis=0), every.max(axis=0)
    cell = max(float((hi - lo).max()) / raster_px, 1e-6)
    shape = tuple(int(np.ceil(v / cell)) + 2 for v in (hi - lo)[::-1])
    shift = 4  # OpenCV fixed point: 1/16 of a cell

    def mask(poly: np.ndarray) -> np.ndarray:
        m = np.zeros(shape, np.uint8)
        px = np.round((poly - lo) / cell * (1 << shift)).astype(np.int32)
        cv2.fillConvexPoly(m, px, 1, lineType=cv2.LINE_8, shift=shift)
        return m

    union = np.zeros(shape, np.uint8)
    for poly in polys:
        union |= mask(poly)
    gt = mask(truth)
    inter, both = int(np.count_nonzero(union & gt)), int(np.count_nonzero(union | gt))
    return inter / both if both else 0.0


def surface_offset(
    corners: np.ndarray,
    normal: np.ndarray,
    surface: np.ndarray,
    tree: cKDTree,
    bars: StrictBars = StrictBars(),
) -> float | None:
    """Signed height (m) of a rectangle's plane above the mapped surface under it: the median of
    n . (c - s) over the map points s under the rectangle (corners (4, 3) in order round it,
    widened by `surface_margin_m`) and within `surface_slab_m` of its plane; n its unit normal
    (3,), c its centroid. Positive: the rectangle floats in front of the surface on the normal's
    side; negative: it lies behind it. None with fewer than `surface_min_points` such points.
    surface (M, 3) world metres and tree its cKDTree."""
    c = np.asarray(corners, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    centre = c.mean(axis=0)
    u, v = c[1] - c[0], c[3] - c[0]
    lu, lv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
    if lu <= 0 or lv <= 0:
        return None
    u, v = u / lu, v / lv
    reach = 0.5 * float(np.hypot(lu, lv)) + bars.surface_margin_m + bars.surface_slab_m
    idx = tree.query_ball_point(centre, reach)
    if len(idx) < bars.surface_min_points:
        return None
    s = surface[np.asarray(idx, dtype=np.int64)]
    rel = s - c[0]
    a, b, h = rel @ u, rel @ v, (centre - s) @ n
    m = bars.surface_margin_m
    under = (a >= -m) & (a <= lu + m) & (b >= -m) & (b <= lv + m) & (np.abs(h) <= bars.surface_slab_m)
    if np.count_nonzero(under) < bars.surface_min_points:
        return None
    return float(np.median(h[under]))


def deposit_pieces(
    pred: Sequence[Deposit], truth: Sequence[Deposit], matches: Sequence[Match], gate_m: float
) -> dict[int, list[int]]:
    """truth index -> indices of its pieces (see the module docstring): its match first, then the
    unmatched predictions of its mineral within its gate that are nearer to it than to any other
    ground truth whose gate holds them."""
    pieces: dict[int, list[int]] = {m.gt_index: [m.pred_index] for m in matches}
    matched = {m.pred_index for m in matches}
    for i, p in enumerate(pred):
        if i in matched:
            continue
        best, best_d = None, np.inf
        for j, t in enumerate(truth):
            if t.mineral != p.mineral:
                continue
            d = float(np.linalg.norm(p.centroid - t.centroid))
            if d <= match_gate(t, gate_m) and d < best_d:
                best, best_d = j, d
        if best is not None:
            pieces.setdefault(best, []).append(i)
    return pieces


@dataclass
class StrictDeposit:
    """The strict score of one ground-truth deposit. pieces: prediction indices; iou: of their
    union; normal_error_deg / offset_m: area-weighted over the pieces (offset in absolute
    value; None where a piece's was not measured); offset_reference: "map" or "truth";
    map_offset_m: the truth rectangle's signed height above the map's surface (the map's
    displacement along the normal there; None without a map or points); failed: the bars
    missed ("iou", "normal", "offset"; "none found" without pieces)."""

    gt_index: int
    mineral: str
    pieces: list[int]
    iou: float
    normal_error_deg: float | None
    offset_m: float | None
    offset_reference: str
    map_offset_m: float | None
    failed: list[str]

    @property
    def found(self) -> bool:
        return not self.failed


def strict_deposits(
    pred: Sequence[Deposit],
    truth: Sequence[Deposit],
    matches: Sequence[Match],
    gate_m: float = 1.0,
    surface: np.ndarray | None = None,
    bars: StrictBars = StrictBars(),
) -> list[StrictDeposit]:
    """The strict score of every ground-truth deposit, in truth order. surface: optional (M, 3)
    world-frame map points (the map the predictions were made on), which the off-plane offset
    is measured against; without it (or with fewer than `surface_min_points`) the offset is
    each piece's centroid's distance from the ground-truth plane."""
    pieces = deposit_pieces(pred, truth, matches, gate_m)
    s = None if surface is None else np.asarray(surface, dtype=np.float64).reshape(-1, 3)
    tree = cKDTree(s) if s is not None and s.shape[0] >= bars.surface_min_points else None
    out = []
    for j, t in enumerate(truth):
        mine = pieces.get(j, [])
        if not mine:
            out.append(StrictDeposit(j, t.mineral, [], 0.0, None, None, "none", None, ["none found"]))
            continue
        ps = [pred[i] for i in mine]
        area = np.array([max(p.area, 0.0) for p in ps])
        w = area / area.sum() if area.sum() > 0 else np.full(len(ps), 1.0 / len(ps))
        iou = union_iou_in_plane([p.corners for p in ps], t.corners, t.normal, t.centroid)
        normal = float(w @ [normal_error_deg(p.normal, truth_normal_under(t, p.corners, p.normal)) for p in ps])
        if tree is not None:
            reference = "map"
            offsets = [surface_offset(p.corners, p.normal, s, tree, bars) for p in ps]
            truth_offset = surface_offset(t.corners, t.normal, s, tree, bars)
        else:
            reference = "truth"
            offsets = [float((p.centroid - t.centroid) @ t.normal) for p in ps]
            truth_offset = None
        offset = None if any(o is None for o in offsets) else float(w @ np.abs(offsets))
        failed = []
        if iou < bars.min_iou:
            failed.append("iou")
        if normal > bars.max_normal_deg:
            failed.append("normal")
        if offset is None or offset > bars.max_offset_m:
            failed.append("offset")
        out.append(StrictDeposit(j, t.mineral, mine, iou, normal, offset, reference, truth_offset, failed))
    return out


def _summary(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "median": None, "max": None}
    v = np.asarray(values)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max())}


def _scores(n_pred: int, n_gt: int, ms: list[Match], strict: list[StrictDeposit]) -> dict[str, Any]:
    tp = len(ms)
    strict_tp = sum(d.found for d in strict)
    with_pieces = [d for d in strict if d.pieces]
    return {
        "n_pred": n_pred,
        "n_truth": n_gt,
        "true_positives": tp,
        "precision": tp / n_pred if n_pred else None,
        "recall": tp / n_gt if n_gt else None,
        "centroid_error_m": _summary([m.centroid_error_m for m in ms]),
        "normal_error_deg": _summary([m.normal_error_deg for m in ms]),
        "whole_normal_error_deg": _summary([m.whole_normal_error_deg for m in ms]),
        "iou": _summary([m.iou for m in ms]),
        "strict_true_positives": strict_tp,
        "strict_recall": strict_tp / n_gt if n_gt else None,
        "pieces_per_found_deposit": (float(np.mean([len(d.pieces) for d in with_pieces])) if with_pieces else None),
        "strict_iou": _summary([d.iou for d in with_pieces]),
        "strict_normal_error_deg": _summary([d.normal_error_deg for d in with_pieces]),
        "offset_m": _summary([d.offset_m for d in with_pieces if d.offset_m is not None]),
    }


def evaluate(
    pred: Sequence[Deposit],
    truth: Sequence[Deposit],
    gate_m: float = 1.0,
    surface: np.ndarray | None = None,
    bars: StrictBars = StrictBars(),
) -> dict[str, Any]:
    """Scores overall and per mineral, lenient and strict (see the module docstring), plus the
    list of matches and the strict score of every deposit: a JSON-ready dict. surface: optional
    (M, 3) world-frame points of the map the predictions were made on (the strict offset's
    reference)."""
    ms = match_deposits(pred, truth, gate_m)
    strict = strict_deposits(pred, truth, ms, gate_m, surface, bars)
    minerals = sorted({d.mineral for d in truth} | {d.mineral for d in pred})
    return {
        "rule": "per mineral, Hungarian on centroid distance; gate = max(gate_m, half GT diagonal)",
        "gate_m": gate_m,
        "strict_rule": (
            f"pieces together: IoU >= {bars.min_iou}, area-weighted normal error <= {bars.max_normal_deg} deg, "
            f"offset <= {bars.max_offset_m} m from the {'map surface' if surface is not None else 'truth plane'}"
        ),
        "overall": _scores(len(pred), len(truth), ms, strict),
        "per_mineral": {
            m: _scores(
                sum(d.mineral == m for d in pred),
                sum(d.mineral == m for d in truth),
                [x for x in ms if x.mineral == m],
                [d for d in strict if d.mineral == m],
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
                "whole_normal_error_deg": x.whole_normal_error_deg,
                "iou": x.iou,
            }
            for x in ms
        ],
        "strict": [
            {
                "truth": d.gt_index,
                "truth_id": truth[d.gt_index].deposit_id,
                "mineral": d.mineral,
                "pieces": [int(i) for i in d.pieces],
                "iou": d.iou,
                "normal_error_deg": d.normal_error_deg,
                "offset_m": d.offset_m,
                "offset_reference": d.offset_reference,
                "map_offset_m": d.map_offset_m,
                "found": d.found,
                "failed": d.failed,
            }
            for d in strict
        ],
    }


def format_table(metrics: Mapping[str, Any]) -> str:
    """The metrics as a plain-text table, one row per mineral and one overall: lenient (TP,
    precision, recall, medians over matched deposits) then strict (strict recall, pieces per
    found deposit, median off-plane offset)."""

    def cell(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    head = (
        f"{'class':<14}{'pred':>6}{'truth':>6}{'TP':>5}{'prec':>7}{'recall':>7}{'c.err m':>9}{'n.err deg':>10}"
        f"{'IoU':>6}{'strict R':>9}{'pieces':>7}{'offset m':>9}"
    )
    rows = [head, "-" * len(head)]
    items = list(metrics["per_mineral"].items()) + [("overall", metrics["overall"])]
    for name, s in items:
        rows.append(
            f"{name:<14}{s['n_pred']:>6}{s['n_truth']:>6}{s['true_positives']:>5}"
            f"{cell(s['precision'], '.3f'):>7}{cell(s['recall'], '.3f'):>7}"
            f"{cell(s['centroid_error_m']['median'], '.3f'):>9}{cell(s['normal_error_deg']['median'], '.2f'):>10}"
            f"{cell(s['iou']['median'], '.3f'):>6}{cell(s.get('strict_recall'), '.3f'):>9}"
            f"{cell(s.get('pieces_per_found_deposit'), '.2f'):>7}{cell(s.get('offset_m', {}).get('median'), '.3f'):>9}"
        )
    rows.append("(medians over matched deposits; strict: " + metrics.get("strict_rule", "-") + ")")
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
