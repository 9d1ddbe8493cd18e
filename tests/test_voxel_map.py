"""The tile-sharded world map: same voxels as the flat map it replaced, tiles that agree with the
handover's tiling, revisions bumped only by new voxels, merges that touch only a scan's tiles."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from explorer.handover.tiles import split_tiles
from explorer.voxel_map import TiledVoxelMap, VoxelMapError


class FlatVoxelMap:
    """The map before tiling (explorer/pipeline.py up to this change), as the known answer:
    one np.unique over every key, points sorted by packed key."""

    OFFSET = 1 << 20

    def __init__(self, voxel_m: float):
        self.voxel_m = voxel_m
        self.keys = np.zeros(0, np.int64)

    def add(self, points_world: np.ndarray) -> None:
        idx = np.floor(np.asarray(points_world, np.float64) / self.voxel_m).astype(np.int64) + self.OFFSET
        self.keys = np.unique(np.concatenate([self.keys, (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]]))

    def points(self) -> np.ndarray:
        mask = (1 << 21) - 1
        idx = np.stack([(self.keys >> 42) & mask, (self.keys >> 21) & mask, self.keys & mask], axis=1) - self.OFFSET
        return ((idx + 0.5) * self.voxel_m).astype(np.float32)


def sorted_rows(points: np.ndarray) -> np.ndarray:
    return points[np.lexsort(points.T[::-1])]


def wall(x0: float, x1: float, rng: np.random.Generator, n: int = 4000) -> np.ndarray:
    """Points on a drift wall y = 2 from x0 to x1, z in [0, 3]."""
    return np.stack([rng.uniform(x0, x1, n), np.full(n, 2.0) + rng.normal(0, 0.01, n), rng.uniform(0, 3, n)], axis=1)


def test_points_equal_the_flat_map_and_tiles_agree_with_handover_tiling():
    rng = np.random.default_rng(0)
    tiled, flat = TiledVoxelMap(0.05, 10.0), FlatVoxelMap(0.05)
    for x0 in (-25.0, -3.0, 0.0, 7.5, 19.0):  # scans crossing tile borders, negative coordinates too
        pts = wall(x0, x0 + 6.0, rng)
        tiled.add(pts)
        flat.add(pts)
    assert len(tiled) == len(flat.keys) > 0
    # Same voxel centres as the flat map, bit for bit; order: tiles ascending, each sorted by key.
    np.testing.assert_array_equal(sorted_rows(tiled.points()), sorted_rows(flat.points()))
    ordered = np.concatenate([tiled.tile_points(t) for t in tiled.tiles()])
    np.testing.assert_array_equal(tiled.points(), ordered)
    # Every voxel centre sits in the tile the handover's split_tiles puts it in.
    groups = split_tiles(tiled.points(), 10.0)
    assert sorted(groups) == tiled.tiles() and tiled.n_tiles == len(groups)
    for t, idx in groups.items():
        np.testing.assert_array_equal(tiled.points()[np.sort(idx)], tiled.tile_points(t))


def test_revisions_bump_only_when_a_scan_adds_new_voxels_and_merges_touch_only_its_tiles():
    rng = np.random.default_rng(1)
    m = TiledVoxelMap(0.05, 10.0)
    first = wall(0.5, 9.5, rng)  # inside tile (0, 0, 0)
    m.add(first)
    assert dict(m.revisions) == {(0, 0, 0): 1} and m.tiles_compacted == 1
    before = dict(m.revisions)
    m.add(first[::3])  # only known voxels
    assert dict(m.revisions) == before and m.tiles_compacted == 1 and m.last_tiles_touched == 1
    assert m.changed_since(before) == []
    m.add(wall(12.0, 14.0, rng))  # a new tile: only it is merged
    assert m.tiles_compacted == 2 and m.revisions[(1, 0, 0)] == 1 and m.revisions[(0, 0, 0)] == 1
    assert m.changed_since(before) == [(1, 0, 0)]
    m.add(np.array([[3.01, 2.0, 3.9], [55.0, 2.0, 1.0]]))  # one new voxel in (0,0,0), one new tile
    assert m.revisions[(0, 0, 0)] == 2 and m.revisions[(5, 0, 0)] == 1 and m.tiles_compacted == 4
    assert m.changed_since(before) == [(0, 0, 0), (1, 0, 0), (5, 0, 0)]
    assert m.changed_since(dict(m.revisions)) == []


def test_scan_cost_follows_its_tiles_not_the_map():
    """One scan in one tile of a 30-tile map rewrites one tile's keys; the others' arrays are
    the very same objects."""
    rng = np.random.default_rng(2)
    m = TiledVoxelMap(0.05, 10.0)
    for x0 in range(0, 300, 10):
        m.add(wall(x0 + 0.5, x0 + 9.5, rng, 2000))
    assert m.n_tiles == 30
    arrays = {t: m.tile_keys(t) for t in m.tiles()}
    compacted = m.tiles_compacted
    m.add(wall(140.5, 149.5, rng, 2000))
    assert m.last_tiles_touched == 1 and m.tiles_compacted == compacted + 1
    changed = [t for t in m.tiles() if m.tile_keys(t) is not arrays[t]]
    assert changed == [(14, 0, 0)]


def test_points_in_aabb_equals_a_mask_of_the_whole_map():
    rng = np.random.default_rng(3)
    m = TiledVoxelMap(0.05, 4.0)
    m.add(rng.uniform(-12, 12, (20000, 3)))
    flat = FlatVoxelMap(0.05)
    flat.add(np.concatenate([m.points()]))
    world = flat.points()  # sorted by key, as the old surface lookup saw it
    for _ in range(20):
        lo = rng.uniform(-14, 10, 3)
        hi = lo + rng.uniform(0, 9, 3)
        expected = world[np.all((world >= lo) & (world <= hi), axis=1)]
        np.testing.assert_array_equal(m.points_in_aabb(lo, hi), expected)
    # A box exactly on voxel centres includes them (inclusive bounds).
    c = m.points()[:1].astype(np.float64)
    np.testing.assert_array_equal(m.points_in_aabb(c[0], c[0]), m.points()[:1])
    assert m.points_in_aabb([50, 50, 50], [60, 60, 60]).shape == (0, 3)


def test_bad_points_and_parameters_are_refused_without_changing_the_map():
    m = TiledVoxelMap(0.05, 10.0)
    m.add(np.zeros((1, 3)))
    for bad in (np.array([[np.nan, 0, 0]]), np.array([[0, np.inf, 0]]), np.array([[1e6, 0, 0]])):
        with pytest.raises(VoxelMapError):
            m.add(bad)
    assert len(m) == 1 and dict(m.revisions) == {(0, 0, 0): 1}
    with pytest.raises(VoxelMapError):
        TiledVoxelMap(0.05, 0.01)
    with pytest.raises(VoxelMapError):
        m.set_tile((1, 0, 0), m.tile_keys((0, 0, 0)), 1)  # keys of another tile


@settings(max_examples=60, deadline=None)
@given(
    batches=st.lists(
        arrays(np.float64, st.tuples(st.integers(0, 60), st.just(3)), elements=st.floats(-30, 30)),
        min_size=1,
        max_size=5,
    ),
    voxel=st.sampled_from([0.05, 0.1, 0.37]),
    tile=st.sampled_from([1.0, 2.5, 10.0]),
)
def test_property_tiled_map_holds_the_flat_unique_of_every_point(batches, voxel, tile):
    m = TiledVoxelMap(voxel, tile)
    for b in batches:
        m.add(b)
    everything = np.concatenate(batches)
    expected = np.unique(np.floor(everything / voxel).astype(np.int64), axis=0)
    got = np.unique(np.floor(m.points().astype(np.float64) / voxel).astype(np.int64), axis=0)
    np.testing.assert_array_equal(got, expected)
    assert len(m) == len(expected) == sum(len(m.tile_keys(t)) for t in m.tiles())
    assert all(r >= 1 for r in m.revisions.values()) and sorted(m.revisions) == m.tiles()
    if len(m):
        assert sorted(split_tiles(m.points(), tile)) == m.tiles()
