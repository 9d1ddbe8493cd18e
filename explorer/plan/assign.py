"""Areas to Inspectors by id: which live Inspector plans which mineral area (paper III-E's
partition, for a fleet whose members come and go). Pure: numpy arrays and ids in, a mapping
out; the handover node (explorer/nodes/handover.py) feeds it the live Inspectors it sees.

Rules chosen here (docs/handover.md, "Several Inspectors"):
- Load of an area = its total polygon area, m^2 (the inspection workload, as in
  `explorer.plan.graph`). Areas are ordered along the (load-weighted) principal axis of their
  centroids, the drift's main direction, ties by area id.
- Fresh partition (no previous assignment, none of its Inspectors still live, or an Inspector
  joined): the ordered areas are cut into one contiguous run per live Inspector minimising the
  largest run's load (`balanced_contiguous_partition`). Runs are given to Inspectors so that the
  previous owners keep as much load as possible (greedy on the overlap, ties by run then id);
  without a previous assignment run r goes to the r-th id in sorted order. A join is the only
  event that moves areas between two Inspectors that both stay alive: without it a newcomer
  would never get work.
- Stable update (no Inspector joined): an area whose Inspector is still live keeps it. The
  others (new areas, areas of an Inspector that was dropped) form maximal runs along the axis.
  A live Inspector that holds nothing (it saw fewer areas than Inspectors so far) takes the
  heaviest run whole (one run each, in id order); every other run lying between two
  Inspectors' areas is cut between those two where their loads balance best (earliest cut among
  equals), a run with one neighbouring Inspector goes to it, in axis order. So only the lost
  Inspector's (and new) areas move, and each move goes to an idle Inspector or extends a
  neighbour's stretch of the drift.
Deterministic: the result depends only on (area ids, centroids, loads, the set of live ids,
the previous assignment), never on call order or time.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from explorer.plan.graph import balanced_contiguous_partition, principal_order


def _fresh(
    order: np.ndarray, loads: np.ndarray, ids: list[str], previous: Mapping[int, str], area_ids: np.ndarray
) -> dict[int, str]:
    """Balanced contiguous runs along `order`, labelled to keep the previous owners' load."""
    runs = balanced_contiguous_partition(loads[order].tolist(), len(ids))
    members: dict[int, list[int]] = {}
    for i, r in zip(order.tolist(), runs, strict=True):
        members.setdefault(r, []).append(i)
    overlap = []
    for r, idx in members.items():
        kept: dict[str, float] = {}
        for i in idx:
            owner = previous.get(int(area_ids[i]))
            if owner in ids:
                # A zero-load area still counts a little: it ties owners, never outweighs load.
                kept[owner] = kept.get(owner, 0.0) + float(loads[i]) + 1e-9
        overlap += [(-w, r, owner) for owner, w in kept.items()]
    label: dict[int, str] = {}
    taken: set[str] = set()
    for _, r, owner in sorted(overlap):
        if r not in label and owner not in taken:
            label[r] = owner
            taken.add(owner)
    free = iter(i for i in ids if i not in taken)
    for r in sorted(members):
        if r not in label:
            label[r] = next(free)
    return {int(area_ids[i]): label[r] for r, idx in members.items() for i in idx}


def _orphan_runs(owner: list[str | None]) -> list[tuple[int, int]]:
    """[start, end) of each maximal run of None in `owner`."""
    runs, j = [], 0
    while j < len(owner):
        if owner[j] is None:
            end = j
            while end < len(owner) and owner[end] is None:
                end += 1
            runs.append((j, end))
            j = end
        else:
            j += 1
    return runs


def _stable(
    order: np.ndarray, loads: np.ndarray, ids: list[str], kept: dict[int, str], area_ids: np.ndarray
) -> dict[int, str]:
    """Kept owners stay; idle Inspectors take the heaviest unowned runs, every other run of
    unowned areas (in axis order) goes to its neighbours."""
    owner: list[str | None] = [kept.get(int(area_ids[i])) for i in order.tolist()]
    load_of = dict.fromkeys(ids, 0.0)
    for i in order.tolist():
        if (o := kept.get(int(area_ids[i]))) is not None:
            load_of[o] += float(loads[i])
    idle = [i for i in ids if i not in set(kept.values())]
    runs = _orphan_runs(owner)
    # Heaviest run first (ties: earlier along the axis); each idle Inspector takes one whole run.
    for (start, end), who in zip(
        sorted(runs, key=lambda r: (-float(loads[order[r[0] : r[1]]].sum()), r[0])), idle, strict=False
    ):
        owner[start:end] = [who] * (end - start)
        load_of[who] += float(loads[order[start:end]].sum())
    j, n = 0, len(owner)
    while j < n:
        if owner[j] is not None:
            j += 1
            continue
        end = j
        while end < n and owner[end] is None:
            end += 1
        left = owner[j - 1] if j > 0 else None
        right = owner[end] if end < n else None
        seg = loads[order[j:end]]
        if left is None or right is None or left == right:
            to = left if left is not None else right
            cut = end - j if to == left else 0
            left_id, right_id = (to, to)
        else:
            prefix = np.r_[0.0, np.cumsum(seg)]
            worst = np.maximum(load_of[left] + prefix, load_of[right] + (prefix[-1] - prefix))
            cut = int(np.argmin(worst))  # first minimum: the earliest cut
            left_id, right_id = left, right
        for m in range(j, end):
            owner[m] = left_id if m - j < cut else right_id
        load_of[left_id] += float(seg[:cut].sum())
        load_of[right_id] += float(seg[cut:].sum())
        j = end
    return {int(area_ids[i]): o for i, o in zip(order.tolist(), owner, strict=True)}  # type: ignore[misc]


def assign_areas(
    area_ids: Sequence[int],
    centroids: np.ndarray,
    loads: Sequence[float],
    inspectors: Sequence[str],
    previous: Mapping[str, Sequence[int]] | None = None,
) -> dict[str, list[int]]:
    """Every area to exactly one of `inspectors` (the live ids).

    area_ids: (A,) distinct ints; centroids: (A, 3) float, metres, world frame; loads: (A,)
    float >= 0, m^2 of polygon per area; inspectors: ids (any order, duplicates ignored);
    previous: the last assignment {inspector id: area ids} (areas or ids no longer present are
    ignored). Returns {id: sorted area ids} with every live id as a key (possibly empty list),
    keys sorted; {} when no Inspector is live. See the module docstring for the rules."""
    ids = sorted(set(inspectors))
    a = np.asarray(area_ids, dtype=np.int64)
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(loads, dtype=np.float64)
    if not (a.shape[0] == c.shape[0] == w.shape[0]):
        raise ValueError(f"area_ids {a.shape}, centroids {c.shape} and loads {w.shape} must have one row per area")
    if len(set(a.tolist())) != a.shape[0]:
        raise ValueError("area ids repeat")
    if np.any(~np.isfinite(w)) or np.any(w < 0) or np.any(~np.isfinite(c)):
        raise ValueError("loads must be finite and >= 0, centroids finite")
    if not ids:
        return {}
    prev_owner: dict[int, str] = {int(area): i for i, areas in (previous or {}).items() for area in areas}
    order = principal_order(c, w)
    kept = {int(area): o for area in a.tolist() if (o := prev_owner.get(int(area))) in ids}
    joined = bool(previous) and any(i not in previous for i in ids)
    if a.shape[0] == 0:
        owner: dict[int, str] = {}
    elif not kept or joined:
        owner = _fresh(order, w, ids, prev_owner, a)
    else:
        owner = _stable(order, w, ids, kept, a)
    out: dict[str, list[int]] = {i: [] for i in ids}
    for area, o in owner.items():
        out[o].append(area)
    return {i: sorted(v) for i, v in out.items()}
