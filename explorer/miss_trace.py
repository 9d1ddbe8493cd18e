"""Why a deposit was missed (issue 14, part 8): per ground-truth deposit, how far it got through
the pipeline, and the first stage that lost it. Pure: arrays and dicts in, dicts out.

Simulation only: it needs the recording's ground-truth label image per camera frame (deposit id
per pixel, 0 = rock). Per frame, `frame_truth` lays the segmenter's label map L and instance map
S over it; `MissTrace.add` follows each instance into Track (its LiDAR points, whether DBSCAN
kept an observation, which box took it); `MissTrace.to_dict` resolves the boxes to the deposits
of the bundle. `explain` then reads the evaluation's matches and says, per ground-truth deposit,
matched or the stage that lost it, and per unmatched polygon where it came from:

- *never in view*: no pixel of it in any camera frame;
- *never segmented*: no pixel labelled as its mineral (pixels labelled as another mineral named);
- *below a_min*: labelled, but never inside an instance (every labelled contour < `see.a_min_px`);
- *no LiDAR points*: its instances held fewer than `track.min_instance_points` scan points;
- *dropped by DBSCAN*: its instances had points, but no largest cluster of
  `track.min_instance_points` survived;
- *no polygon*: its Track boxes stayed under `model.min_points` voxels;
- *merged into another*: the polygon that holds most of its points matched another deposit;
- *outside the gate*: that polygon matched nothing, its centroid beyond the matching gate;
- *split* (a matched deposit): its points went to several polygons, the others false positives.

An instance belongs to the ground-truth deposit holding most of its pixels (0: rock).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class FrameTruth:
    """One frame's segmentation laid over its ground-truth label image.

    deposit_ids (K,) int64: the deposits visible in the frame; visible_px (K,): their pixels;
    labelled_px (K, P + 1): their pixels per label L (column 0 = background); instance_px
    (K, P + 1): likewise, counting only pixels inside an instance (S > 0). instance_ids (J,)
    int64: the frame's instances; instance_label (J,): their label; instance_deposit (J,): the
    deposit holding most of each instance's pixels (0 = rock)."""

    deposit_ids: np.ndarray
    visible_px: np.ndarray
    labelled_px: np.ndarray
    instance_px: np.ndarray
    instance_ids: np.ndarray
    instance_label: np.ndarray
    instance_deposit: np.ndarray


def frame_truth(truth: np.ndarray, labels: np.ndarray, instances: np.ndarray, n_prompts: int) -> FrameTruth:
    """truth: int (H, W) deposit ids; labels: int (H, W) L in 0..n_prompts; instances: int (H, W) S."""
    truth, labels, instances = (np.asarray(a).ravel().astype(np.int64) for a in (truth, labels, instances))
    if not truth.size == labels.size == instances.size:
        raise ValueError(f"label images differ in size: {truth.size}, {labels.size}, {instances.size}")
    columns = n_prompts + 1
    on = truth > 0
    ids, inverse = np.unique(truth[on], return_inverse=True)
    cells = inverse * columns + labels[on]
    labelled = np.bincount(cells, minlength=ids.size * columns).reshape(ids.size, columns)
    in_instance = instances[on] > 0
    inst = np.bincount(cells[in_instance], minlength=ids.size * columns).reshape(ids.size, columns)
    # Per instance, the deposit (or rock) under most of its pixels: count (S, deposit) pairs.
    sel = instances > 0
    s, d, lab = instances[sel], truth[sel], labels[sel]
    base = int(truth.max(initial=0)) + 1
    pairs, counts = np.unique(s * base + d, return_counts=True)
    ps, pd = pairs // base, pairs % base
    order = np.lexsort((pd, -counts, ps))  # per instance: most pixels first, ties to the lower id
    ps, pd = ps[order], pd[order]
    first = np.r_[True, ps[1:] != ps[:-1]] if ps.size else np.zeros(0, bool)
    inst_ids, inst_dep = ps[first], pd[first]
    inst_label = np.zeros(inst_ids.size, np.int64)
    if inst_ids.size:
        u, at = np.unique(s, return_index=True)  # an instance lies within one class
        inst_label = lab[at][np.searchsorted(u, inst_ids)]
    return FrameTruth(ids, labelled.sum(axis=1), labelled, inst, inst_ids, inst_label, inst_dep)


class MissTrace:
    """Accumulates, over a mission, how far each ground-truth deposit got (see the module).

    deposit_label: ground-truth deposit id -> the 1-based label L of its mineral's prompt (0 when
    no prompt asks for its mineral)."""

    FIELDS = (
        "frames_visible",
        "visible_px_max",
        "own_label_px_max",
        "other_label_px_max",
        "instance_px_max",
        "instances",
        "instance_points_max",
        "observations",
    )

    def __init__(self, deposit_label: Mapping[int, int], min_instance_points: int):
        self.deposit_label = {int(k): int(v) for k, v in deposit_label.items()}
        self.min_instance_points = int(min_instance_points)
        self.deposits: dict[int, dict[str, int]] = {d: dict.fromkeys(self.FIELDS, 0) for d in self.deposit_label}
        self.wrong_label_instances: dict[int, int] = defaultdict(int)  # deposit -> instances of another mineral
        # box id (as Track named it then) -> source deposit (0 = rock, -1 = another mineral's) -> points
        self.box_sources: dict[int, dict[int, int]] = defaultdict(lambda: defaultdict(int))
        self.frames = 0

    def add(self, ft: FrameTruth, instance_column: np.ndarray, observed: Sequence[tuple[int, int, int]]) -> None:
        """One frame: its `FrameTruth`, the S column of its scan's augmented cloud (N,) and
        Track's (instance, box id, points) per observation it kept (`IntegrateResult.observed`)."""
        self.frames += 1
        for k, d in enumerate(ft.deposit_ids.tolist()):
            if d not in self.deposits:
                continue
            rec, own = self.deposits[d], self.deposit_label[d]
            rec["frames_visible"] += 1
            rec["visible_px_max"] = max(rec["visible_px_max"], int(ft.visible_px[k]))
            labelled = ft.labelled_px[k]
            if own > 0:
                rec["own_label_px_max"] = max(rec["own_label_px_max"], int(labelled[own]))
                rec["instance_px_max"] = max(rec["instance_px_max"], int(ft.instance_px[k][own]))
            other = int(labelled[1:].sum() - (labelled[own] if own > 0 else 0))
            rec["other_label_px_max"] = max(rec["other_label_px_max"], other)
        s_col = np.asarray(instance_column, np.int64)
        points = np.bincount(s_col[s_col > 0], minlength=int(ft.instance_ids.max(initial=0)) + 1)
        source: dict[int, int] = {}
        for s, lab, d in zip(
            ft.instance_ids.tolist(), ft.instance_label.tolist(), ft.instance_deposit.tolist(), strict=True
        ):
            if d in self.deposits and self.deposit_label[d] == lab:
                rec = self.deposits[d]
                rec["instances"] += 1
                rec["instance_points_max"] = max(rec["instance_points_max"], int(points[s]) if s < points.size else 0)
                source[s] = d
            elif d in self.deposits:
                self.wrong_label_instances[d] += 1
                source[s] = -1
            else:
                source[s] = 0
        for s, box, n in observed:
            d = source.get(int(s), 0)
            if d > 0:
                self.deposits[d]["observations"] += 1
            self.box_sources[int(box)][d] += int(n)

    def to_dict(self, resolve, deposit_of_box: Mapping[int, int]) -> dict[str, Any]:
        """JSON-ready: per deposit its counters and the bundle deposits that hold its points
        ({deposit id: points}; "none" = boxes without a polygon), and per bundle deposit its
        sources. resolve: Track box id then -> id now (`DepositMap.resolve`); deposit_of_box:
        box id now -> the bundle's deposit id of its polygon (boxes without one are absent)."""
        held: dict[int, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        sources: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        for box, by_source in self.box_sources.items():
            dep = deposit_of_box.get(resolve(box))
            key = "none" if dep is None else str(dep)
            for d, n in by_source.items():
                sources[key][str(d)] += n
                if d > 0:
                    held[d][key] += n
        return {
            "frames": self.frames,
            "min_instance_points": self.min_instance_points,
            "deposits": {
                str(d): {
                    **rec,
                    "label": self.deposit_label[d],
                    "wrong_label_instances": self.wrong_label_instances.get(d, 0),
                    "held_by": dict(held.get(d, {})),
                }
                for d, rec in self.deposits.items()
            },
            "bundle_deposit_sources": {k: dict(v) for k, v in sources.items()},
        }


def _dominant(counts: Mapping[str, int]) -> str | None:
    """The key with the most points (ties: the shorter, then the smaller key), None if empty."""
    return min(counts.items(), key=lambda kv: (-kv[1], len(kv[0]), kv[0]))[0] if counts else None


def explain(
    metrics: Mapping[str, Any],
    truth_ids: Sequence[int],
    truth_minerals: Sequence[str],
    pred_ids: Sequence[str],
    pred_centroid_gap: Mapping[tuple[str, int], tuple[float, float]],
    trace: Mapping[str, Any],
    a_min_px: int,
) -> dict[str, Any]:
    """Per ground-truth deposit and per unmatched prediction, a verdict and a one-line reason.

    metrics: `evaluate.evaluate`'s dict (its "matches" and "gate_m"); truth_ids/truth_minerals:
    the ground truth in the order scored; pred_ids: the predictions' ids as scored,
    "<deposit id>.<part>"; pred_centroid_gap[(pred id, truth id)]: centroid distance (m) and
    gate, as (distance, gate) for the pairs the reasons need; trace: `MissTrace.to_dict`."""
    matched_pred = {int(m["pred"]): int(m["truth_id"]) for m in metrics["matches"]}
    matched_truth = {int(m["truth_id"]): pred_ids[int(m["pred"])] for m in metrics["matches"]}
    deposit_of_pred = {p: p.split(".")[0] for p in pred_ids}
    # bundle deposit id -> the truth deposit its matched polygon stands for
    deposit_matches: dict[str, int] = {deposit_of_pred[pred_ids[i]]: t for i, t in matched_pred.items()}
    deposits = trace["deposits"]
    out_truth: list[dict[str, Any]] = []
    for tid, mineral in zip(truth_ids, truth_minerals, strict=True):
        rec = deposits.get(str(tid))
        verdict, reason = _truth_verdict(
            tid, rec, matched_truth, deposit_matches, pred_ids, pred_centroid_gap, trace, a_min_px
        )
        out_truth.append({"truth_id": tid, "mineral": mineral, "verdict": verdict, "reason": reason})
    out_pred: list[dict[str, Any]] = []
    sources = trace["bundle_deposit_sources"]
    for i, pid in enumerate(pred_ids):
        if i in matched_pred:
            continue
        dep = deposit_of_pred[pid]
        src = sources.get(dep, {})
        main = _dominant(src)
        if dep in deposit_matches:
            verdict, reason = (
                "extra part",
                f"another plane of deposit {dep}, whose first match is truth {deposit_matches[dep]} (Model's split)",
            )
        elif main is None:
            verdict, reason = "untraced", "no traced instance fed it"
        elif main == "0":
            verdict, reason = "false detection", f"from instances on rock ({src['0']} points)"
        elif main == "-1":
            verdict, reason = "wrong mineral", "from instances of a deposit of another mineral"
        elif int(main) in matched_truth:
            verdict, reason = "split piece", f"a piece of truth {main}, which matched {matched_truth[int(main)]}"
        else:
            gap = pred_centroid_gap.get((pid, int(main)))
            where = f": centroid {gap[0]:.2f} m from it, gate {gap[1]:.2f} m" if gap else ""
            verdict, reason = "outside the gate", f"truth {main}'s polygon{where}"
        out_pred.append({"pred_id": pid, "verdict": verdict, "reason": reason})
    return {"truth": out_truth, "false_positives": out_pred}


def _truth_verdict(tid, rec, matched_truth, deposit_matches, pred_ids, gaps, trace, a_min_px) -> tuple[str, str]:
    if rec is None:
        return ("untraced", "not in the trace (the run did not trace this recording's frames)")
    held = dict(rec["held_by"])
    polygons = [k for k in held if k != "none"]
    if tid in matched_truth:
        if len(polygons) > 1:
            others = sorted(p for p in polygons if p != matched_truth[tid].split(".")[0])
            return ("split", f"matched {matched_truth[tid]}; its points also in deposit(s) {', '.join(others)}")
        return ("matched", f"matched {matched_truth[tid]}")
    if rec["frames_visible"] == 0:
        return ("never in view", "no pixel of it in any camera frame")
    if rec["own_label_px_max"] == 0:
        other = rec["other_label_px_max"]
        why = f" ({other} px at most labelled as another mineral)" if other else ""
        return (
            "never segmented",
            f"visible in {rec['frames_visible']} frames (at most {rec['visible_px_max']} px), no pixel labelled as its mineral{why}",
        )
    if rec["instance_px_max"] == 0:
        return (
            "below a_min",
            f"at most {rec['own_label_px_max']} px labelled in a frame (of {rec['visible_px_max']} visible), never a contour of >= {a_min_px} px",
        )
    if rec["observations"] == 0:
        if rec["instance_points_max"] < trace["min_instance_points"]:
            return (
                "no LiDAR points",
                f"{rec['instances']} instances, at most {rec['instance_points_max']} scan points each (< {trace['min_instance_points']})",
            )
        return (
            "dropped by DBSCAN",
            f"{rec['instances']} instances (at most {rec['instance_points_max']} points), no cluster of >= {trace['min_instance_points']} kept",
        )
    if not polygons:
        return ("no polygon", f"{rec['observations']} observations, its boxes under model.min_points")
    main = _dominant({k: held[k] for k in polygons})
    if main in deposit_matches:
        return ("merged", f"its points are mostly in deposit {main}, which matched truth {deposit_matches[main]}")
    parts = [p for p in pred_ids if p.split(".")[0] == main]
    gap = next((gaps[(p, tid)] for p in parts if (p, tid) in gaps), None)
    where = f": centroid {gap[0]:.2f} m away, gate {gap[1]:.2f} m" if gap else ""
    return ("outside the gate", f"deposit {main} holds its points but was not matched to it{where}")


def format_explanations(explanations: Mapping[str, Any]) -> str:
    """`explain`'s verdicts as text: one line per deposit not simply matched, one per false positive."""
    rows = [
        f"truth {e['truth_id']} ({e['mineral']}): {e['verdict']} - {e['reason']}"
        for e in explanations["truth"]
        if e["verdict"] != "matched"
    ]
    rows += [f"polygon {e['pred_id']}: {e['verdict']} - {e['reason']}" for e in explanations["false_positives"]]
    n_matched = sum(e["verdict"] == "matched" for e in explanations["truth"])
    head = f"per deposit: {n_matched} of {len(explanations['truth'])} matched whole"
    return "\n".join([head, *("  " + r for r in rows)])
