"""Collinear fragments of one vein, joined before Model fits them.

Track merges observations whose padded boxes overlap. A vein seen in pieces (occluded in its
middle, or too thin for a few frames to pass the segmenter's area threshold) leaves fragments
that lie on one line with a gap between them and never overlap, so each became a deposit of
its own (on GM-KUM: two veins in two boxes each, precision 0.833 instead of 1). A fragment
joins a strip when it lies on the strip's axis (lateral offset of its centroid), close to the
strip's end (gap along the axis) and, if it is a strip itself, runs the same way (axis angle).

A wide vein seen in pieces leaves fragments none of which is a strip (on GM-KUM seed 1 a vein
4.2 m long and 0.3 m wide came as four boxes 0.8-1.0 m long, sqrt(lambda2/lambda1) 0.38-0.47),
and the pieces of a curved vein have short, noisy axes of their own. So, after the rule above,
two groups also join when *together* they are a strip: their union's elongation is below
`strip_max_elongation`, the gap between them along the union's axis at most `merge_max_gap_m`,
each centroid within `merge_max_offset_m` of that axis, and each group is itself elongated
(below `merge_max_piece_elongation`) along it (within `merge_max_angle_deg`). A round blob has no
axis of its own and joins only by the first rule; two round patches side by side are no strip.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from explorer.config import ModelConfig
from explorer.model.surface import elongation


@dataclass
class MergedBox:
    """Several Track boxes of one class fitted as one deposit: the fields Model reads of a
    `LabelledBox`. box_id: the smallest member id; members: (K,) their ids, ascending;
    viewpoint: (3,) the observation-weighted mean of the members' viewpoints."""

    box_id: int
    label: int
    points: np.ndarray
    weights: np.ndarray
    confidence: np.ndarray
    viewpoint: np.ndarray
    members: tuple[int, ...]
    aabb_min: np.ndarray
    aabb_max: np.ndarray
    n_observations: int


@dataclass
class _Shape:
    centroid: np.ndarray
    axis: np.ndarray
    strip: bool


def _shape(box, config: ModelConfig) -> _Shape:
    p = np.asarray(box.points, dtype=np.float64)
    ratio, axis = elongation(p, box.weights)
    return _Shape(p.mean(axis=0), axis, ratio < config.strip_max_elongation)


def _joins(a, sa: _Shape, b, sb: _Shape, config: ModelConfig) -> bool:
    """Fragment b lies on the strip a's axis, within the gap of its end."""
    if not sa.strip:
        return False
    if sb.strip and np.degrees(np.arccos(min(abs(float(sa.axis @ sb.axis)), 1.0))) > config.merge_max_angle_deg:
        return False
    d = sb.centroid - sa.centroid
    if np.linalg.norm(d - (d @ sa.axis) * sa.axis) > config.merge_max_offset_m:
        return False
    ta = (np.asarray(a.points, dtype=np.float64) - sa.centroid) @ sa.axis
    tb = (np.asarray(b.points, dtype=np.float64) - sa.centroid) @ sa.axis
    gap = max(tb.min() - ta.max(), ta.min() - tb.max(), 0.0)
    return gap <= config.merge_max_gap_m


def collinear_groups(boxes: Sequence, config: ModelConfig) -> list[list]:
    """Partition boxes (LabelledBox-like: box_id, label, points, weights) into groups to fit as
    one deposit each: same label, joined pairwise by the rule above, transitively. Groups keep
    the input order of their first member; members keep input order. merge_max_gap_m < 0 (or
    strip_max_elongation = 0) leaves every box alone."""
    boxes = list(boxes)
    if len(boxes) < 2 or config.merge_max_gap_m < 0 or config.strip_max_elongation <= 0:
        return [[b] for b in boxes]
    shapes = [_shape(b, config) for b in boxes]
    parent = list(range(len(boxes)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    # Candidate pairs by centroid distance: two fragments' centroids are at most half of each
    # one's extent along the axis plus the gap apart.
    half = np.array([np.abs((np.asarray(b.points, dtype=np.float64) - s.centroid) @ s.axis).max() for b, s in zip(boxes, shapes, strict=True)])
    tree = cKDTree(np.array([s.centroid for s in shapes]))
    reach = 2 * float(half.max()) + config.merge_max_gap_m + config.merge_max_offset_m
    for i, j in sorted(tree.query_pairs(reach)):
        a, b = boxes[i], boxes[j]
        if a.label != b.label or find(i) == find(j):
            continue
        if np.linalg.norm(shapes[i].centroid - shapes[j].centroid) > half[i] + half[j] + config.merge_max_gap_m + config.merge_max_offset_m:
            continue
        if _joins(a, shapes[i], b, shapes[j], config) or _joins(b, shapes[j], a, shapes[i], config):
            parent[max(find(i), find(j))] = min(find(i), find(j))
    if config.merge_max_piece_elongation > 0:
        _join_unions(boxes, parent, find, config)
    groups: dict[int, list] = {}
    for k, b in enumerate(boxes):
        groups.setdefault(find(k), []).append(b)
    return list(groups.values())


def _union_joins(pa: np.ndarray, wa: np.ndarray, pb: np.ndarray, wb: np.ndarray, config: ModelConfig) -> bool:
    """Groups a and b (points (N, 3), weights (N,)) together form one strip (module docstring)."""
    ratio, axis = elongation(np.concatenate([pa, pb]), np.concatenate([wa, wb]))
    if ratio >= config.strip_max_elongation:
        return False
    centre = np.average(np.concatenate([pa, pb]), axis=0, weights=np.concatenate([wa, wb]))
    for p, w in ((pa, wa), (pb, wb)):
        own, own_axis = elongation(p, w)
        if own >= config.merge_max_piece_elongation:
            return False
        if np.degrees(np.arccos(min(abs(float(own_axis @ axis)), 1.0))) > config.merge_max_angle_deg:
            return False
        d = np.average(p, axis=0, weights=w) - centre
        if np.linalg.norm(d - (d @ axis) * axis) > config.merge_max_offset_m:
            return False
    ta, tb = (pa - centre) @ axis, (pb - centre) @ axis
    return max(tb.min() - ta.max(), ta.min() - tb.max(), 0.0) <= config.merge_max_gap_m


def _join_unions(boxes: list, parent: list[int], find, config: ModelConfig) -> None:
    """Join groups pairwise while some pair forms a strip together (`_union_joins`), in place on
    the union-find `parent`. Groups are taken in the order of their smallest box id and the
    closest candidate pair first, so the result does not depend on the order of `boxes`."""
    pts = [np.asarray(b.points, dtype=np.float64) for b in boxes]
    wts = [np.asarray(b.weights, dtype=np.float64) for b in boxes]
    ids = [int(b.box_id) for b in boxes]
    refused: set[tuple[tuple[int, ...], tuple[int, ...]]] = set()
    while True:
        members: dict[int, list[int]] = {}
        for k in range(len(boxes)):
            members.setdefault(find(k), []).append(k)
        roots = sorted(members, key=lambda r: min(ids[k] for k in members[r]))
        P = {r: np.concatenate([pts[k] for k in members[r]]) for r in roots}
        W = {r: np.concatenate([wts[k] for k in members[r]]) for r in roots}
        lo = {r: P[r].min(axis=0) for r in roots}
        hi = {r: P[r].max(axis=0) for r in roots}
        key = {r: tuple(sorted(ids[k] for k in members[r])) for r in roots}
        candidates = []
        for i, a in enumerate(roots):
            for b in roots[i + 1 :]:
                if boxes[a].label != boxes[b].label or (key[a], key[b]) in refused:
                    continue
                # Bounding boxes further apart than the gap cannot be within it along any axis.
                sep = float(np.linalg.norm(np.maximum(0.0, np.maximum(lo[a] - hi[b], lo[b] - hi[a]))))
                if sep <= config.merge_max_gap_m:
                    candidates.append((sep, key[a], key[b], a, b))
        for _, ka, kb, a, b in sorted(candidates):
            if _union_joins(P[a], W[a], P[b], W[b], config):
                parent[max(a, b)] = min(a, b)
                break
            refused.add((ka, kb))
        else:
            return


def merge_group(group: Sequence):
    """One box as is; several as a MergedBox."""
    if len(group) == 1:
        return group[0]
    obs = np.array([getattr(b, "n_observations", 1) for b in group], dtype=np.float64)
    points = np.concatenate([b.points for b in group])
    ids = sorted(int(b.box_id) for b in group)
    return MergedBox(
        box_id=ids[0], label=int(group[0].label), points=points,
        weights=np.concatenate([b.weights for b in group]), confidence=np.concatenate([b.confidence for b in group]),
        viewpoint=(obs[:, None] * np.array([b.viewpoint for b in group])).sum(axis=0) / obs.sum(),
        members=tuple(ids), aabb_min=points.min(axis=0).astype(np.float64), aabb_max=points.max(axis=0).astype(np.float64),
        n_observations=int(obs.sum()),
    )
