"""Deposits two Explorers both saw, planned once (issue 23, part 5).

Input: every Explorer's inspection polygons already in the common (mission) frame. Two polygons
of different Explorers are the same deposit when they are of the same mineral, face the same way
(normals within `max_normal_deg`), lie on the same surface (centroids within `max_plane_gap_m`
along the normals) and overlap: projected onto the better-observed one's plane, their
intersection covers at least `min_overlap` of the smaller (intersection over the smaller area, so
a vein one Explorer saw whole and the other saw half of still matches). Matches are joined
transitively (union-find), so a deposit three Explorers saw, or one an Explorer split into two
polygons (`part`), is one group.

The better-observed rule, per group: the Explorer whose polygons of the group were seen in more
camera frames (the deposit box's `n_observations`), then the one with more map points supporting
them (`n_points`), then the lower Explorer id. That Explorer's polygons of the group are planned,
the other Explorers' are not; every target names every (Explorer, deposit id) of the group.

Every Inspector runs this over every Explorer's polygons (not only its own areas) and reaches the
same groups and keepers from the same bundles, so a deposit two Explorers saw, assigned by each to
a different Inspector, is still planned by exactly one: the Inspector the keeper's area belongs to.

Pure: arrays and dataclasses, no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from explorer.config import MergeConfig
from explorer.model.polygon import overlap_in_plane


@dataclass
class Sighting:
    """One Explorer's polygon in the common frame: corners (4, 3) float64, normal (3,) unit,
    centroid (3,), metres; `views`, the camera frames its deposit box was seen in; `points`, the map
    points supporting the polygon."""

    explorer_id: str
    deposit_id: int
    part: int
    mineral: str
    corners: np.ndarray
    normal: np.ndarray
    centroid: np.ndarray
    views: int
    points: int


@dataclass
class MergedDeposit:
    """One deposit of the fleet: `keep`, indices of the sightings planned (the keeper Explorer's
    polygons of the group), `sources`, every (explorer_id, deposit_id) of the group, keeper first,
    then sorted; `members`, every sighting index of the group."""

    keep: list[int]
    sources: list[tuple[str, int]]
    members: list[int] = field(default_factory=list)

    @property
    def duplicated(self) -> bool:
        return len({explorer for explorer, _ in self.sources}) > 1


def same_deposit(a: Sighting, b: Sighting, config: MergeConfig) -> bool:
    """True when two sightings of different Explorers are one deposit (module docstring)."""
    if a.explorer_id == b.explorer_id or a.mineral != b.mineral:
        return False
    cos = float(np.clip(a.normal @ b.normal, -1.0, 1.0))
    if np.degrees(np.arccos(cos)) > config.max_normal_deg:
        return False
    gap = abs(float((b.centroid - a.centroid) @ a.normal))
    if gap > config.max_plane_gap_m:
        return False
    inter, area_a, area_b = overlap_in_plane(a.corners, b.corners, a.normal, a.centroid)
    smaller = min(area_a, area_b)
    return smaller > 0 and inter / smaller >= config.min_overlap


def merge_sightings(sightings: Sequence[Sighting], config: MergeConfig | None = None) -> list[MergedDeposit]:
    """Groups of sightings that are one deposit, each with the polygons to plan and its sources.
    Deterministic: the same sightings in any order give the same groups and keepers (sorted by
    their keeper's (explorer_id, deposit_id, part))."""
    config = config or MergeConfig()
    n = len(sightings)
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    # Candidate pairs by centroid distance first: a polygon is a few metres across at most.
    if n:
        from scipy.spatial import cKDTree

        centroids = np.array([s.centroid for s in sightings], np.float64)
        reach = max(float(np.max([np.linalg.norm(s.corners - s.centroid, axis=1).max() for s in sightings])), 0.1)
        for i, j in sorted(cKDTree(centroids).query_pairs(2 * reach)):
            if same_deposit(sightings[i], sightings[j], config):
                parent[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    out = []
    for members in groups.values():
        by_explorer: dict[str, list[int]] = {}
        for i in members:
            by_explorer.setdefault(sightings[i].explorer_id, []).append(i)

        keeper = min(by_explorer, key=lambda e, groups=by_explorer: _observed(sightings, groups[e], e))
        keep = sorted(by_explorer[keeper], key=lambda i: (sightings[i].deposit_id, sightings[i].part))
        named = {(sightings[i].explorer_id, sightings[i].deposit_id) for i in members}
        first = [(keeper, d) for d in sorted({sightings[i].deposit_id for i in keep})]
        sources = first + sorted(named - set(first))
        out.append(MergedDeposit(keep=keep, sources=sources, members=sorted(members)))
    out.sort(
        key=lambda m: (sightings[m.keep[0]].explorer_id, sightings[m.keep[0]].deposit_id, sightings[m.keep[0]].part)
    )
    return out


def _observed(sightings: Sequence[Sighting], own: list[int], explorer: str) -> tuple[int, int, str]:
    """Sort key of the better-observed rule, best first: more views, more points, lower id."""
    return (-max(sightings[i].views for i in own), -sum(sightings[i].points for i in own), explorer)


def bundle_sightings(bundle, world_from_odom: np.ndarray, explorer_id: str | None = None) -> list[Sighting]:
    """The sightings of one HandoverBundle's polygons, moved into the common frame by
    world_from_odom (4, 4) T_world_odom; views from the scene graph's deposit boxes; named by
    `explorer_id` (default the bundle's own)."""
    R, t = np.asarray(world_from_odom, np.float64)[:3, :3], np.asarray(world_from_odom, np.float64)[:3, 3]
    views = {d.deposit_id: d.box.n_observations for d in bundle.scene_graph.deposits}
    return [
        Sighting(
            explorer_id=explorer_id or bundle.explorer_id,
            deposit_id=p.deposit_id,
            part=p.part,
            mineral=p.mineral,
            corners=np.asarray(p.corners, np.float64) @ R.T + t,
            normal=np.asarray(p.normal, np.float64) @ R.T,
            centroid=np.asarray(p.centroid, np.float64) @ R.T + t,
            views=int(views.get(p.deposit_id, 0)),
            points=int(p.n_points),
        )
        for p in bundle.polygons
    ]
