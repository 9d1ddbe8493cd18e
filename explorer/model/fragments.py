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
from explorer.memo import TableMemo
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
    half: float  # largest |offset| of a point from the centroid along the axis, metres
    lo: np.ndarray  # (3,) AABB of the points
    hi: np.ndarray


def _shape(box, config: ModelConfig) -> _Shape:
    p = np.asarray(box.points, dtype=np.float64)
    ratio, axis = elongation(p, box.weights)
    centroid = p.mean(axis=0)
    return _Shape(
        centroid,
        axis,
        ratio < config.strip_max_elongation,
        float(np.abs((p - centroid) @ axis).max()),
        p.min(axis=0),
        p.max(axis=0),
    )


def box_key(box) -> tuple[int, int] | None:
    """(box id, revision) of a Track box: names its exact contents; None without a revision."""
    rev = getattr(box, "revision", None)
    return None if rev is None else (int(box.box_id), int(rev))


class FragmentMemo(TableMemo):
    """The grouping's per-box shapes and pairwise join tests, kept from one `collinear_groups`
    call to the next. Each test is a pure function of the contents of the boxes it reads, so it
    is stored under their (box id, revision) keys and a later call reuses it exactly while
    those boxes are unchanged: a publish then evaluates only the tests that involve a changed
    box (or a group that changed). `prune` keeps only what the latest call used, so the memo
    follows the map, not the mission's history. hits / misses count the lookups."""

    def __init__(self) -> None:
        super().__init__(("shape", "pair", "union"))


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


def collinear_groups(boxes: Sequence, config: ModelConfig, memo: FragmentMemo | None = None) -> list[list]:
    """Partition boxes (LabelledBox-like: box_id, label, points, weights) into groups to fit as
    one deposit each: same label, joined pairwise by the rule above, transitively. Groups keep
    the input order of their first member; members keep input order. merge_max_gap_m < 0 (or
    strip_max_elongation = 0) leaves every box alone. memo: optional `FragmentMemo` carried
    between calls (boxes with a `revision`): the same groups, with only the tests involving
    changed boxes evaluated again."""
    boxes = list(boxes)
    if len(boxes) < 2 or config.merge_max_gap_m < 0 or config.strip_max_elongation <= 0:
        return [[b] for b in boxes]
    memo = FragmentMemo() if memo is None else memo
    keys = [box_key(b) for b in boxes]
    shapes = [memo.get("shape", k, lambda b=b: _shape(b, config)) for b, k in zip(boxes, keys, strict=True)]
    parent = list(range(len(boxes)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    # Candidate pairs by centroid distance: two fragments' centroids are at most half of each
    # one's extent along the axis plus the gap apart.
    half = np.array([s.half for s in shapes])
    tree = cKDTree(np.array([s.centroid for s in shapes]))
    reach = 2 * float(half.max()) + config.merge_max_gap_m + config.merge_max_offset_m
    for i, j in sorted(tree.query_pairs(reach)):
        a, b = boxes[i], boxes[j]
        if a.label != b.label or find(i) == find(j):
            continue
        if (
            np.linalg.norm(shapes[i].centroid - shapes[j].centroid)
            > half[i] + half[j] + config.merge_max_gap_m + config.merge_max_offset_m
        ):
            continue
        pair = None if keys[i] is None or keys[j] is None else (min(keys[i], keys[j]), max(keys[i], keys[j]))
        joined = memo.get(
            "pair",
            pair,
            lambda i=i, j=j, a=a, b=b: (
                _joins(a, shapes[i], b, shapes[j], config) or _joins(b, shapes[j], a, shapes[i], config)
            ),
        )
        if joined:
            parent[max(find(i), find(j))] = min(find(i), find(j))
    if config.merge_max_piece_elongation > 0:
        _join_unions(boxes, keys, shapes, parent, find, config, memo)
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


def _join_unions(
    boxes: list, keys: list, shapes: list, parent: list[int], find, config: ModelConfig, memo: FragmentMemo
) -> None:
    """Join groups pairwise while some pair forms a strip together (`_union_joins`), in place on
    the union-find `parent`. The candidate pairs (same label, bounding boxes at most the gap
    apart) are tried closest first, ties by the groups' sorted box ids, so the result does not
    depend on the order of `boxes`; a pair refused stays refused until one of its groups grows.
    A heap holds the candidates and a join adds only the new group's pairs (one vectorised
    bounding-box test against the others), not a rescan of every pair per join. A group's
    points are its members' in ascending box id order, so each test is a function of the two
    member sets alone (what lets `memo` keep it)."""
    import heapq

    gap = config.merge_max_gap_m
    n = len(boxes)
    members: dict[int, list[int]] = {}
    for k in range(n):
        members.setdefault(find(k), []).append(k)
    ids = [int(b.box_id) for b in boxes]
    key = {r: tuple(sorted(ids[k] for k in m)) for r, m in members.items()}
    # A group's content key: its members' (id, revision), None if one has no revision.
    content = {
        r: (None if any(keys[k] is None for k in m) else tuple(sorted(keys[k] for k in m))) for r, m in members.items()
    }
    points: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def group_points(r: int) -> tuple[np.ndarray, np.ndarray]:
        if r not in points:
            m = sorted(members[r], key=lambda k: ids[k])
            points[r] = (
                np.concatenate([np.asarray(boxes[k].points, dtype=np.float64) for k in m]),
                np.concatenate([np.asarray(boxes[k].weights, dtype=np.float64) for k in m]),
            )
        return points[r]

    # Bounding boxes and labels indexed by root (rows of non-roots unused).
    lo, hi = np.zeros((n, 3)), np.zeros((n, 3))
    for r, m in members.items():
        lo[r], hi[r] = np.min([shapes[k].lo for k in m], axis=0), np.max([shapes[k].hi for k in m], axis=0)
    label = np.array([int(b.label) for b in boxes])
    alive = np.zeros(n, bool)
    alive[list(members)] = True
    heap: list[tuple[float, tuple[int, ...], tuple[int, ...], int, int]] = []

    def push_pairs(a: int, others: np.ndarray) -> None:
        """Candidates (a, b) for b in `others`: same label, boxes at most `gap` apart."""
        others = others[(others != a) & (label[others] == label[a])]
        sep = np.linalg.norm(np.maximum(0.0, np.maximum(lo[others] - hi[a], lo[a] - hi[others])), axis=1)
        for b, d in zip(others[sep <= gap].tolist(), sep[sep <= gap].tolist(), strict=True):
            first, second = (a, b) if key[a] < key[b] else (b, a)
            heapq.heappush(heap, (d, key[first], key[second], first, second))

    # First candidates through the groups' box centres: boxes at most `gap` apart have centres
    # at most their half-diagonals plus the gap apart.
    roots = np.flatnonzero(alive)
    half = float(np.linalg.norm(hi[roots] - lo[roots], axis=1).max()) / 2
    near: dict[int, list[int]] = {}
    for i, j in cKDTree((lo[roots] + hi[roots]) / 2).query_pairs(2 * half + gap):
        near.setdefault(int(roots[min(i, j)]), []).append(int(roots[max(i, j)]))
    for a, others in near.items():
        push_pairs(a, np.array(others))
    while heap:
        _, ka, kb, a, b = heapq.heappop(heap)
        if key.get(a) != ka or key.get(b) != kb:
            continue  # one of them has grown since: its new pairs are in the heap
        test = (content[a], content[b]) if content[a] is not None and content[b] is not None else None
        if not memo.get("union", test, lambda a=a, b=b: _union_joins(*group_points(a), *group_points(b), config)):
            continue
        keep, gone = min(a, b), max(a, b)
        parent[gone] = keep
        members[keep] = members[a] + members[b]
        key[keep] = tuple(sorted(key[a] + key[b]))
        content[keep] = None if content[a] is None or content[b] is None else tuple(sorted(content[a] + content[b]))
        points.pop(keep, None)
        points.pop(gone, None)
        lo[keep], hi[keep] = np.minimum(lo[a], lo[b]), np.maximum(hi[a], hi[b])
        del members[gone], key[gone], content[gone]
        alive[gone] = False
        push_pairs(keep, np.flatnonzero(alive))


def merge_group(group: Sequence):
    """One box as is; several as a MergedBox."""
    if len(group) == 1:
        return group[0]
    obs = np.array([getattr(b, "n_observations", 1) for b in group], dtype=np.float64)
    points = np.concatenate([b.points for b in group])
    ids = sorted(int(b.box_id) for b in group)
    return MergedBox(
        box_id=ids[0],
        label=int(group[0].label),
        points=points,
        weights=np.concatenate([b.weights for b in group]),
        confidence=np.concatenate([b.confidence for b in group]),
        viewpoint=(obs[:, None] * np.array([b.viewpoint for b in group])).sum(axis=0) / obs.sum(),
        members=tuple(ids),
        aabb_min=points.min(axis=0).astype(np.float64),
        aabb_max=points.max(axis=0).astype(np.float64),
        n_observations=int(obs.sum()),
    )
