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
    group_areas,
    principal_order,
)


def _poly(centre, length=1.0, width=1.0, deposit_id=0, label=1):
    """Polygon on a wall facing -y at `centre`, sides along x (length) and z (width)."""
    c = np.asarray(centre, float)
    e1, e2 = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    corners = c + np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) @ np.stack([e1 * length / 2, e2 * width / 2])
    return Polygon(corners, np.array([0, -1.0, 0]), c, length * width, length, width, e1, e2, 100, 100.0, 1.0,
                   corners.min(0), corners.max(0), label=label, deposit_id=deposit_id)


def test_single_linkage_chains_and_separates():
    c = np.array([[0, 0, 0], [4, 0, 0], [8, 0, 0], [20, 0, 0], [24.9, 0, 0], [-30, 0, 0.0]])
    assert group_areas(c, 5.0).tolist() == [0, 0, 0, 1, 1, 2]
    assert group_areas(c, 3.0).tolist() == [0, 1, 2, 3, 4, 5]
    assert group_areas(c[:1], 5.0).tolist() == [0]
    assert group_areas(np.zeros((0, 3)), 5.0).tolist() == []


def test_density_priority_and_graph_structure():
    polys = [
        _poly([0, 0, 1], deposit_id=1),  # area 0: two 1 m^2 polygons within a 1 m x 1 m footprint
        _poly([0.0, 0.0, 2.5], deposit_id=2),
        _poly([30, 0, 1], length=4.0, deposit_id=3),  # area 1: 4 m^2 over a 4 m x 1 m footprint
    ]
    g = build_scene_graph(polys, PlanConfig(area_linkage_m=5.0))
    assert [a.deposit_ids for a in g.areas] == [[0, 1], [2]]
    a0, a1 = g.areas
    assert a0.polygon_area == pytest.approx(2.0) and a0.footprint == pytest.approx(1.0)
    assert a0.density == pytest.approx(2.0)
    assert a1.density == pytest.approx(1.0)
    assert (a0.priority, a1.priority) == (1, 2)
    np.testing.assert_allclose(a0.centroid, [0, 0, 1.75])
    assert [d.area_id for d in g.deposits] == [0, 0, 1] and [d.box_id for d in g.deposits] == [1, 2, 3]
    assert g.mine.area_ids == [0, 1]
    np.testing.assert_allclose(g.mine.extent_max, [32, 0, 3.0])
    assert [d.polygon for d in g.deposits_of(0)] == polys[:2]
    assert build_scene_graph([], PlanConfig()).areas == []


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
        [a.area_id for a in g.areas if a.inspector == 0], key=lambda i: g.areas[i].priority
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
