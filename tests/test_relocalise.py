"""Re-localisation on revisits (explorer/track/relocalise.py): the revisit rule on paths, ICP of
a scan against a rough-walled drift from a guess off by the drift of a revisit, its refusals,
and Mapping on an out-and-back drive whose odometry is off on the way back: re-localised, the
way back adds (almost) no ghost voxels, and the correction is the drift."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from explorer.config import MissionConfig, RelocaliseConfig
from explorer.locate.project import AUGMENTED_CLOUD_DTYPE
from explorer.pipeline import Mapping, PerceivedScan
from explorer.track.relocalise import Registration, RevisitDetector, register_scan


def _pose(x: float, y: float, yaw_deg: float, z: float = 1.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = (x, y, z)
    return T


def _drift_surface(x_max: float, step: float = 0.1, roughness: float = 2.0) -> np.ndarray:
    """(N, 3) points of a 4 m wide, 3.5 m high drift along x from -5 to x_max with rough walls
    (incommensurate bumps of up to 0.35 m * roughness, blasting's overbreak) and a flat floor and
    roof. At roughness 2 the walls pin the drift's axis (eigenvalue ~0.04 >= min_constraint);
    at 1 they hardly do (~0.01, like the simulator's drifts)."""
    xs = np.arange(-5.0, x_max, step)
    zs = np.arange(0.0, 3.5, step)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    bump = roughness * (
        0.15 * np.sin(1.3 * X) * np.cos(1.7 * Z) + 0.12 * np.sin(0.37 * X + 1.0) + 0.08 * np.sin(2.9 * X + Z)
    )
    walls = [np.stack([X, s * (2.0 + bump), Z], -1).reshape(-1, 3) for s in (-1.0, 1.0)]
    ys = np.arange(-2.0, 2.0, step)
    X2, Y2 = np.meshgrid(xs, ys, indexing="ij")
    flats = [np.stack([X2, Y2, np.full_like(X2, z)], -1).reshape(-1, 3) for z in (0.0, 3.5)]
    return np.concatenate(walls + flats).astype(np.float32)


def _smooth_drift(x_max: float, step: float = 0.1) -> np.ndarray:
    """The same drift with flat walls: nothing pins a shift along its axis."""
    return _drift_surface(x_max, step, roughness=0.0)


def _scan(surface: np.ndarray, T_world_lidar: np.ndarray, reach: float = 12.0) -> np.ndarray:
    """The surface points within `reach` of the sensor, in the lidar frame."""
    near = surface[np.linalg.norm(surface[:, :2] - T_world_lidar[:2, 3], axis=1) < reach].astype(np.float64)
    inv = np.linalg.inv(T_world_lidar)
    return (near @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32)


def test_revisit_needs_the_sensor_back_where_it_was_long_ago():
    cfg = RelocaliseConfig(revisit_radius_m=3.0, revisit_min_path_m=30.0)
    straight = RevisitDetector(cfg)
    fired = []
    for x in np.arange(0.0, 100.0, 0.5):  # one pass: never
        straight.advance(np.array([x, 0.0, 1.0]))
        fired.append(straight.is_revisit(np.array([x, 0.0, 1.0])))
    assert not any(fired)
    back = RevisitDetector(cfg)
    path = np.r_[np.arange(0.0, 40.0, 0.5), np.arange(40.0, 0.0, -0.5)]
    fired = []
    for x in path:
        back.advance(np.array([x, 0.0, 1.0]))
        fired.append(back.is_revisit(np.array([x, 0.0, 1.0])))
    first = path[80 + int(np.argmax(fired[80:]))]
    # back at x it was at 30 m of path ago, less the 3 m radius: 40 - (30 - 3) / 2 = 26.5
    assert not any(fired[:80]) and 26.0 <= first <= 27.0 and all(fired[80 + int(np.argmax(fired[80:])) :])
    restored = RevisitDetector.from_arrays(back.to_arrays(), cfg)
    assert restored.path_m == back.path_m and restored.is_revisit(np.array([5.0, 0, 1.0]))


@settings(max_examples=40, deadline=None)
@given(
    steps=st.lists(
        st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-0.3, 0.3)), min_size=1, max_size=150
    ),
    rewind_at=st.integers(0, 150),
)
def test_revisit_index_answers_as_a_scan_over_every_sample(steps, rewind_at):
    """The hash grid gives what a scan over every remembered position gives, after a rewind too."""
    cfg = RelocaliseConfig(revisit_radius_m=3.0, revisit_min_path_m=8.0, sample_every_m=0.5)
    detector = RevisitDetector(cfg)
    position, mark = np.zeros(3), None
    for k, step in enumerate(steps):
        if k == rewind_at:
            mark = (detector.mark(), position.copy())
        position = position + np.asarray(step)
        detector.advance(position)
        samples, sample_path = detector._xyz[: detector._n], detector._path[: detector._n]
        old = sample_path <= detector.path_m - cfg.revisit_min_path_m
        expected = bool(old.any()) and bool(np.linalg.norm(samples[old] - position, axis=1).min() <= 3.0)
        assert detector.is_revisit(position) == expected
    if mark is not None:
        detector.rewind(mark[0])
        fresh = RevisitDetector(cfg)
        replay = np.zeros(3)
        for step in steps[:rewind_at]:
            replay = replay + np.asarray(step)
            fresh.advance(replay)
        assert detector._n == fresh._n and detector._cells == fresh._cells and detector.path_m == fresh.path_m
    restored = RevisitDetector.from_arrays(detector.to_arrays(), cfg)
    assert restored._cells == detector._cells and restored.is_revisit(position) == detector.is_revisit(position)


def test_registration_is_due_once_per_every_m_of_path_whatever_the_scan_rate():
    for spacing in (0.075, 0.375):  # 10 Hz and 2 Hz at 0.75 m/s
        detector = RevisitDetector(RelocaliseConfig(every_m=3.0))
        due = []
        for x in np.arange(0.0, 30.0, spacing):
            detector.advance(np.array([x, 0.0, 1.0]))
            due.append(detector.registration_due())
        assert due[0] and sum(due) == 10  # at 0, 3, ..., 27 m
        mark = detector.mark()
        detector.advance(np.array([31.0, 0.0, 1.0]))
        assert detector.registration_due()
        detector.rewind(mark)
        assert not detector.registration_due()  # the attempt at 31 m is undone with its scan
    # The path is the odometry's: a correction that jumps the corrected position adds none.
    detector = RevisitDetector(RelocaliseConfig())
    for k, x in enumerate(np.arange(0.0, 10.0, 0.5)):
        jump = 0.4 * (-1) ** k  # a correction flip-flopping across the drift
        detector.advance(np.array([x, jump, 1.0]), np.array([x, 0.0, 1.0]))
    assert detector.path_m == pytest.approx(9.5)
    # A checkpoint from before registered_at_m (state of 4 values): the next revisit scan registers.
    arrays = RevisitDetector(RelocaliseConfig()).to_arrays()
    arrays["state"] = arrays["state"][:4]
    assert RevisitDetector.from_arrays(arrays, RelocaliseConfig()).registration_due()


def _outcome(moved_m: float, turned_deg: float = 0.0, accepted: bool = True) -> Registration:
    return Registration(np.eye(4), 0.9, 0.05, accepted, "" if accepted else "refused", 0.1, moved_m, turned_deg)


def _path_between_registrations(detector: RevisitDetector, outcomes: list[Registration], spacing: float) -> list:
    """Drive on along x, one scan per `spacing` m of path; at each registration due, the next of
    `outcomes`; returns the path (m) from each registration to the next."""
    at = []
    x = detector.path_m
    while len(at) < len(outcomes):
        x += spacing
        detector.advance(np.array([x, 0.0, 1.0]))
        if detector.registration_due():
            detector.registered(outcomes[len(at)])
            at.append(detector.path_m)
    return np.round(np.diff(at), 6).tolist()


def test_registrations_grow_apart_while_the_correction_holds_and_close_up_when_it_moves():
    cfg = RelocaliseConfig(every_m=3.0, every_max_m=24.0, steady_step_m=0.01, steady_step_deg=0.25)
    steady, moved, turned, refused = (
        _outcome(0.004, 0.1),
        _outcome(0.05),
        _outcome(0.004, 0.5),
        _outcome(0.0, 0.0, False),
    )
    detector = RevisitDetector(cfg)
    # Each steady step doubles the path to the next (from every_m): 6, 12, 24, then at most every_max_m.
    assert _path_between_registrations(detector, [steady] * 7, 0.25) == [6.0, 12.0, 24.0, 24.0, 24.0, 24.0]
    # A step beyond steady_step_m, a turn beyond steady_step_deg or a refusal: every_m again.
    for outcome in (moved, turned, refused):
        detector.registered(outcome)
        assert detector.interval_m == cfg.every_m
        detector.registered(steady)
        detector.registered(steady)
        assert detector.interval_m == 4 * cfg.every_m
    # Leaving the revisit: the next one starts at every_m.
    detector.left_revisit()
    assert detector.interval_m == cfg.every_m
    # The interval is undone with its scan and round-trips through a checkpoint.
    detector.registered(steady)
    mark = detector.mark()
    detector.registered(steady)
    detector.rewind(mark)
    assert detector.interval_m == 2 * cfg.every_m
    assert RevisitDetector.from_arrays(detector.to_arrays(), cfg).interval_m == 2 * cfg.every_m
    arrays = detector.to_arrays()
    arrays["state"] = arrays["state"][:5]  # a checkpoint from before interval_m
    assert RevisitDetector.from_arrays(arrays, cfg).interval_m == cfg.every_m
    # every_max_m <= every_m: the fixed schedule of every_m.
    fixed = RevisitDetector(RelocaliseConfig(every_m=3.0, every_max_m=3.0))
    assert _path_between_registrations(fixed, [steady] * 4, 0.25) == [3.0, 3.0, 3.0]


def test_icp_puts_a_drifted_scan_back_on_the_map():
    surface = _drift_surface(40.0)
    truth = _pose(20.0, 0.3, 2.0)
    scan = _scan(surface, truth)
    cfg = RelocaliseConfig()
    guess = _pose(0.8, -0.5, 1.5) @ truth  # the drift of a revisit: ~1 m and 1.5 degrees
    got = register_scan(scan, guess, surface, cfg)
    assert got.accepted, got.reason
    assert np.linalg.norm(got.T_world_lidar[:3, 3] - truth[:3, 3]) < 0.05
    err = Rotation.from_matrix(got.T_world_lidar[:3, :3] @ truth[:3, :3].T).magnitude()
    assert np.degrees(err) < 0.3
    assert got.constraint > cfg.min_constraint
    assert got.fitness > 0.9 and got.rmse_m <= cfg.max_rmse_m  # pairs of 0.2 m voxel centroids: ~half a voxel apart
    # The step it reports is the one it took: what the schedule reads to know the correction holds.
    assert got.moved_m == pytest.approx(np.linalg.norm(got.T_world_lidar[:3, 3] - guess[:3, 3]))
    turned = Rotation.from_matrix(got.T_world_lidar[:3, :3] @ guess[:3, :3].T).magnitude()
    assert got.turned_deg == pytest.approx(np.degrees(turned), abs=1e-6)


def test_icp_refuses_what_it_cannot_trust():
    surface = _drift_surface(40.0)
    truth = _pose(20.0, 0.0, 0.0)
    scan = _scan(surface, truth)
    tight = RelocaliseConfig(max_correction_m=0.3)
    far = register_scan(scan, _pose(1.0, 0.0, 0.0) @ truth, surface, tight)
    assert (
        not far.accepted and "correction" in far.reason and np.array_equal(far.T_world_lidar, _pose(1.0, 0, 0) @ truth)
    )
    few = register_scan(scan[:50], truth, surface, RelocaliseConfig())
    assert not few.accepted and few.reason == "too few points"
    elsewhere = register_scan(scan, truth, surface[surface[:, 0] > 35.0], RelocaliseConfig())  # the map is not here
    assert not elsewhere.accepted
    # Degenerate geometry: ICP may slide along a smooth drift or a flat wall.
    smooth = _smooth_drift(40.0)
    # A smooth drift pins all but its axis: the pose is corrected across it, the guess kept along it.
    guess = _pose(0.5, 0.2, 0.5) @ truth
    slide = register_scan(_scan(smooth, truth), guess, smooth, RelocaliseConfig())
    assert slide.accepted and slide.constraint < 1e-3
    assert slide.T_world_lidar[0, 3] == pytest.approx(guess[0, 3], abs=1e-3)
    assert abs(slide.T_world_lidar[1, 3] - truth[1, 3]) < 0.05
    wall = smooth[np.abs(smooth[:, 1] - 2.0) < 1e-6]
    flat = register_scan(_scan(wall, truth), _pose(0.3, 0.0, 0.0) @ truth, wall, RelocaliseConfig())
    assert not flat.accepted and flat.reason.startswith("degenerate") and flat.constraint < 1e-6


def _perceived(index: int, scan: np.ndarray, T: np.ndarray) -> PerceivedScan:
    cloud = np.zeros(len(scan), dtype=AUGMENTED_CLOUD_DTYPE)
    cloud["x"], cloud["y"], cloud["z"] = scan[:, 0], scan[:, 1], scan[:, 2]
    return PerceivedScan(index, index * 10**8, T, cloud, np.zeros(len(scan), bool), np.zeros((0, 2)), {})


@pytest.mark.parametrize("enabled", [True, False])
def test_out_and_back_with_drifted_odometry(enabled):
    """Out 40 m and back; on the way back the odometry is 0.6 m and 1 degree off (the drift of
    the turn). Re-localised, the way back past the first revisit adds no ghost walls: voxels
    off the true surface, counted where no scan from before the first revisit (at x = 26.5 m,
    seeing 12 m) reached (x < 14 m)."""
    surface = _drift_surface(45.0)
    drift = _pose(0.6, -0.4, 1.0, z=0.0)
    config = MissionConfig.model_validate({"relocalise": {"enabled": enabled, "every_m": 0.0}})
    mapping = Mapping(config, 0.05)
    xs = np.r_[np.arange(0.0, 40.0, 1.0), np.arange(40.0, 0.0, -1.0)]
    for i, x in enumerate(xs):
        back = i >= 40
        truth = _pose(x, 0.0, 180.0 if back else 0.0)
        mapping.integrate(_perceived(i, _scan(surface, truth), drift @ truth if back else truth))
    points = mapping.world_map.points()
    off_surface = cKDTree(surface).query(points)[0] > 0.15
    ghosts = int(np.count_nonzero(off_surface & (points[:, 0] < 14.0)))
    counts = mapping.relocalisation
    if enabled:
        assert counts.revisit_scans > 0 and counts.accepted >= counts.revisit_scans - 2
        # the correction undoes the drift
        residual = mapping.pose_correction @ drift
        assert np.linalg.norm(residual[:3, 3]) < 0.1 + 0.02 * np.linalg.norm(truth[:3, 3])
        assert ghosts < 100, ghosts
    else:
        assert counts.revisit_scans == 0 and np.array_equal(mapping.pose_correction, np.eye(4))
        assert ghosts > 5_000, ghosts  # the ghost of every wall
    restored = Mapping(config, 0.05)
    restored.restore(mapping.state())
    assert np.array_equal(restored.pose_correction, mapping.pose_correction)
    assert restored.revisits.path_m == mapping.revisits.path_m


def test_registrations_grow_apart_on_a_revisit_whose_correction_holds():
    """Out 40 m and back with exact odometry (the 30-minute mission's case: steps of millimetres):
    once the scan sits on the map's voxel centres every registration finds the correction
    holding, so the path between them doubles from every_m and the map node registers about half
    as often as with the fixed schedule; the interval is part of the checkpointed state."""
    surface = _drift_surface(45.0)
    xs = np.r_[np.arange(0.0, 40.0, 1.0), np.arange(40.0, 0.0, -1.0)]
    accepted = {}
    for every_max_m in (3.0, 24.0):
        config = MissionConfig.model_validate({"relocalise": {"every_m": 3.0, "every_max_m": every_max_m}})
        mapping = Mapping(config, 0.05)
        for i, x in enumerate(xs):
            truth = _pose(x, 0.0, 180.0 if i >= 40 else 0.0)
            mapping.integrate(_perceived(i, _scan(surface, truth), truth))
        counts = mapping.relocalisation
        assert counts.revisit_scans > 20 and counts.rejected == 0
        # Nothing to correct but the map's voxel centres: half a 5 cm voxel off the floor and walls.
        corrected = mapping.pose_correction @ truth
        assert np.linalg.norm(corrected[:3, 3] - truth[:3, 3]) < 0.05
        accepted[every_max_m] = counts.accepted
        if every_max_m > 3.0:
            assert mapping.revisits.interval_m > config.relocalise.every_m
            restored = Mapping(config, 0.05)
            restored.restore(mapping.state())
            assert restored.revisits.interval_m == mapping.revisits.interval_m
    # Fixed: every 3 m of the 27 m back (9). Growing: the first steps move the scan by about half
    # a voxel onto the map's voxel centres (2.5 and 1.2 cm: every_m again), then 6, 12 m (5).
    assert accepted[3.0] >= 8 and accepted[24.0] <= 0.6 * accepted[3.0], accepted
