"""Incremental Model and stable ids (issue 12, part 5): Model refits only the deposits whose
boxes (or surface neighbourhood) changed and gives exactly a from-scratch fit; deposit ids are
Track box ids, stable across versions where no merge happened; a merge keeps the smallest id."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from explorer.config import load_config
from explorer.locate import LidarProjector
from explorer.message_memo import MessageMemo
from explorer.model import model_boxes
from explorer.pipeline import Mapping, PerceivedScan, full_scan_cloud, to_schema
from explorer.testing.drift import (
    T_CAMERA_LIDAR,
    DriftScene,
    WallPatch,
    camera,
    lidar_directions,
    pose,
    scan,
    segment,
)
from explorer.track import DepositMap, Observation
from explorer.track.mapper import LabelledBox
from schema import codec

CONFIG = ["model.ransac_backend=numpy", "see.prompts=[iron vein, white mineral]"]


def _config():
    return load_config(None, CONFIG)


def _long_drift() -> DriftScene:
    """A 40 m drift with 16 deposits on both walls: patches and thin veins (strips, which Model
    orients by the map around them), so a robot driving along finds new ones as it goes."""
    patches = []
    for i in range(16):
        x0 = 1.5 + 2.3 * i
        side = 1 if i % 2 == 0 else -1
        if i % 3 == 0:  # a vein: 1.4 m long, 8 cm tall
            patches.append(WallPatch(i + 1, 1, "iron", side, x0, x0 + 1.4, 1.2, 1.28))
        else:
            patches.append(WallPatch(i + 1, 2, "magnesite", side, x0, x0 + 0.9, 0.8, 1.6))
    return DriftScene(x_min=-5.0, x_max=45.0, patches=patches)


def _drive(mapping: Mapping, frames: range, scene: DriftScene, rng: np.random.Generator) -> None:
    cam = camera()
    projector = LidarProjector(cam, T_CAMERA_LIDAR, mapping.config.locate)
    dirs = lidar_directions(32, 720)
    for k in frames:
        T = pose(0.6 * k, 0.0, 1.2, 55.0 if k % 2 == 0 else -55.0)
        points = scan(scene, T, dirs, range_noise_m=0.005, rng=rng)
        conf, labels, inst, rgb = segment(scene, cam, T)
        cloud, kept = projector.augment(points, conf, labels, inst, rgb, return_index=True)
        in_image = np.zeros(len(points), bool)
        in_image[kept] = True
        mapping.integrate(
            PerceivedScan(k, 10**9 + k * 10**8, T, full_scan_cloud(points, cloud, kept), in_image, np.zeros((0, 2)), {})
        )


def _fresh(mapping: Mapping) -> list:
    """Model from scratch on the mapping's state, with the former whole-map surface lookup."""
    world = mapping.world_map.points()
    pad = mapping.config.model.surface_radius_m + mapping.world_map.voxel_m

    def surface_of(box):
        return world[np.all((world >= box.aabb_min - pad) & (world <= box.aabb_max + pad), axis=1)]

    return model_boxes(
        mapping.deposit_map.iter_boxes(min_points=mapping.config.model.min_points),
        mapping.config.model,
        surface_of=surface_of,
    )


def _assert_same(a: list, b: list) -> None:
    assert len(a) == len(b)
    for p, q in zip(a, b, strict=True):
        for f in dataclasses.fields(p):
            x, y = getattr(p, f.name), getattr(q, f.name)
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y, err_msg=f.name)
            else:
                assert x == y, f.name


@pytest.fixture(scope="module")
def versions():
    """Five publishes while the robot drives 24 m: after each, the incremental polygons, a fresh
    fit on the same state, the wire graph, the counters and the Track map's union-find."""
    mapping = Mapping(_config())
    scene, rng = _long_drift(), np.random.default_rng(3)
    memo = MessageMemo()
    out = []
    for start in range(0, 40, 8):
        _drive(mapping, range(start, start + 8), scene, rng)
        polys = mapping.polygons()
        plan = mapping.scene_graph(polys, mine_id="m")
        graph, wire = to_schema(plan, mapping)
        hits = memo.hits
        memo_graph, memo_wire = to_schema(plan, mapping, memo)
        out.append(
            {
                "memo_graph": memo_graph,
                "memo_wire": memo_wire,
                "memo_hits": memo.hits - hits,
                "memo_entries": len(memo),
                "polygons": polys,
                "fresh": _fresh(mapping),
                "graph": graph,
                "wire": wire,
                "fits": mapping.model.last_fits,
                "hits": mapping.model.last_cache_hits,
                "cached": len(mapping.model),
                "surface_oriented": sum(e.surface is not None for e in mapping.model._cache.values()),
                "resolve": {i: mapping.deposit_map.resolve(i) for i in range(1, mapping.deposit_map._next_id)},
            }
        )
    return out


def test_incremental_model_equals_a_fresh_fit_at_every_publish(versions):
    for v in versions:
        _assert_same(v["polygons"], v["fresh"])
    # The cache did work: later publishes took unchanged deposits from it, and fitted fewer
    # deposits than they published.
    assert versions[0]["hits"] == 0
    assert all(v["hits"] >= 1 and v["fits"] < v["fits"] + v["hits"] for v in versions[1:])
    assert sum(v["fits"] for v in versions) < sum(v["fits"] + v["hits"] for v in versions)
    # One cache entry per deposit: nothing kept for absorbed boxes or old groupings.
    for v in versions:
        assert v["cached"] == v["fits"] + v["hits"] == len({p.deposit_id for p in v["polygons"]})
    # Veins are oriented by the map around them: their cache entries carry its digest.
    assert versions[-1]["surface_oriented"] >= 2


def test_wire_graph_with_messages_kept_between_versions_is_the_graph_built_from_scratch(versions):
    """The map node keeps the unchanged deposits' messages from one publish to the next
    (`MessageMemo`): at every publish the encoded graph and its polygons are byte for byte those
    built from scratch, later publishes take messages from the memo, and it holds only the
    latest graph's messages."""

    def wire(message):
        return codec.encode(message, mission_id="m", sender="r", seq=1, stamp_ns=1)

    for v in versions:
        assert wire(v["memo_graph"]) == wire(v["graph"])
        assert [wire(p) for p in v["memo_wire"]] == [wire(p) for p in v["wire"]]
        assert v["memo_entries"] <= len(v["wire"]) + len(v["graph"].deposits)
    assert versions[0]["memo_hits"] == 0
    assert all(v["memo_hits"] >= 1 for v in versions[1:])


def test_deposit_ids_are_stable_across_versions_where_no_merge_happened(versions):
    grown = 0
    for v1, v2 in zip(versions, versions[1:], strict=False):
        ids1 = {d.deposit_id for d in v1["graph"].deposits}
        ids2 = {d.deposit_id for d in v2["graph"].deposits}
        joined = {m for p in v2["polygons"] for m in p.member_box_ids if m != p.deposit_id}
        merged = {i for i in ids1 if v2["resolve"][i] != i or i in joined}
        assert ids1 - merged <= ids2, f"deposits {sorted(ids1 - merged - ids2)} lost their id"
        # A merged deposit lives on under the surviving (smallest) id.
        for i in merged:
            assert v2["resolve"][i] < i or i in joined
        grown += len(ids2 - ids1)
        # (deposit_id, part) is unique on the wire and the graph validates (one node per deposit).
        keys = [(p.deposit_id, p.part) for p in v2["wire"]]
        assert len(keys) == len(set(keys)) and len(v2["graph"].deposits) == len(ids2)
        # Area ids are their smallest deposit id.
        assert all(a.area_id == min(a.deposit_ids) for a in v2["graph"].areas)
    assert grown >= 3  # the map grew: new deposits appeared while the old kept their ids
    # ... and not in id order, so the former numbering (the index in the graph's deposit list)
    # would have renumbered deposits that did not change.
    orders = [sorted(d.deposit_id for d in v["graph"].deposits) for v in versions]
    assert any(b[: len(a)] != a for a, b in zip(orders, orders[1:], strict=False))


def _patch(x: float, seed: int, z=(0.8, 1.6), n: int = 400) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(x, x + 0.8, n), 2.0 + rng.normal(0, 0.003, n), rng.uniform(*z, n)].astype(np.float32)


def _obs(points: np.ndarray, label: int = 2) -> Observation:
    return Observation(
        label, 1, points, np.full(len(points), 0.6, np.float32), np.array([float(points[:, 0].mean()), 0.0, 1.2])
    )


def test_a_publish_after_one_box_changed_refits_only_that_box():
    mapping = Mapping(_config())
    dm = mapping.deposit_map
    for i in range(5):
        dm.integrate([_obs(_patch(3.0 * i, i))])
    first = mapping.polygons()
    assert (mapping.model.last_fits, mapping.model.last_cache_hits) == (5, 0)
    assert mapping.polygons() and (mapping.model.last_fits, mapping.model.last_cache_hits) == (0, 5)
    revision = dm.boxes[3].revision
    result = dm.integrate([_obs(_patch(6.1, 99))])  # re-observes box 3 only
    assert result.updated == [3] and dm.boxes[3].revision == revision + 1
    second = mapping.polygons()
    assert (mapping.model.last_fits, mapping.model.last_cache_hits) == (1, 4)
    assert (mapping.model_fits, mapping.model_cache_hits) == (6, 9)
    _assert_same([p for p in second if p.deposit_id != 3], [p for p in first if p.deposit_id != 3])
    assert (
        next(p for p in second if p.deposit_id == 3).n_raw_points
        > next(p for p in first if p.deposit_id == 3).n_raw_points
    )
    _assert_same(second, _fresh(mapping))


def test_a_vein_is_refitted_when_the_map_around_it_changes():
    mapping = Mapping(_config())
    x, z = (g.ravel() for g in np.meshgrid(np.arange(0.0, 2.0, 0.02), np.arange(1.2, 1.26, 0.01)))
    vein = np.c_[x, np.full(x.size, 2.0), z].astype(np.float32)
    mapping.deposit_map.integrate([_obs(vein, label=1)])
    wx, wz = (g.ravel() for g in np.meshgrid(np.arange(-0.5, 2.5, 0.02), np.arange(0.6, 1.9, 0.02)))
    mapping.world_map.add(np.c_[wx, np.full(wx.size, 2.0), wz])
    (p1,) = mapping.polygons()
    assert mapping.model.last_fits == 1
    mapping.world_map.add(np.array([[30.0, 0.0, 1.0]]))  # far away: not the vein's neighbourhood
    mapping.polygons()
    assert (mapping.model.last_fits, mapping.model.last_cache_hits) == (0, 1)
    # The wall behind the vein is seen tilted now (more points, 0.1 m further out at the top):
    # the box did not change, its surface did, so it is refitted, as a fresh fit would.
    mapping.world_map.add(np.c_[wx, 2.0 + 0.1 * (wz - 0.6), wz + 0.01])
    (p2,) = mapping.polygons()
    assert (mapping.model.last_fits, mapping.model.last_cache_hits) == (1, 0)
    assert not np.allclose(p1.normal, p2.normal)
    _assert_same([p2], _fresh(mapping))


def test_a_merge_keeps_the_smallest_id_and_refits_only_the_merged_deposit():
    mapping = Mapping(_config())
    dm = mapping.deposit_map
    for i in range(4):
        dm.integrate([_obs(_patch(3.0 * i, i))])  # boxes 1..4 at x = 0, 3, 6, 9
    before = mapping.polygons()
    # One observation spanning boxes 3 and 4 (x 6.4 .. 9.4) merges them: the older id 3 survives.
    bridge = np.concatenate([_patch(6.4, 10), _patch(7.4, 11), _patch(8.6, 12)])
    result = dm.integrate([_obs(bridge)])
    assert result.absorbed == {4: 3} and dm.resolve(4) == 3
    after = mapping.polygons()
    assert [p.deposit_id for p in before] == [1, 2, 3, 4] and [p.deposit_id for p in after] == [1, 2, 3]
    assert (mapping.model.last_fits, mapping.model.last_cache_hits) == (1, 2) and len(mapping.model) == 3
    graph, _ = to_schema(mapping.scene_graph(after, mine_id="m"), mapping)
    assert [d.deposit_id for d in graph.deposits] == [1, 2, 3]


def test_a_split_deposit_is_one_node_with_numbered_parts():
    mapping = Mapping(_config())
    rng = np.random.default_rng(0)
    # A deposit folded over a drift corner: 1.5 m x 1 m on the wall y = 2 and on the wall x = 0.
    a = np.c_[rng.uniform(0, 1.5, 1500), np.full(1500, 2.0), rng.uniform(0.5, 1.5, 1500)]
    b = np.c_[np.zeros(1500), rng.uniform(0.5, 2.0, 1500), rng.uniform(0.5, 1.5, 1500)]
    pts = np.concatenate([a, b]).astype(np.float32)
    mapping.deposit_map.integrate(
        [Observation(2, 1, pts, np.full(len(pts), 0.6, np.float32), np.array([1.0, 1.0, 1.0]))]
    )
    polys = mapping.polygons()
    assert [(p.deposit_id, p.plane_index) for p in polys] == [(1, 0), (1, 1)]
    graph, wire = to_schema(mapping.scene_graph(polys, mine_id="m"), mapping)
    (deposit,) = graph.deposits
    assert deposit.deposit_id == 1 and [p.part for p in deposit.polygons] == [0, 1] == [p.part for p in wire]
    assert graph.areas[0].deposit_ids == [1] and graph.areas[0].area_id == 1


def test_box_revisions_round_trip_the_checkpoint_and_older_ones_load_as_zero():
    dm = DepositMap()
    dm.integrate([_obs(_patch(0.0, 0)), _obs(_patch(3.0, 1))])
    dm.integrate([_obs(_patch(0.1, 2))])
    assert [b.revision for b in dm.iter_boxes()] == [1, 0]
    arrays = dm.to_arrays()
    assert [b.revision for b in DepositMap.from_arrays(arrays).iter_boxes()] == [1, 0]
    del arrays["revision"]  # a checkpoint written before revisions existed
    assert [b.revision for b in DepositMap.from_arrays(arrays).iter_boxes()] == [0, 0]
    assert isinstance(dm.boxes[1], LabelledBox)


def test_points_in_aabb_equals_masking_the_whole_map():
    mapping = Mapping(_config())
    rng = np.random.default_rng(4)
    for _ in range(3):
        mapping.world_map.add(rng.uniform([-20, -3, -1], [20, 3, 4], (30_000, 3)))
    world = mapping.world_map.points()
    for _ in range(50):
        centre, half = rng.uniform([-22, -4, -2], [22, 4, 5]), rng.uniform(0, 2.5, 3)
        lo, hi = centre - half, centre + half
        # the same points (points() lists tiles in order, points_in_aabb sorts by voxel key)
        got, want = mapping.world_map.points_in_aabb(lo, hi), world[np.all((world >= lo) & (world <= hi), axis=1)]
        np.testing.assert_array_equal(got[np.lexsort(got.T)], want[np.lexsort(want.T)])
    assert mapping.world_map.points_in_aabb(np.array([1.0, 0, 0]), np.array([0.0, 1, 1])).shape == (0, 3)


def test_memoised_fragment_grouping_equals_the_grouping_from_scratch():
    """Vein pieces along a wall, some changing between calls: the memo reuses the tests of
    unchanged boxes and the groups stay those of a fresh `collinear_groups`."""
    from types import SimpleNamespace

    from explorer.config import ModelConfig
    from explorer.model.fragments import FragmentMemo, collinear_groups

    rng = np.random.default_rng(8)
    config = ModelConfig()

    def piece(centre, length, width):
        return (
            centre
            + np.c_[
                rng.uniform(-length / 2, length / 2, 80),
                rng.normal(0, 0.01, 80),
                rng.uniform(-width / 2, width / 2, 80),
            ]
        )

    boxes = []
    for i in range(60):
        c = np.array([0.7 * i + rng.uniform(-0.2, 0.2), 0.0, 1.0 + 0.05 * (i % 3)])
        length, width = (rng.uniform(0.3, 0.9), rng.uniform(0.04, 0.25)) if i % 4 else (0.5, 0.5)
        boxes.append(
            SimpleNamespace(
                box_id=i + 1, revision=0, label=1 + (i % 7 == 0), points=piece(c, length, width), weights=np.ones(80)
            )
        )
    memo = FragmentMemo()
    as_ids = lambda groups: [[b.box_id for b in g] for g in groups]  # noqa: E731
    for round_ in range(4):
        assert as_ids(collinear_groups(boxes, config, memo)) == as_ids(collinear_groups(boxes, config))
        memo.prune()
        misses = memo.misses
        for b in rng.choice(boxes, 5, replace=False):  # five boxes grow
            b.points = np.concatenate([b.points, b.points[:20] + rng.normal(0, 0.05, (20, 3))])
            b.weights = np.ones(len(b.points))
            b.revision += 1
        if round_:
            assert memo.hits > 0 and memo.misses >= misses
    assert len(memo) > 0
