"""The three-level scene graph (mine -> areas -> deposits) and the inspector assignment
(paper III-E). Plain dataclasses: the graph knows nothing of how it is sent.

Rules chosen here:
- Areas: single-linkage clustering of the deposit (polygon) centroids at `area_linkage_m`
  (scipy), i.e. two deposits share an area when a chain of deposits links them with every hop
  shorter than the linkage distance. Area ids are numbered by their first deposit.
- Area density = total polygon area (m^2) / horizontal footprint (m^2), where the footprint is
  the x-y extent of the area's polygon corners with each side clamped to at least
  `density_min_side_m`: square metres of mineral per square metre of drift floor, which is what
  an inspector drives over. Priority 1 = densest; ties by total polygon area, then area id.
- Assignment to k inspectors: areas are ordered along the principal axis of their centroids
  (the drift's main direction; ties by area id) and cut into k contiguous runs that minimise
  the largest run's total polygon area (the inspection workload), by exact dynamic programming.
  Contiguity keeps each inspector's areas together; k larger than the number of areas leaves
  the extra inspectors with nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage

from explorer.config import PlanConfig
from explorer.model.polygon import Polygon


@dataclass
class DepositNode:
    """Leaf: one polygon. deposit_id is the node id (index in the graph's deposit list);
    box_id the Track box it was fitted to (a split box gives several nodes)."""

    deposit_id: int
    area_id: int
    box_id: int
    label: int
    polygon: Polygon


@dataclass
class AreaNode:
    """A spatially coherent group of deposits. centroid: (3,) polygon-area-weighted mean of the
    deposit centroids; extent_min / extent_max: (3,) AABB of their corners, metres;
    polygon_area: m^2; footprint: m^2; density: polygon_area / footprint; priority: 1 = first."""

    area_id: int
    deposit_ids: list[int]
    centroid: np.ndarray
    extent_min: np.ndarray
    extent_max: np.ndarray
    polygon_area: float
    footprint: float
    density: float
    priority: int = 0
    inspector: int = 0


@dataclass
class MineNode:
    """Root. extent_min / extent_max: (3,) AABB of every polygon corner (zeros when empty)."""

    mine_id: str
    area_ids: list[int]
    extent_min: np.ndarray
    extent_max: np.ndarray


@dataclass
class SceneGraph:
    mine: MineNode
    areas: list[AreaNode] = field(default_factory=list)
    deposits: list[DepositNode] = field(default_factory=list)
    n_inspectors: int = 1

    def areas_by_priority(self) -> list[AreaNode]:
        return sorted(self.areas, key=lambda a: a.priority)

    def deposits_of(self, area_id: int) -> list[DepositNode]:
        return [self.deposits[i] for i in self.areas[area_id].deposit_ids]

    def areas_of_inspector(self, inspector: int) -> list[AreaNode]:
        """The inspector's areas in priority order."""
        return [a for a in self.areas_by_priority() if a.inspector == inspector]


def group_areas(centroids: np.ndarray, linkage_m: float) -> np.ndarray:
    """(N, 3) centroids -> (N,) int64 area index 0..A-1, numbered by first member."""
    c = np.asarray(centroids, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"centroids must be (N, 3), got {c.shape}")
    if c.shape[0] == 0:
        return np.zeros(0, np.int64)
    if c.shape[0] == 1:
        return np.zeros(1, np.int64)
    raw = fcluster(linkage(c, method="single"), t=linkage_m, criterion="distance")
    # fcluster merges at distance <= t; renumber by first appearance for stable ids.
    _, first = np.unique(raw, return_index=True)
    order = {raw[i]: k for k, i in enumerate(sorted(first))}
    return np.array([order[r] for r in raw], np.int64)


def principal_order(centroids: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(A, 3) points -> (A,) indices sorted along their (weighted) principal axis; the axis sign
    is fixed so that its largest component is positive, ties keep index order."""
    c = np.asarray(centroids, dtype=np.float64)
    if c.shape[0] <= 1:
        return np.arange(c.shape[0])
    w = np.ones(c.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    w = np.where(w > 0, w, 1e-12)
    mean = np.average(c, axis=0, weights=w)
    _, _, vt = np.linalg.svd((c - mean) * np.sqrt(w)[:, None], full_matrices=False)
    axis = vt[0]
    if axis[np.argmax(np.abs(axis))] < 0:
        axis = -axis
    return np.lexsort((np.arange(c.shape[0]), (c - mean) @ axis))


def balanced_contiguous_partition(loads: Sequence[float], k: int) -> list[int]:
    """Cut loads (in order) into k contiguous runs minimising the largest run sum; returns the
    run index (0..k-1) of each item. Exact O(k n^2) dynamic programming; among equal optima the
    earliest cuts win (deterministic)."""
    x = np.asarray(loads, dtype=np.float64)
    n = x.size
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if n == 0:
        return []
    k_eff = min(k, n)
    prefix = np.r_[0.0, np.cumsum(x)]
    INF = np.inf
    cost = np.full((k_eff + 1, n + 1), INF)
    cut = np.zeros((k_eff + 1, n + 1), np.int64)
    cost[0, 0] = 0.0
    for j in range(1, k_eff + 1):
        for i in range(j, n + 1):
            t = np.arange(j - 1, i)
            cand = np.maximum(cost[j - 1, t], prefix[i] - prefix[t])
            best = int(np.argmin(cand))  # first minimum = earliest cut
            cost[j, i], cut[j, i] = cand[best], t[best]
    runs = np.zeros(n, np.int64)
    i = n
    for j in range(k_eff, 0, -1):
        t = cut[j, i]
        runs[t:i] = j - 1
        i = t
    return runs.tolist()


def build_scene_graph(polygons: Sequence[Polygon], config: PlanConfig, mine_id: str = "mine") -> SceneGraph:
    """Polygons (any order; kept as given) -> SceneGraph with areas, priorities, inspectors."""
    polys = list(polygons)
    if not polys:
        return SceneGraph(MineNode(mine_id, [], np.zeros(3), np.zeros(3)), n_inspectors=config.n_inspectors)
    centroids = np.array([p.centroid for p in polys])
    area_of = group_areas(centroids, config.area_linkage_m)
    deposits = [DepositNode(i, int(area_of[i]), p.deposit_id, p.label, p) for i, p in enumerate(polys)]
    areas: list[AreaNode] = []
    side = config.density_min_side_m
    for a in range(int(area_of.max()) + 1):
        members = np.flatnonzero(area_of == a).tolist()
        corners = np.concatenate([polys[i].corners for i in members])
        area_m2 = np.array([polys[i].area for i in members])
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        footprint = float(np.prod(np.maximum(hi[:2] - lo[:2], side)))
        total = float(area_m2.sum())
        w = area_m2 if total > 0 else np.ones(len(members))
        areas.append(
            AreaNode(
                area_id=a,
                deposit_ids=members,
                centroid=np.average(centroids[members], axis=0, weights=w),
                extent_min=lo,
                extent_max=hi,
                polygon_area=total,
                footprint=footprint,
                density=total / footprint,
            )
        )
    ranked = sorted(areas, key=lambda ar: (-ar.density, -ar.polygon_area, ar.area_id))
    for rank, ar in enumerate(ranked, start=1):
        ar.priority = rank
    order = principal_order(np.array([ar.centroid for ar in areas]), np.array([ar.polygon_area for ar in areas]))
    runs = balanced_contiguous_partition([areas[i].polygon_area for i in order], config.n_inspectors)
    for i, r in zip(order, runs, strict=True):
        areas[i].inspector = int(r)
    all_corners = np.concatenate([p.corners for p in polys])
    mine = MineNode(mine_id, [ar.area_id for ar in areas], all_corners.min(axis=0), all_corners.max(axis=0))
    return SceneGraph(mine, areas, deposits, config.n_inspectors)
