"""Inspection polygons from deposit points (paper III-D).

For one deposit (world-frame points + the mean position it was seen from):
1. plane by RANSAC + least-squares refit (`explorer.model.plane`), normal oriented towards the
   viewpoint (free space);
2. points projected onto the plane - the inliers, or with `polygon_support` "deposit" all the
   deposit's points (paper eqs. 5-7; optionally only those within `polygon_band_m` of the
   plane), while the plane itself is always fitted to the inliers; basis (e1, e2) by
   Gram-Schmidt of the world axis least aligned with the normal, e2 = n x e1, so (e1, e2, n)
   is right-handed;
3. 2D coordinates about the projection centroid (the mean of the projected points, on the
   plane: the schema's `centroid`); minimum-area rectangle by OpenCV (`cv2.minAreaRect`,
   float32); its orientation is kept but its extents are recomputed in float64 from the
   points, so the rectangle covers every projected point exactly;
4. corners lifted to 3D, ordered counter-clockwise seen from the normal side, starting at
   the (min u, min v) corner, with corners[1] - corners[0] along the longer side.

Split rule: if the first plane explains less than `split_inlier_ratio` of the points and the
whole deposit, projected on that plane, covers more than `split_min_area_m2`, the deposit is
not one plane (a wall corner, a curved face): planes are taken off one after another by
sequential RANSAC on the remaining points, up to `max_planes`, each kept while it has at least
`min_points` inliers.

Curved, not folded: a large deposit is split only if its points are also far from a slab
(`flatness`, sqrt(lambda3 / lambda2), at least `split_min_flatness`). A patch on a gently curved
wall is thin against its breadth (0.15-0.24 measured on GM-KUM), and sequential RANSAC cuts it
into bands and parallel layers - on GM-KUM seed 1 two patches became four polygons each, the
later ones with 2-10 % of the points spread over the whole patch and normals 30-60 degrees off;
a deposit folded over a drift corner is not (0.7 at 90 degrees). Such a patch is oriented by
the surface under it as a whole, like a small non-planar one (below).

Tilted facets: a deposit whose first plane explains at least `split_inlier_ratio` of its points
is one plane, unless that plane is more than `plane_max_tilt_deg` from the least-squares plane of
all its points and the deposit is not folded: on a patch over a bend of a curved wall (GM-KUM)
the plane holds 65-71 % of the points and is one facet, 15-20 degrees from the patch, while the
least-squares plane and the map surface under it are within 3 degrees of the true face. Such a
patch is oriented by the surface under it, like a curved one.

Surface-oriented deposits: a deposit whose points are elongated (sqrt(lambda2 / lambda1) below
`strip_max_elongation`, a vein) is not given its own RANSAC plane, which is undetermined about
the strip's axis; nor is a deposit whose first plane explains less than `split_inlier_ratio`
but which is too small to split (a patch on a curved wall, of which the plane catches one
facet). Given the map points around such a deposit, its normal is that of the map surface
under it (`explorer.model.surface`), its polygon the rectangle of its points within
`strip_inlier_m` of the plane with that normal through their centroid, and it is not split.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from explorer.config import ModelConfig
from explorer.model.fragments import collinear_groups, merge_group
from explorer.model.plane import PlaneFitError, fit_plane, orient_normal
from explorer.model.surface import elongation, flatness, surface_normal


@dataclass
class Polygon:
    """One inspection polygon, world frame, metres.

    corners: (4, 3) float64, counter-clockwise seen from the normal side. normal: (3,) unit,
    towards free space. centroid: (3,) projection centroid on the plane of the points the
    rectangle is fitted to (the inliers, or the deposit's points: `ModelConfig.polygon_support`).
    area: m^2 of the rectangle; length >= width its sides. e1, e2: (3,) in-plane basis.
    n_points: inlier points (voxel centroids); n_raw_points: raw LiDAR points they average;
    inlier_ratio: inliers / all points of the deposit. bbox_min / bbox_max: (3,) AABB of the
    points the rectangle is fitted to (unprojected).
    deposit_id: the Track box it came from; plane_index: 0 for the first plane of the box.
    member_box_ids: every Track box it was fitted from, ascending (several for the collinear
    fragments of one vein; deposit_id is the smallest).
    """

    corners: np.ndarray
    normal: np.ndarray
    centroid: np.ndarray
    area: float
    length: float
    width: float
    e1: np.ndarray
    e2: np.ndarray
    n_points: int
    n_raw_points: float
    inlier_ratio: float
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    label: int = 0
    deposit_id: int = 0
    plane_index: int = 0
    mean_confidence: float = 0.0
    plane_d: float = 0.0
    member_box_ids: tuple[int, ...] = ()


def plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normal (3,) -> in-plane orthonormal (e1, e2) with e1 x e2 = n.

    e1 is the world axis least aligned with n, made orthogonal to n (Gram-Schmidt): for a wall
    (horizontal normal) that is z or the horizontal axis along the wall, so e1, e2 follow the
    drift's natural directions.
    """
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    axis = np.eye(3)[int(np.argmin(np.abs(n)))]
    e1 = axis - (axis @ n) * n
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def min_area_rectangle(xy: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(N >= 1, 2) points -> (corners (4, 2) float64 counter-clockwise, length, width).

    Orientation from `cv2.minAreaRect`; extents recomputed in float64 so every point lies in
    the rectangle (up to rounding of the final multiply-adds); corners[1] - corners[0] is along
    the longer side; start corner = (min u, min v) of the rectangle's own axes.
    """
    p = np.asarray(xy, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] == 0:
        raise ValueError(f"xy must be (N >= 1, 2), got {p.shape}")
    origin = p.mean(axis=0)
    q = p - origin
    box = cv2.boxPoints(cv2.minAreaRect(q.astype(np.float32))).astype(np.float64)
    edges = [box[1] - box[0], box[2] - box[1]]
    u = max(edges, key=lambda e: float(np.hypot(*e)))
    if np.hypot(*u) < 1e-12:
        u = np.array([1.0, 0.0])
    u = u / np.hypot(*u)
    if np.ptp(q @ np.array([-u[1], u[0]])) > np.ptp(q @ u):
        # cv2 and the float64 extents can disagree on which side is longer for near-squares.
        u = np.array([-u[1], u[0]])
    if u[0] < 0 or (u[0] == 0 and u[1] < 0):
        u = -u
    v = np.array([-u[1], u[0]])
    a, b = q @ u, q @ v
    lo_u, hi_u, lo_v, hi_v = a.min(), a.max(), b.min(), b.max()
    uv = np.array([[lo_u, lo_v], [hi_u, lo_v], [hi_u, hi_v], [lo_u, hi_v]])
    corners = origin + uv[:, :1] * u + uv[:, 1:] * v
    return corners, float(hi_u - lo_u), float(hi_v - lo_v)


def _polygon(
    points: np.ndarray,
    inliers: np.ndarray,
    normal: np.ndarray,
    d: float,
    n_total: int,
    weights: np.ndarray | None,
    confidence: np.ndarray | None,
    support: np.ndarray | None = None,
) -> Polygon:
    """The polygon of the plane n.x + d = 0 (normal (3,) unit, d metres) through `inliers`
    (indices into points (N, 3)): rectangle and centroid from the projections on the plane of
    points[support] (default: the inliers; paper eqs. 5-7), counts and confidence from the
    inliers. The centroid is the mean of the projections, so it lies on the plane."""
    inl = points[inliers]
    sup = inl if support is None else points[support]
    mean = sup.mean(axis=0)
    centroid = mean - (normal @ mean + d) * normal
    e1, e2 = plane_basis(normal)
    rel = sup - centroid
    xy = np.stack([rel @ e1, rel @ e2], axis=1)
    c2, length, width = min_area_rectangle(xy)
    # The 2D frame sits on the plane through the centroid, so lifting needs no offset along n.
    corners = centroid + c2[:, :1] * e1 + c2[:, 1:] * e2
    return Polygon(
        corners=corners,
        normal=normal,
        centroid=centroid,
        area=length * width,
        length=length,
        width=width,
        e1=e1,
        e2=e2,
        n_points=int(inliers.size),
        n_raw_points=float(weights[inliers].sum()) if weights is not None else float(inliers.size),
        inlier_ratio=inliers.size / n_total,
        bbox_min=sup.min(axis=0),
        bbox_max=sup.max(axis=0),
        mean_confidence=float(np.average(confidence[inliers], weights=None if weights is None else weights[inliers]))
        if confidence is not None
        else 0.0,
        plane_d=float(d),
    )


def polygon_support(points: np.ndarray, normal: np.ndarray, d: float, config: ModelConfig) -> np.ndarray | None:
    """Indices of the deposit's points (N, 3) that make the rectangle and centroid of its one
    RANSAC plane n.x + d = 0: None (= the inliers) for `polygon_support` "inliers", else every
    point, or those within `polygon_band_m` (never less than the inliers' delta) of the plane."""
    if config.polygon_support == "inliers":
        return None
    if config.polygon_band_m <= 0.0:
        return np.arange(points.shape[0])
    band = max(config.polygon_band_m, config.ransac_delta_m)
    return np.flatnonzero(np.abs(points @ normal + d) <= band)


def is_strip(points: np.ndarray, config: ModelConfig, weights: np.ndarray | None = None) -> bool:
    """The deposit's points (N, 3) are elongated enough to be oriented by their surface."""
    p = np.asarray(points, dtype=np.float64)
    return (
        config.strip_max_elongation > 0 and p.shape[0] >= 3 and elongation(p, weights)[0] < config.strip_max_elongation
    )


def _surface_polygon(
    p: np.ndarray,
    viewpoint: np.ndarray,
    surface: np.ndarray,
    config: ModelConfig,
    weights: np.ndarray | None,
    confidence: np.ndarray | None,
) -> Polygon | None:
    """The polygon in the plane through the points' centroid with the surface's normal."""
    normal = surface_normal(p, surface, config.surface_radius_m, viewpoint, config.surface_min_neighbours)
    if normal is None:
        return None
    inliers = np.flatnonzero(np.abs((p - p.mean(axis=0)) @ normal) <= config.strip_inlier_m)
    if inliers.size < config.min_points:
        return None
    return _polygon(p, inliers, normal, float(-normal @ p[inliers].mean(axis=0)), p.shape[0], weights, confidence)


def _tilted_facet(p: np.ndarray, normal: np.ndarray, weights: np.ndarray | None, config: ModelConfig) -> bool:
    """The deposit's RANSAC plane (unit normal (3,)) explains most of its points (N, 3) but is
    more than `plane_max_tilt_deg` from their least-squares plane, and the deposit is not folded
    (flatness below `split_min_flatness`): on a curved patch the plane caught one facet. The
    least-squares plane is of the points RANSAC saw, unweighted like it."""
    if config.plane_max_tilt_deg <= 0 or p.shape[0] < 3:
        return False
    _, _, vt = np.linalg.svd(p - p.mean(axis=0), full_matrices=False)
    tilt = float(np.degrees(np.arccos(min(1.0, abs(float(vt[2] @ normal))))))
    return tilt > config.plane_max_tilt_deg and flatness(p, weights) < config.split_min_flatness


def fit_polygons(
    points: np.ndarray,
    viewpoint: np.ndarray,
    config: ModelConfig,
    weights: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
    seed: int = 0,
    surface: np.ndarray | Callable[[], np.ndarray] | None = None,
) -> list[Polygon]:
    """Polygons of one deposit.

    points: (N, 3) world frame, metres; viewpoint: (3,) where it was seen from (mean sensor
    position); weights / confidence: optional (N,) per point (raw-point counts, mean c);
    surface: optional (M, 3) map points around the deposit (world, metres), or a function
    returning them (called only when needed), which orient a strip-like deposit and a small
    non-planar one (see the module docstring); without them, or where they are too sparse,
    such a deposit gets its RANSAC plane like any other.
    Returns [] below `min_points`, one polygon normally, several after a split.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {p.shape}")
    n_total = p.shape[0]
    if n_total < config.min_points:
        return []
    viewpoint = np.asarray(viewpoint, dtype=np.float64)
    around = (lambda: surface() if callable(surface) else surface) if surface is not None else None
    if around is not None and is_strip(p, config, weights):
        strip = _surface_polygon(p, viewpoint, around(), config, weights, confidence)
        if strip is not None:
            return [strip]
    fit = lambda q, k: fit_plane(  # noqa: E731
        q,
        config.ransac_delta_m,
        config.ransac_iterations,
        config.ransac_backend,
        seed + k,
        max_points=config.ransac_max_points,
    )
    try:
        plane = fit(p, 0)
    except PlaneFitError:
        return []
    normal, d = orient_normal(plane.normal, plane.d, viewpoint)
    first = _polygon(p, plane.inliers, normal, d, n_total, weights, confidence)
    support = polygon_support(p, normal, d, config)
    # One polygon for the whole deposit: its rectangle from the deposit's points (eqs. 5-7) when
    # so configured; a split keeps each face's inliers (the other faces' points are not on it).
    whole = first if support is None else _polygon(p, plane.inliers, normal, d, n_total, weights, confidence, support)
    if first.inlier_ratio >= config.split_inlier_ratio:
        if around is not None and _tilted_facet(p, normal, weights, config):
            curved = _surface_polygon(p, viewpoint, around(), config, weights, confidence)
            if curved is not None:
                return [curved]
        return [whole]
    e1, e2 = first.e1, first.e2
    rel = p - first.centroid
    _, length, width = min_area_rectangle(np.stack([rel @ e1, rel @ e2], 1))
    if length * width <= config.split_min_area_m2 or flatness(p, weights) < config.split_min_flatness:
        # Not one plane, yet too small to be several faces, or too thin to be folded over an
        # edge (its points stay in a slab thin against its breadth): a patch on a curved or
        # rough wall, of which the plane caught one facet and further planes would catch
        # parallel layers and bands of it. The surface under it orients it as a whole.
        if around is not None:
            curved = _surface_polygon(p, viewpoint, around(), config, weights, confidence)
            if curved is not None:
                return [curved]
        return [whole]
    if config.max_planes == 1:
        return [whole]
    out = [first]
    # A mask, not np.setdiff1d: on a deposit of a whole drift wall (an over-labelling
    # segmenter, 260k points) each setdiff1d sorted the whole deposit again.
    left = np.ones(n_total, bool)
    left[plane.inliers] = False
    remaining = np.flatnonzero(left)
    for k in range(1, config.max_planes):
        if remaining.size < config.min_points:
            break
        try:
            plane = fit(p[remaining], k)
        except PlaneFitError:
            break
        if plane.inliers.size < config.min_points:
            break
        idx = remaining[plane.inliers]
        normal, d = orient_normal(plane.normal, plane.d, viewpoint)
        poly = _polygon(p, idx, normal, d, n_total, weights, confidence)
        poly.plane_index = k
        out.append(poly)
        left[idx] = False
        remaining = np.flatnonzero(left)
    return out


def fit_box(box, config: ModelConfig, seed: int = 0, surface: Callable[[], np.ndarray] | None = None) -> list[Polygon]:
    """Polygons of one deposit to fit: a Track `LabelledBox` or a `MergedBox` of collinear
    fragments (anything with box_id, label, points, weights, confidence, viewpoint). The seed
    is offset by the box id, so the result depends on this deposit alone (and its surface).
    Every polygon carries label, deposit_id = box_id and member_box_ids."""
    polys = fit_polygons(
        box.points, box.viewpoint, config, box.weights, box.confidence, seed + 7919 * int(box.box_id), surface
    )
    for poly in polys:
        poly.label = int(box.label)
        poly.deposit_id = int(box.box_id)
        poly.member_box_ids = tuple(getattr(box, "members", (int(box.box_id),)))
    return polys


def model_boxes(
    boxes: Iterable, config: ModelConfig, seed: int = 0, surface_of: Callable[[object], np.ndarray] | None = None
) -> list[Polygon]:
    """Polygons of Track's `LabelledBox`es (anything with box_id, label, points, weights,
    confidence, viewpoint), in the order given; seed is offset by the box id so a box's
    polygons do not depend on which other boxes exist - except that collinear fragments of one
    vein are fitted as one deposit (`explorer.model.fragments`), under the smallest member id.
    surface_of(box) -> (M, 3) map points around the box (anything with aabb_min / aabb_max),
    asked only for the boxes that need them (see `fit_polygons`). A from-scratch fit of every
    deposit: `explorer.model.incremental.IncrementalModel` gives the same result refitting only
    what changed."""
    out: list[Polygon] = []
    for box in (merge_group(g) for g in collinear_groups(list(boxes), config)):
        surface = (lambda b=box: surface_of(b)) if surface_of is not None else None
        out.extend(fit_box(box, config, seed, surface))
    return out


def _signed_area_2d(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return float(0.5 * (x @ np.roll(y, -1) - y @ np.roll(x, -1)))


def overlap_in_plane(
    a_corners: np.ndarray, b_corners: np.ndarray, normal: np.ndarray, centroid: np.ndarray
) -> tuple[float, float, float]:
    """Intersection and the two areas (m^2) of two convex quadrilaterals ((4, 3) each) after
    orthogonal projection onto the plane through `centroid` with `normal`."""
    e1, e2 = plane_basis(normal)
    origin = np.asarray(centroid, dtype=np.float64)

    def flat(c: np.ndarray) -> np.ndarray:
        rel = np.asarray(c, dtype=np.float64) - origin
        q = np.stack([rel @ e1, rel @ e2], 1)
        return q[::-1] if _signed_area_2d(q) < 0 else q

    a, b = flat(a_corners), flat(b_corners)
    area_a, area_b = abs(_signed_area_2d(a)), abs(_signed_area_2d(b))
    if area_a <= 0 or area_b <= 0:
        return 0.0, area_a, area_b
    inter, _ = cv2.intersectConvexConvex(a.astype(np.float32), b.astype(np.float32))
    return max(float(inter), 0.0), area_a, area_b
