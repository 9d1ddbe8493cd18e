"""Deposits two Explorers saw, merged once (explorer/fleet/merge.py), on hand-made polygons, and a
map registration refused as degenerate on a straight drift (explorer/fleet/align.py); the fleet
recordings' end-to-end checks are in tests/test_fleet.py."""

from __future__ import annotations

import numpy as np
import pytest

from explorer.config import AlignConfig
from explorer.fleet.align import REFUSALS, frame_alignment, register_maps, surveyed
from explorer.fleet.merge import MergeConfig, Sighting, merge_sightings, same_deposit


def _wall_rectangle(centre_x: float, length: float, height: float = 0.4, wall_y: float = 2.0) -> np.ndarray:
    """(4, 3) corners of a rectangle on the wall y = wall_y, centred at x = centre_x, z = 1.2."""
    x0, x1 = centre_x - length / 2, centre_x + length / 2
    z0, z1 = 1.2 - height / 2, 1.2 + height / 2
    return np.array([[x0, wall_y, z0], [x1, wall_y, z0], [x1, wall_y, z1], [x0, wall_y, z1]])


def _sighting(explorer: str, deposit: int, corners: np.ndarray, views: int, points: int = 100, mineral="iron", part=0):
    return Sighting(
        explorer_id=explorer,
        deposit_id=deposit,
        part=part,
        mineral=mineral,
        corners=corners,
        normal=np.array([0.0, -1.0, 0.0]),
        centroid=corners.mean(axis=0),
        views=views,
        points=points,
    )


def test_a_deposit_two_explorers_saw_is_planned_once_from_the_better_observed():
    # The same vein: alpha saw all of it in 12 frames, bravo 3 m of it, 6 cm off, in 30 frames.
    alpha = _sighting("alpha", 4, _wall_rectangle(10.0, 4.0), views=12, points=900)
    bravo = _sighting("bravo", 2, _wall_rectangle(9.06, 3.0) + [0.0, 0.03, 0.05], views=30, points=400)
    other = _sighting("bravo", 3, _wall_rectangle(16.0, 1.0), views=5)  # a different deposit, 5 m on
    magnesite = _sighting("alpha", 5, _wall_rectangle(10.0, 1.0), views=9, mineral="magnesite")  # other class
    merged = merge_sightings([alpha, bravo, other, magnesite])
    assert len(merged) == 3
    vein = next(m for m in merged if len(m.members) == 2)
    assert vein.duplicated and vein.keep == [1]  # bravo's: more views
    assert vein.sources == [("bravo", 2), ("alpha", 4)]  # the planned one first, then the other
    assert not any(m.duplicated for m in merged if m is not vein)
    # Ties: more views equal, more points wins; everything equal, the lower Explorer id.
    tied = merge_sightings([alpha, _sighting("bravo", 2, bravo.corners, views=12, points=400)])
    assert tied[0].sources[0] == ("alpha", 4)
    tied = merge_sightings([_sighting("bravo", 2, alpha.corners, views=12, points=900), alpha])
    assert tied[0].sources[0] == ("alpha", 4) and tied[0].keep == [1]


def test_merging_is_the_same_in_any_order_and_joins_split_parts():
    # Alpha split one broad deposit into two polygons (parts); bravo saw it as one: one group,
    # both of alpha's parts planned (alpha saw it more often), bravo's dropped.
    parts = [
        _sighting("alpha", 7, _wall_rectangle(20.0, 1.0), views=20, part=0),
        _sighting("alpha", 7, _wall_rectangle(21.1, 1.0), views=20, part=1),
    ]
    whole = _sighting("bravo", 1, _wall_rectangle(20.55, 2.2), views=8)
    far = _sighting("alpha", 8, _wall_rectangle(40.0, 1.0), views=3)
    sightings = [*parts, whole, far]
    merged = merge_sightings(sightings)
    key = [(m.keep, m.sources) for m in merged]
    assert key == [([0, 1], [("alpha", 7), ("bravo", 1)]), ([3], [("alpha", 8)])]
    rng = np.random.default_rng(0)
    for _ in range(5):
        order = rng.permutation(len(sightings))
        again = merge_sightings([sightings[i] for i in order])
        assert [(sorted(int(order[i]) for i in m.keep), m.sources) for m in again] == key


def test_same_deposit_needs_class_facing_plane_and_overlap():
    config = MergeConfig()
    a = _sighting("alpha", 1, _wall_rectangle(0.0, 2.0), views=3)
    assert same_deposit(a, _sighting("bravo", 1, _wall_rectangle(0.5, 2.0), views=3), config)
    assert not same_deposit(a, _sighting("alpha", 2, _wall_rectangle(0.5, 2.0), views=3), config)  # one Explorer
    assert not same_deposit(a, _sighting("bravo", 1, _wall_rectangle(2.5, 2.0), views=3), config)  # beside it
    assert not same_deposit(a, _sighting("bravo", 1, _wall_rectangle(0.0, 2.0, wall_y=-2.0), views=3), config)
    flipped = _sighting("bravo", 1, _wall_rectangle(0.0, 2.0), views=3)
    flipped.normal = -flipped.normal  # the other side of a thin pillar
    assert not same_deposit(a, flipped, config)


def _corridor(length: float, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) points on a smooth straight drift 4 m wide, 3 m high, along x (walls, floor, roof)."""
    x = rng.uniform(0.0, length, 40_000)
    u = rng.uniform(0.0, 1.0, 40_000)
    side = rng.integers(0, 4, 40_000)
    y = np.where(side == 0, -2.0, np.where(side == 1, 2.0, -2.0 + 4.0 * u))
    z = np.where(side == 2, 0.0, np.where(side == 3, 3.0, 3.0 * u))
    return np.column_stack([x, y, z]) + rng.normal(0.0, 0.01, (40_000, 3))


def test_registration_is_refused_as_degenerate_along_a_straight_drift_and_named():
    rng = np.random.default_rng(3)
    reference = _corridor(40.0, rng)
    moving = _corridor(40.0, rng) - [5.0, 0.0, 0.0]  # the same drift, its own frame 5 m along it
    guess = np.eye(4)
    guess[0, 3] = 4.6  # a good guess: ICP still cannot tell where along the drift it is
    result = register_maps(moving, reference, AlignConfig(), guess=guess)
    assert result.status == "refused" and result.reason == "degenerate" and result.reason in REFUSALS
    assert "pinned" in result.detail and result.constraint < AlignConfig().min_constraint
    record = frame_alignment(result, "alpha")
    assert record.status == "refused" and record.reason == "degenerate"
    assert np.array_equal(record.world_from_odom, np.eye(4))  # a refused alignment moves nothing
    # Too small a map: refused before any matching.
    tiny = register_maps(moving[:50], reference, AlignConfig())
    assert tiny.status == "refused" and tiny.reason == "too_few_points"


def test_surveyed_frame_is_the_configured_pose_and_a_bundle_stays_as_it_was_at_identity():
    assert frame_alignment(surveyed(AlignConfig())) is None  # one Explorer: the bundle is unchanged
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = [12.0, -3.0, 0.5]
    record = frame_alignment(surveyed(AlignConfig(world_from_odom=T.tolist())))
    assert record.status == "surveyed" and np.allclose(record.world_from_odom, T)
    bad = T.copy()
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="orthonormal"):
        surveyed(AlignConfig(world_from_odom=bad.tolist()))
