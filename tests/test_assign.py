"""Areas to Inspectors by id (explorer/plan/assign.py), the liveliness bookkeeping that decides
who is live (explorer/handover/presence.py, fake clock), the bundle's `assignments` field and
what an Inspector plans from it, and `serve --exit-when-acked all`."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from explorer.config import InspectorConfig
from explorer.handover.presence import InspectorPresence
from explorer.nodes.serve import acked_by_all
from explorer.plan.assign import assign_areas
from explorer.plan.graph import balanced_contiguous_partition
from explorer.status import HandoverStatus, parse_status
from inspector_stub.node import areas_to_plan, plan_bundle
from schema import codec
from schema.generate import golden_messages
from schema.messages import HandoverBundle


def drift(n: int, seed: int = 0) -> tuple[list[int], np.ndarray, np.ndarray]:
    """n areas strung along a drift (x), a little scatter in y/z; loads 0.5-3 m^2."""
    rng = np.random.default_rng(seed)
    x = np.sort(rng.uniform(0, 100, n))
    c = np.c_[x, rng.normal(0, 1.0, n), rng.normal(1.0, 0.2, n)]
    ids = rng.permutation(np.arange(100, 100 + n)).tolist()  # ids unrelated to position
    return ids, c, rng.uniform(0.5, 3.0, n)


def owners(assignment: dict[str, list[int]]) -> dict[int, str]:
    return {a: i for i, areas in assignment.items() for a in areas}


def check_partition(assignment: dict[str, list[int]], area_ids: list[int], live: list[str]) -> None:
    assert sorted(assignment) == sorted(live)
    named = [a for areas in assignment.values() for a in areas]
    assert sorted(named) == sorted(area_ids) and len(named) == len(set(named))


def runs_along_x(assignment: dict[str, list[int]], ids: list[int], c: np.ndarray) -> int:
    """How many contiguous stretches the owners form along x (= the number of non-empty
    Inspectors when every Inspector's areas are contiguous)."""
    by_x = [owners(assignment)[ids[i]] for i in np.argsort(c[:, 0])]
    return 1 + sum(1 for a, b in itertools.pairwise(by_x) if a != b)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fresh_assignment_partitions_balanced_and_coherent(seed):
    ids, c, w = drift(12, seed)
    live = ["insp-c", "insp-a", "insp-b"]
    got = assign_areas(ids, c, w, live)
    check_partition(got, ids, live)
    assert list(got) == ["insp-a", "insp-b", "insp-c"]
    assert runs_along_x(got, ids, c) == 3  # each Inspector one contiguous stretch of the drift
    # Balanced: the largest load is the optimum of a contiguous cut along the drift.
    load = {i: sum(w[ids.index(a)] for a in areas) for i, areas in got.items()}
    order = np.argsort(c[:, 0])
    runs = balanced_contiguous_partition(w[order].tolist(), 3)
    best = max(sum(w[order][np.array(runs) == r]) for r in range(3))
    assert max(load.values()) == pytest.approx(best)
    # ... and well below one Inspector doing everything.
    assert max(load.values()) < 0.6 * w.sum()


def test_deterministic_whatever_the_order_of_ids_and_areas():
    ids, c, w = drift(10, 3)
    a = assign_areas(ids, c, w, ["b", "a", "c"])
    perm = np.random.default_rng(1).permutation(10)
    b = assign_areas([ids[i] for i in perm], c[perm], w[perm], ["c", "a", "b", "a"])
    assert a == b
    assert assign_areas(ids, c, w, ["a", "b", "c"], previous=a) == a  # nothing changed: nothing moves


@pytest.mark.parametrize("lost", ["a", "b", "c"])
def test_losing_one_moves_only_its_areas_to_its_neighbours(lost):
    ids, c, w = drift(12, 4)
    before = assign_areas(ids, c, w, ["a", "b", "c"])
    live = [i for i in "abc" if i != lost]
    after = assign_areas(ids, c, w, live, previous=before)
    check_partition(after, ids, live)
    for i in live:  # survivors keep every area they had
        assert set(before[i]) <= set(after[i])
    assert set(owners(after)) == set(ids)
    moved = {a for a in ids if owners(before)[a] != owners(after)[a]}
    assert moved == set(before[lost])
    assert runs_along_x(after, ids, c) == 2  # still one stretch each
    if lost == "b":  # the middle one's stretch is split between its two neighbours
        assert all(set(after[i]) - set(before[i]) for i in ("a", "c"))


def test_new_areas_join_the_stretch_they_fall_in_and_nothing_else_moves():
    ids, c, w = drift(12, 5)
    keep = [0, 1, 2, 4, 5, 7, 8, 10, 11]
    before = assign_areas([ids[i] for i in keep], c[keep], w[keep], ["a", "b", "c"])
    after = assign_areas(ids, c, w, ["a", "b", "c"], previous=before)
    check_partition(after, ids, ["a", "b", "c"])
    assert all(owners(after)[a] == o for a, o in owners(before).items())
    assert runs_along_x(after, ids, c) == 3


def test_a_joining_inspector_gets_a_share_and_the_others_keep_most():
    ids, c, w = drift(12, 6)
    before = assign_areas(ids, c, w, ["a", "b"])
    after = assign_areas(ids, c, w, ["a", "b", "z"], previous=before)
    check_partition(after, ids, ["a", "b", "z"])
    assert after["z"], "a newcomer must get areas"
    for i in ("a", "b"):  # the runs were labelled to keep the previous owners
        assert set(after[i]) <= set(before[i]) and after[i]


def test_edge_cases():
    assert assign_areas([], np.zeros((0, 3)), [], ["a", "b"]) == {"a": [], "b": []}
    assert assign_areas([1, 2], np.zeros((2, 3)), [1.0, 1.0], []) == {}
    one = assign_areas([7], np.zeros((1, 3)), [1.0], ["b", "a"])
    check_partition(one, [7], ["a", "b"])
    with pytest.raises(ValueError, match="repeat"):
        assign_areas([1, 1], np.zeros((2, 3)), [1.0, 1.0], ["a"])
    with pytest.raises(ValueError, match="loads"):
        assign_areas([1], np.zeros((1, 3)), [-1.0], ["a"])
    # Every previous owner gone: a fresh partition over the newcomers.
    ids, c, w = drift(6, 7)
    got = assign_areas(ids, c, w, ["x", "y"], previous=assign_areas(ids, c, w, ["a", "b"]))
    check_partition(got, ids, ["x", "y"])


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_presence_keeps_a_gone_inspector_live_for_reassign_after_s():
    clock = FakeClock()
    p = InspectorPresence(10.0, clock=clock)
    assert p.live() == [] and p.seconds_to_next_drop() is None
    p.seen("insp-2")
    p.seen("insp-1")
    p.seen("insp-1")  # a repeated PUT is no event
    assert p.live() == ["insp-1", "insp-2"]
    clock.t += 1
    p.gone("insp-2")
    clock.t += 9.9
    assert p.live() == ["insp-1", "insp-2"] and p.seconds_to_next_drop() == pytest.approx(0.1)
    clock.t += 0.1
    assert p.live() == ["insp-1"]
    assert [(e.inspector_id, e.what) for e in p.events] == [
        ("insp-2", "seen"),
        ("insp-1", "seen"),
        ("insp-2", "gone"),
        ("insp-2", "dropped"),
    ]
    assert p.events[-1].at_s - p.events[-2].at_s == pytest.approx(10.0)
    # A token back within the grace: no drop, no gap.
    p.gone("insp-1")
    clock.t += 5
    p.seen("insp-1")
    clock.t += 60
    assert p.live() == ["insp-1"]
    assert p.summary()["live"] == ["insp-1"]


def test_presence_assumed_ids_expire_unless_seen():
    clock = FakeClock()
    p = InspectorPresence(3.0, clock=clock)
    p.assume(["a", "b"])
    p.seen("b")
    assert p.live() == ["a", "b"]
    clock.t += 3.0
    assert p.live() == ["b"]
    with pytest.raises(ValueError):
        InspectorPresence(-1.0)


def test_presence_from_liveliness_tokens_takes_the_id_from_the_key():
    clock = FakeClock()
    p = InspectorPresence(0.0, clock=clock)
    assert p.on_token("persephone/m/alive/insp-7/inspector", alive=True)
    assert p.live() == ["insp-7"]
    assert not p.on_token("persephone/m/alive/explorer-1/handover", alive=True)
    assert not p.on_token("not/a/key", alive=True)
    assert p.stats.errors == {"bad_presence_key": 2}
    assert p.on_token("persephone/m/alive/insp-7/inspector", alive=False)
    assert p.live() == []


def golden_bundle() -> HandoverBundle:
    return golden_messages()["handover_bundle"]


def test_bundle_assignments_must_partition_the_areas():
    b = golden_bundle()
    assert b.areas_of("inspector-2") == [1] and b.areas_of("nobody") == []
    assert b.model_copy(update={"assignments": []}).areas_of("inspector-1") is None
    back = codec.decode_as(
        codec.encode(b, mission_id=b.mission_id, sender=b.explorer_id, seq=1, stamp_ns=1), HandoverBundle
    )
    assert back.assignments == b.assignments
    data = b.model_dump()
    for bad in (
        [{"inspector_id": "inspector-1", "area_ids": [0, 1]}, {"inspector_id": "inspector-2", "area_ids": [1]}],
        [{"inspector_id": "inspector-1", "area_ids": [0]}],
        [{"inspector_id": "b", "area_ids": [0]}, {"inspector_id": "a", "area_ids": [1]}],
    ):
        with pytest.raises(ValueError):
            HandoverBundle.model_validate({**data, "assignments": bad})


def test_each_inspector_plans_its_own_areas_first():
    b = golden_bundle()  # area 0: deposits 1, 2 (inspector-1); area 1: deposit 5 (inspector-2)
    cfg = InspectorConfig()
    assert areas_to_plan(b, "inspector-1", cfg) == ([0], [0])
    assert areas_to_plan(b, "inspector-2", cfg.model_copy(update={"plan_others": True})) == ([1], [1, 0])
    assert areas_to_plan(b, "stranger", cfg) == ([], [])
    own = plan_bundle(b, "inspector-2", cfg)
    assert {t.area_id for t in own.targets} == {1}
    both = plan_bundle(b, "inspector-2", cfg.model_copy(update={"plan_others": True}))
    order = [t.area_id for t in sorted(both.targets, key=lambda t: t.order)]
    assert order[0] == 1 and set(order) == {0, 1} and order == sorted(order, key=lambda a: a != 1)
    # Without assignments by id: the old index, or everything.
    old = b.model_copy(update={"assignments": []})
    assert areas_to_plan(old, "inspector-2", cfg, inspector_index=1) == (None, [1])
    assert areas_to_plan(old, "inspector-2", cfg) == (None, [0, 1])
    # With assignments the index is ignored: ids decide.
    assert areas_to_plan(b, "inspector-1", cfg, inspector_index=1) == ([0], [0])


def test_exit_when_acked_all_waits_for_every_live_inspector():
    body = {
        "node": "handover",
        "robot": "explorer-1",
        "bundle_version": 4,
        "acked": {"a": 4, "b": 3},
        "inspectors": {"live": ["a", "b"]},
    }
    stats = parse_status(body)
    assert isinstance(stats, HandoverStatus)
    assert acked_by_all(stats, "all") == ["b"]
    assert acked_by_all(stats, "a") == []
    assert acked_by_all(stats, "a,b") == ["b"]
    assert acked_by_all(parse_status({**body, "inspectors": {"live": []}}), "all") is None
    assert acked_by_all(parse_status({**body, "bundle_version": 0}), "all") is None
    assert acked_by_all(None, "all") is None
    assert acked_by_all(stats.model_copy(update={"acked": {"a": 4, "b": 4}}), "all") == []
    # "c" just dropped out of the live set, but the last version still gives it areas: the
    # version that moves them is being cut, so there is nothing to stop on yet.
    moving = stats.model_copy(update={"acked": {"a": 4, "b": 4}, "assignments": {"a": [1], "b": [], "c": [2]}})
    assert acked_by_all(moving, "all") is None
    assert acked_by_all(moving, "a,b") == []  # named Inspectors: only theirs counts
    moved = moving.model_copy(update={"assignments": {"a": [1, 2], "b": []}})
    assert acked_by_all(moved, "all") == []


def test_handover_node_assigns_live_inspectors_and_reassigns_after_the_grace(tmp_path):
    """HandoverCore.make_version (no session): the live set alone makes new versions."""
    from explorer.config import MissionConfig
    from explorer.nodes.handover_core import HandoverCore
    from schema.messages import MapTileEntry, MapTilePoints, MapTiles

    clock = FakeClock()
    cfg = MissionConfig.model_validate({"nodes": {"state_dir": str(tmp_path)}, "handover": {"reassign_after_s": 5.0}})
    node = HandoverCore(cfg)
    node.presence.clock = clock
    graph = golden_messages()["scene_graph"]
    node.take_graph(graph, 1)
    points = {"0_0_0": np.array([[0.1, 0.1, 0.1]], np.float32), "4_0_0": np.array([[40, 2, 1]], np.float32)}
    node.take_tiles(
        MapTiles(
            stamp_ns=1,
            voxel_m=0.05,
            tile_size_m=cfg.handover.tile_size_m,
            frames=1,
            snapshot=True,
            manifest=[MapTileEntry(tile_key=k, revision=1, n_points=1) for k in points],
            tiles=[MapTilePoints(tile_key=k, revision=1, xyz=xyz) for k, xyz in points.items()],
        ),
        seq=1,
    )
    v1, _ = node.make_version()
    assert v1.assignments == []  # nobody seen: the fixed index partition only
    for i in ("insp-1", "insp-2"):
        node.presence.seen(i)
    v2, _ = node.make_version()
    assert v2.bundle_version == 2 and [a.inspector_id for a in v2.assignments] == ["insp-1", "insp-2"]
    assert sorted(a for x in v2.assignments for a in x.area_ids) == [0, 1]
    assert {a.area_id: a.assigned_inspector for a in v2.scene_graph.areas} == {
        a: k for k, x in enumerate(v2.assignments) for a in x.area_ids
    }
    assert [t.content_hash for t in v2.tiles] == [t.content_hash for t in v1.tiles]
    assert node.make_version()[0] is None  # nothing changed
    node.presence.gone("insp-2")
    clock.t += 4.9
    assert node.make_version()[0] is None  # still within reassign_after_s
    clock.t += 0.1
    v3, _ = node.make_version()
    assert [(a.inspector_id, a.area_ids) for a in v3.assignments] == [("insp-1", [0, 1])]
    # A restarted node assumes the last bundle's Inspectors live for the grace: nothing moves.
    again = HandoverCore(cfg)
    assert again.latest.bundle_version == 3 and again.presence.live() == ["insp-1"]


def test_an_idle_inspector_takes_the_lost_ones_areas_before_a_neighbour():
    ids, c, w = drift(2, 8)
    before = assign_areas(ids, c, w, ["a", "b", "c"])  # two areas, three Inspectors: one idle
    idle = next(i for i, areas in before.items() if not areas)
    lost = next(i for i, areas in before.items() if areas)
    live = [i for i in "abc" if i != lost]
    after = assign_areas(ids, c, w, live, previous=before)
    check_partition(after, ids, live)
    assert after[idle] == before[lost]
    assert all(set(before[i]) <= set(after[i]) for i in live)
