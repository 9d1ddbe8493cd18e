"""Plan: single-linkage areas, density priorities, balanced contiguous inspector assignment."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from explorer.config import PlanConfig
from explorer.model import Polygon
from explorer.plan import (
    balanced_contiguous_partition,
    build_scene_graph,
    cap_extent,
    group_areas,
    horizontal_length,
    principal_order,
)


def _poly(centre, length=1.0, width=1.0, deposit_id=0, label=1, part=0):
    """Polygon on a wall facing -y at `centre`, sides along x (length) and z (width)."""
    c = np.asarray(centre, float)
    e1, e2 = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    corners = c + np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) @ np.stack([e1 * length / 2, e2 * width / 2])
    return Polygon(
        corners,
        np.array([0, -1.0, 0]),
        c,
        length * width,
        length,
        width,
        e1,
        e2,
        100,
        100.0,
        1.0,
        corners.min(0),
        corners.max(0),
        label=label,
        deposit_id=deposit_id,
        plane_index=part,
    )


def test_single_linkage_chains_and_separates():
    c = np.array([[0, 0, 0], [4, 0, 0], [8, 0, 0], [20, 0, 0], [24.9, 0, 0], [-30, 0, 0.0]])
    assert group_areas(c, 5.0).tolist() == [0, 0, 0, 1, 1, 2]
    assert group_areas(c, 3.0).tolist() == [0, 1, 2, 3, 4, 5]
    assert group_areas(c[:1], 5.0).tolist() == [0]
    assert group_areas(np.zeros((0, 3)), 5.0).tolist() == []


def test_density_priority_and_graph_structure():
    polys = [
        _poly([0, 0, 1], deposit_id=1),  # area 0: two deposits within 1 m (length clamped to 5 m)
        _poly([0.0, 0.0, 2.5], deposit_id=2),
        _poly([30, 0, 1], length=4.0, deposit_id=3),  # area 1: one 4 m vein alone
    ]
    g = build_scene_graph(polys, PlanConfig(area_linkage_m=5.0))
    # Deposit ids are the polygons' (Track's), area ids their smallest deposit id.
    assert [a.deposit_ids for a in g.areas] == [[1, 2], [3]] and [a.area_id for a in g.areas] == [1, 3]
    a0, a1 = g.areas
    assert a0.polygon_area == pytest.approx(2.0) and a0.length == pytest.approx(5.0)
    assert a0.density == pytest.approx(2 / 5.0)  # deposits per metre of drift
    assert a1.density == pytest.approx(1 / 5.0)
    assert (a0.priority, a1.priority) == (1, 2)
    np.testing.assert_allclose(a0.centroid, [0, 0, 1.75])
    assert [d.area_id for d in g.deposits] == [1, 1, 3] and [d.box_id for d in g.deposits] == [1, 2, 3]
    assert [d.deposit_id for d in g.deposits] == [1, 2, 3] and [d.part for d in g.deposits] == [0, 0, 0]
    assert g.mine.area_ids == [1, 3]
    np.testing.assert_allclose(g.mine.extent_max, [32, 0, 3.0])
    assert [d.polygon for d in g.deposits_of(1)] == polys[:2] and g.area(3) is a1
    assert build_scene_graph([], PlanConfig()).areas == []


def test_an_isolated_vein_is_demoted_below_pockets_spread_over_a_drift():
    """The paper ranks areas by the density of the deposits they hold, demoting isolated
    detections: one 4 x 0.3 m vein alone comes after four 0.5 m pockets spread over 6 m, although
    it has more polygon area per square metre of floor (the rule this replaced ranked it first)."""
    vein = _poly([40, 0, 1.5], length=4.0, width=0.3, deposit_id=1)
    pockets = [_poly([2.0 * k, 0, 1.5], length=0.5, width=0.5, deposit_id=10 + k) for k in range(4)]  # 0..6 m
    g = build_scene_graph([vein, *pockets], PlanConfig(area_linkage_m=5.0))
    first, second = g.areas_by_priority()
    assert first.deposit_ids == [10, 11, 12, 13] and second.deposit_ids == [1]
    assert first.density == pytest.approx(4 / 6.5) and second.density == pytest.approx(1 / 5.0)
    assert vein.area / 4.0 > sum(p.area for p in pockets) / 6.5  # the old m^2-per-floor rule ranked it first


def test_length_follows_a_diagonal_drift_not_its_bounding_box():
    along = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    pts = np.array([along * t + [0, 0, z] for t in (0.0, 3.0, 8.0) for z in (0.0, 2.0)])
    assert horizontal_length(pts) == pytest.approx(8.0)
    assert horizontal_length(pts[:1]) == 0.0


def test_areas_are_capped_in_extent_along_the_drift():
    """Deposits every 4 m along 60 m of a diagonal drift chain into one single-linkage area; the
    cap cuts it into consecutive pieces of at most 25 m of centroids, parts of a deposit kept."""
    d = np.array([3.0, 4.0, 0.0]) / 5.0
    centroids = np.array(
        [d * 4.0 * k + [0, 0, 1.5] for k in range(16)] + [d * 4.0 * 3 + [0, 0, 2.0]]
    )  # deposit 3 has two parts
    ids = np.array([*range(16), 3])
    group = group_areas(centroids, 5.0, together=ids)
    assert set(group.tolist()) == {0}
    capped = cap_extent(group, centroids, ids, 25.0)
    assert capped.tolist()[:16] == [0] * 7 + [1] * 7 + [2] * 2 and capped[16] == capped[3]  # 0-24 m, 28-52 m, 56-60 m
    assert cap_extent(group, centroids, ids, 100.0).tolist() == [0] * 17
    # Two such drifts, their polygons interleaved in the input: each capped as if alone.
    both = np.concatenate([centroids, centroids + [0.0, 0.0, 50.0]])[np.argsort(np.r_[0:34:2, 1:34:2])]
    both_ids = np.concatenate([ids, ids + 100])[np.argsort(np.r_[0:34:2, 1:34:2])]
    both_group = np.r_[0, 1][np.arange(34) % 2]
    both_capped = cap_extent(both_group, both, both_ids, 25.0)
    for side in (0, 1):
        alone = cap_extent(np.zeros(17, np.int64), both[side::2], both_ids[side::2], 25.0)
        _, pieces = np.unique(both_capped[side::2], return_inverse=True)
        assert (pieces == alone).all()
    assert cap_extent(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), 25.0).size == 0
    g = build_scene_graph(
        [_poly(c, deposit_id=int(i), part=int(k == 16)) for k, (c, i) in enumerate(zip(centroids, ids, strict=True))],
        PlanConfig(area_linkage_m=5.0, area_max_extent_m=25.0),
    )
    assert [a.area_id for a in g.areas] == [0, 7, 14] and [len(a.deposit_ids) for a in g.areas] == [7, 7, 2]


def test_assignment_is_balanced_and_spatially_contiguous():
    # Eight areas along a drift running diagonally in x-y, workloads 1..8 m^2.
    polys = [_poly([10 * i, 5 * i, 1], length=float(i + 1), deposit_id=i) for i in range(8)]
    g = build_scene_graph(polys[::-1], PlanConfig(area_linkage_m=2.0, n_inspectors=3))
    by_x = sorted(g.areas, key=lambda a: a.centroid[0])
    owners = [a.inspector for a in by_x]
    assert owners == sorted(owners)  # contiguous along the drift
    loads = [sum(a.polygon_area for a in g.areas if a.inspector == k) for k in range(3)]
    # Optimal max load for 1..8 in 3 contiguous runs is 15 (1-5 | 6,7 | 8 -> 15, 13, 8).
    assert max(loads) == pytest.approx(15.0)
    assert [a.area_id for a in g.areas_of_inspector(0)] == sorted(
        [a.area_id for a in g.areas if a.inspector == 0], key=lambda i: g.area(i).priority
    )
    # More inspectors than areas: one area each, extras idle.
    g = build_scene_graph(polys[:2], PlanConfig(area_linkage_m=2.0, n_inspectors=5))
    assert sorted(a.inspector for a in g.areas) == [0, 1]


def test_partition_known_answers():
    assert balanced_contiguous_partition([1, 1, 1, 1], 2) == [0, 0, 1, 1]
    assert balanced_contiguous_partition([5, 1, 1, 1, 1, 1], 2) == [0, 1, 1, 1, 1, 1]
    assert balanced_contiguous_partition([3], 4) == [0]
    assert balanced_contiguous_partition([], 2) == []
    with pytest.raises(ValueError, match="k must be"):
        balanced_contiguous_partition([1.0], 0)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.floats(0, 100), min_size=1, max_size=8), st.integers(1, 4))
def test_partition_is_optimal_against_brute_force(loads, k):
    runs = balanced_contiguous_partition(loads, k)
    assert runs == sorted(runs) and len(runs) == len(loads)
    got = max(sum(x for x, r in zip(loads, runs, strict=False) if r == j) for j in set(runs))
    n, kk = len(loads), min(k, len(loads))
    best = min(
        max(sum(loads[a:b]) for a, b in zip((0, *cuts), (*cuts, n), strict=False))
        for cuts in itertools.combinations(range(1, n), kk - 1)
    )
    assert got == pytest.approx(best, abs=1e-9)


def test_principal_order_follows_the_main_direction():
    c = np.array([[0, 0, 0], [-5, -5.1, 0], [10, 10, 0.1], [3, 3, 0]])
    assert principal_order(c).tolist() == [1, 0, 3, 2]


def _group_areas_dense(centroids: np.ndarray, linkage_m: float) -> np.ndarray:
    """The former algorithm: scipy's single linkage on the dense distance matrix, renumbered by
    first member (the reference the k-d tree grouping must reproduce)."""
    from scipy.cluster.hierarchy import fcluster, linkage

    if len(centroids) <= 1:
        return np.zeros(len(centroids), np.int64)
    raw = fcluster(linkage(centroids, method="single"), t=linkage_m, criterion="distance")
    _, first = np.unique(raw, return_index=True)
    order = {raw[i]: k for k, i in enumerate(sorted(first))}
    return np.array([order[r] for r in raw], np.int64)


@settings(max_examples=150, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.integers(0, 120),
    st.floats(0.5, 8.0),
    st.sampled_from(["uniform", "clustered", "drift"]),
)
def test_grouping_equals_the_dense_single_linkage(seed, n, linkage_m, layout):
    rng = np.random.default_rng(seed)
    if layout == "uniform":
        c = rng.uniform(0, 40, (n, 3))
    elif layout == "clustered":
        centres = rng.uniform(0, 60, (max(1, n // 10), 3))
        c = centres[rng.integers(0, len(centres), n)] + rng.normal(0, 1.5, (n, 3))
    else:  # deposits along a winding drift, spacing about the linkage distance
        t = np.sort(rng.uniform(0, 8 * n + 1, n))
        c = np.c_[t, 5 * np.sin(t / 20), rng.uniform(0, 3, n)]
    np.testing.assert_array_equal(group_areas(c, linkage_m), _group_areas_dense(c, linkage_m))


def test_parts_of_one_deposit_share_an_area():
    # Deposit 7 has two parts 6 m apart (beyond the linkage): they still make one area, with
    # deposit 9 chained to its second part; deposit 4 is alone.
    polys = [
        _poly([0, 0, 1], deposit_id=7),
        _poly([6, 0, 1], deposit_id=7, part=1),
        _poly([9, 0, 1], deposit_id=9),
        _poly([40, 0, 1], deposit_id=4),
    ]
    g = build_scene_graph(polys, PlanConfig(area_linkage_m=5.0))
    assert [(d.deposit_id, d.part, d.area_id) for d in g.deposits] == [(7, 0, 7), (7, 1, 7), (9, 0, 7), (4, 0, 4)]
    assert sorted((a.area_id, a.deposit_ids) for a in g.areas) == [(4, [4]), (7, [7, 9])]
    with pytest.raises(ValueError, match="same"):
        build_scene_graph([polys[0], polys[0]], PlanConfig())


def test_area_ids_survive_a_new_deposit_and_a_merge():
    base = [_poly([0, 0, 1], deposit_id=3), _poly([3, 0, 1], deposit_id=5), _poly([30, 0, 1], deposit_id=8)]
    v1 = build_scene_graph(base, PlanConfig(area_linkage_m=5.0))
    # v2: a new deposit 12 joins area 3; a new far one makes area 20; area 8 is untouched.
    v2 = build_scene_graph(
        [*base, _poly([5, 0, 2], deposit_id=12), _poly([90, 0, 1], deposit_id=20)], PlanConfig(area_linkage_m=5.0)
    )
    assert {a.area_id: a.deposit_ids for a in v1.areas} == {3: [3, 5], 8: [8]}
    assert {a.area_id: a.deposit_ids for a in v2.areas} == {3: [3, 5, 12], 8: [8], 20: [20]}
    # v3: a deposit 2 between areas 3 and 8 bridges them: the merged area takes the smallest id.
    v3 = build_scene_graph(
        [
            *base,
            _poly([8, 0, 1], deposit_id=2),
            _poly([12, 0, 1], deposit_id=13),
            _poly([17, 0, 1], deposit_id=14),
            _poly([22, 0, 1], deposit_id=15),
            _poly([26, 0, 1], deposit_id=16),
        ],
        PlanConfig(area_linkage_m=5.0, area_max_extent_m=30.0),
    )
    assert [a.area_id for a in v3.areas] == [2] and v3.areas[0].deposit_ids == [2, 3, 5, 8, 13, 14, 15, 16]
