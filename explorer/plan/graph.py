"""The three-level scene graph (mine -> areas -> deposits) and the inspector assignment
(paper III-E). Plain dataclasses: the graph knows nothing of how it is sent.

Rules chosen here:
- Deposit ids are Track's: a deposit is one Track box (its id survives merges: the smallest,
  oldest id) or the collinear fragments of one vein (the smallest member id), and `part`
  numbers its polygons (a split deposit has several). So ids are stable across versions: a
  deposit keeps its id until it is merged into an older one. (deposit_id, part) is unique.
- Areas: single-linkage clustering of the polygon centroids at `area_linkage_m`, i.e. two
  polygons share an area when a chain of polygons links them with every hop at most the
  linkage distance; the parts of one deposit always share its area. Computed from the pairs
  within the linkage distance (a k-d tree, `cKDTree.query_pairs`) and their connected
  components, never a dense distance matrix: the cost follows the pairs, not N^2. An area's id
  is its smallest deposit id, so it too survives versions in which its deposits do (an area
  that merges with another takes the older one's id, one that splits keeps it on the part
  holding that deposit).
- Areas are capped in extent: an area whose deposits' centroids spread over more than
  `area_max_extent_m` along its principal horizontal axis (single linkage chains deposits met
  every few metres along a whole drift) is cut there into consecutive pieces, each spanning at
  most that much, a new piece starting at the first deposit beyond it; each piece is an area
  (its id its smallest deposit id). An area stays something one Inspector visits in one go.
- Area density, as the paper ranks areas, = deposits per metre of drift: the number of the
  area's deposits over its *length* (the extent of its polygon corners along its principal
  horizontal axis, so a diagonal drift is not inflated), the length clamped to at least
  `density_min_length_m`. An isolated detection is thereby demoted whatever its size: one
  4 m vein alone scores 1 / 5 m, four pockets over 6 m score 4 / 6 m. Priority 1 = densest;
  ties by more deposits, then total polygon area, then area id.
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
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from explorer.config import PlanConfig
from explorer.model.polygon import Polygon


@dataclass
class DepositNode:
    """Leaf: one polygon. deposit_id: the deposit's Track box id (stable across versions, see
    the module docstring); part: the polygon's index within its deposit (a split deposit gives
    several nodes, parts 0, 1, ...); box_id: the Track box it was fitted to (= deposit_id)."""

    deposit_id: int
    area_id: int
    box_id: int
    label: int
    polygon: Polygon
    part: int = 0


@dataclass
class AreaNode:
    """A spatially coherent group of deposits. area_id: its smallest deposit id; deposit_ids:
    its deposits' ids, ascending (each once, however many parts); centroid: (3,)
    polygon-area-weighted mean of the polygon centroids; extent_min / extent_max: (3,) AABB of their corners, metres;
    polygon_area: m^2; length: m along the area's principal horizontal axis (clamped to
    density_min_length_m); density: deposits per metre of length; priority: 1 = first."""

    area_id: int
    deposit_ids: list[int]
    centroid: np.ndarray
    extent_min: np.ndarray
    extent_max: np.ndarray
    polygon_area: float
    length: float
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

    def area(self, area_id: int) -> AreaNode:
        """The area with this id (KeyError if none)."""
        for a in self.areas:
            if a.area_id == area_id:
                return a
        raise KeyError(f"no area {area_id}; ids: {[a.area_id for a in self.areas]}")

    def deposits_of(self, area_id: int) -> list[DepositNode]:
        """The deposit nodes (polygons) of one area, in graph order."""
        return [d for d in self.deposits if d.area_id == area_id]

    def areas_of_inspector(self, inspector: int) -> list[AreaNode]:
        """The inspector's areas in priority order."""
        return [a for a in self.areas_by_priority() if a.inspector == inspector]


def group_areas(centroids: np.ndarray, linkage_m: float, together: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) centroids -> (N,) int64 area index 0..A-1, numbered by first member.

    Single linkage at linkage_m: i and j share an area when a chain of centroids links them
    with every hop at most linkage_m (scipy's `fcluster(linkage(c, "single"), linkage_m,
    "distance")` partition, which the tests check). together: optional (N,) ints, items with
    equal values also share an area (the parts of one deposit). The pairs within linkage_m come
    from a k-d tree and the areas are their connected components: memory and time follow the
    number of close pairs, not N^2."""
    c = np.asarray(centroids, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"centroids must be (N, 3), got {c.shape}")
    n = c.shape[0]
    if n <= 1:
        return np.zeros(n, np.int64)
    pairs = cKDTree(c).query_pairs(linkage_m, output_type="ndarray")
    if together is not None:
        t = np.asarray(together)
        if t.shape != (n,):
            raise ValueError(f"together must be ({n},), got {t.shape}")
        order = np.argsort(t, kind="stable")
        same = t[order][1:] == t[order][:-1]
        pairs = np.concatenate([pairs, np.stack([order[:-1][same], order[1:][same]], axis=1)])
    graph = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, raw = connected_components(graph, directed=False)
    # Renumber by first appearance, whatever numbering the components came with.
    _, first = np.unique(raw, return_index=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[raw]


def _horizontal_axis(xy: np.ndarray) -> np.ndarray:
    """(N, 2) points -> (2,) unit principal direction (x when they have no spread)."""
    centred = xy - xy.mean(axis=0)
    if len(xy) < 2 or not np.any(centred):
        return np.array([1.0, 0.0])
    return np.linalg.svd(centred, full_matrices=False)[2][0]


def horizontal_length(points: np.ndarray) -> float:
    """(N, 3) points -> their extent (m) along their principal horizontal (x-y) axis."""
    xy = np.asarray(points, np.float64)[:, :2]
    along = xy @ _horizontal_axis(xy)
    return float(along.max() - along.min()) if len(xy) else 0.0


def cap_extent(group: np.ndarray, centroids: np.ndarray, ids: np.ndarray, max_extent_m: float) -> np.ndarray:
    """(N,) area index, (N, 3) polygon centroids, (N,) deposit ids -> (N,) area index (0..A'-1,
    numbered by first member) where every area whose deposits spread over more than
    `max_extent_m` along its principal horizontal axis is cut into consecutive pieces, each
    spanning at most `max_extent_m` of deposit centroids (a piece starts at the first deposit
    beyond its first one's reach). The polygons of one deposit stay together."""
    group = np.asarray(group, np.int64)
    if not group.size:
        return group.copy()
    out = group.copy()
    next_label = int(group.max()) + 1
    # One stable sort by area, then each area's members are a slice in index order: O(N log N),
    # where one `group == g` scan per area was O(N A).
    by_area = np.argsort(group, kind="stable")
    bounds = np.flatnonzero(np.r_[True, group[by_area][1:] != group[by_area][:-1], True])
    for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
        members = by_area[a:b]
        g = group[members[0]]
        deposit_ids, inverse = np.unique(ids[members], return_inverse=True)
        if len(deposit_ids) < 2:
            continue
        centres = np.zeros((len(deposit_ids), 3))
        np.add.at(centres, inverse, centroids[members])
        centres /= np.bincount(inverse)[:, None]
        along = centres[:, :2] @ _horizontal_axis(centres[:, :2])
        if along.max() - along.min() <= max_extent_m:
            continue
        order = np.argsort(along, kind="stable")
        piece = np.empty(len(deposit_ids), np.int64)
        start, label = along[order[0]], int(g)
        for k in order:
            if along[k] - start > max_extent_m:
                start, label = along[k], next_label
                next_label += 1
            piece[k] = label
        out[members] = piece[inverse]
    _, first = np.unique(out, return_index=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[np.unique(out, return_inverse=True)[1]]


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
    """Polygons (any order; kept as given) -> SceneGraph with areas, priorities, inspectors.
    Each polygon's deposit_id and plane_index name its node (deposit_id, part); ValueError if
    two polygons have the same pair."""
    polys = list(polygons)
    if not polys:
        return SceneGraph(MineNode(mine_id, [], np.zeros(3), np.zeros(3)), n_inspectors=config.n_inspectors)
    ids = np.array([int(p.deposit_id) for p in polys], np.int64)
    parts = np.array([int(p.plane_index) for p in polys], np.int64)
    if len(set(zip(ids.tolist(), parts.tolist(), strict=True))) != len(polys):
        raise ValueError("two polygons have the same (deposit_id, part)")
    centroids = np.array([p.centroid for p in polys])
    group = cap_extent(
        group_areas(centroids, config.area_linkage_m, together=ids), centroids, ids, config.area_max_extent_m
    )
    # An area's id is its smallest deposit id (stable across versions, module docstring).
    area_ids = np.full(int(group.max()) + 1, np.iinfo(np.int64).max)
    np.minimum.at(area_ids, group, ids)
    area_of = area_ids[group]
    deposits = [
        DepositNode(int(ids[i]), int(area_of[i]), int(ids[i]), p.label, p, int(parts[i])) for i, p in enumerate(polys)
    ]
    areas: list[AreaNode] = []
    corners_all = np.array([p.corners for p in polys])  # (N, 4, 3)
    area_m2_all = np.array([p.area for p in polys])
    order = np.argsort(area_of, kind="stable")
    bounds = np.flatnonzero(np.r_[True, area_of[order][1:] != area_of[order][:-1], True])
    for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
        members = order[start:stop]
        corners = corners_all[members].reshape(-1, 3)
        area_m2 = area_m2_all[members]
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        length = max(horizontal_length(corners), config.density_min_length_m)
        total = float(area_m2.sum())
        w = area_m2 if total > 0 else np.ones(len(members))
        deposit_ids = sorted(set(ids[members].tolist()))
        areas.append(
            AreaNode(
                area_id=int(area_of[members[0]]),
                deposit_ids=deposit_ids,
                centroid=np.average(centroids[members], axis=0, weights=w),
                extent_min=lo,
                extent_max=hi,
                polygon_area=total,
                length=length,
                density=len(deposit_ids) / length,
            )
        )
    ranked = sorted(areas, key=lambda ar: (-ar.density, -len(ar.deposit_ids), -ar.polygon_area, ar.area_id))
    for rank, ar in enumerate(ranked, start=1):
        ar.priority = rank
    along = principal_order(np.array([ar.centroid for ar in areas]), np.array([ar.polygon_area for ar in areas]))
    runs = balanced_contiguous_partition([areas[i].polygon_area for i in along], config.n_inspectors)
    for i, r in zip(along, runs, strict=True):
        areas[i].inspector = int(r)
    all_corners = corners_all.reshape(-1, 3)
    mine = MineNode(mine_id, [ar.area_id for ar in areas], all_corners.min(axis=0), all_corners.max(axis=0))
    return SceneGraph(mine, areas, deposits, config.n_inspectors)
