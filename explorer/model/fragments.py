"""Collinear fragments of one vein, joined before Model fits them.

Track merges observations whose padded boxes overlap. A vein seen in pieces (occluded in its
middle, or too thin for a few frames to pass the segmenter's area threshold) leaves fragments
that lie on one line with a gap between them and never overlap, so each became a deposit of
its own (on GM-KUM: two veins in two boxes each, precision 0.833 instead of 1). A fragment
joins a strip when it lies on the strip's axis (lateral offset of its centroid), close to the
strip's end (gap along the axis) and, if it is a strip itself, runs the same way (axis angle).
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
    groups: dict[int, list] = {}
    for k, b in enumerate(boxes):
        groups.setdefault(find(k), []).append(b)
    return list(groups.values())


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
