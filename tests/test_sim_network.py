"""The long-mission layout (`layout: network`): a kilometre of drifts with cross-cut
junctions and a loop that drives back through a mapped drift; deposits along the drive; a
camera slower than the LiDAR. Layout checks run on the full 1.2 km network (pure geometry);
mesh checks on a compact network, so the whole file runs in about a minute."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from sim_helpers import raw_messages, short_config

from explorer.sim.config import SimConfig
from explorer.sim.layout import network_layout
from explorer.sim.run import build_world, resolved_layout, sensor_mounts, sensor_times, simulate
from explorer.sim.sensors import camera_model
from explorer.sim.trajectory import Route, Trajectory
from explorer.sim.world import place_deposits


def _length(poly: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())


def _revisits(route: Route, width: float) -> np.ndarray:
    """(M,) bool per route sample: within `width` of a sample driven > 3 widths of arc earlier."""
    tree = cKDTree(route.xyz[:, :2])
    out = np.zeros(route.s.size, dtype=bool)
    for k in range(0, route.s.size, 10):
        near = np.asarray(tree.query_ball_point(route.xyz[k, :2], width), dtype=np.int64)
        out[k] = bool(near.size and (route.s[near] < route.s[k] - 3 * width).any())
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kilometre_network_has_junctions_a_loop_and_a_drivable_route(seed):
    cfg = SimConfig(seed=seed, total_length_m=1200.0, duration_s=1800.0)
    assert resolved_layout(cfg) == "network"  # automatic from 500 m of drifts
    assert resolved_layout(SimConfig()) == "straight"  # the default mine is unchanged
    drifts, centre = network_layout(cfg, np.random.default_rng([seed, 1]))
    total = sum(_length(d) for d in drifts)
    assert total >= 1000.0 and total == pytest.approx(cfg.total_length_m, rel=0.03)
    a, b, cuts = drifts[0], drifts[1], drifts[2:]
    assert len(cuts) == cfg.n_junctions + 2
    for cut in cuts:
        # A cross-cut joins the two drifts: it starts on A's centreline and ends on B's.
        assert cKDTree(a).query(cut[0])[0] < 0.3 and cKDTree(b).query(cut[-1])[0] < 0.3
    route = Route.from_polyline(np.column_stack([centre, np.zeros(len(centre))]), smooth_m=1.5)
    # Long enough for the mission: the robot drives until the end, it never parks at a wall.
    assert route.length >= cfg.speed_mps * cfg.duration_s
    # Inside the drifts everywhere: within 1 m of some centreline (the drift is 4 m wide; the
    # smoothed route cuts the cross-cut corners by about 0.6 m).
    tree = cKDTree(np.vstack(drifts))
    assert tree.query(route.xyz[:, :2])[0].max() < 1.0
    # The loop: after A, the far cross-cut and B, the route drives A again.
    again = _revisits(route, cfg.drift_width_m)
    first_again = route.s[np.flatnonzero(again)[0]]
    assert first_again > _length(a) + _length(b)
    assert again.sum() * 0.05 * 10 > 100.0  # more than 100 m of it, inside the 1350 m drive
    assert first_again + 100.0 < cfg.speed_mps * cfg.duration_s


@pytest.fixture(scope="module")
def compact():
    """A 320 m network (two ~140 m drifts, 15 m apart), meshed, with deposits placed; the
    360 m drive goes round the loop and 55 m into the first drift again."""
    cfg = SimConfig(
        layout="network",
        total_length_m=320.0,
        network_spacing_m=15.0,
        n_junctions=1,
        duration_s=480.0,
        camera_rate_hz=1.0,
    )
    world = build_world(cfg)
    traj = Trajectory(world.route, cfg, cfg.seed)
    T_wc = traj.poses(sensor_times(cfg)["camera"]) @ sensor_mounts(cfg)["T_base_camera"]
    deposits = place_deposits(
        world, traj.driven_range(), T_wc, camera_model(cfg), cfg, np.random.default_rng([cfg.seed, 2])
    )
    world.set_deposits(deposits)
    return cfg, world, traj


def test_network_route_runs_in_the_free_space(compact):
    cfg, world, _ = compact
    s = np.arange(1.0, world.route.length - 1.0, 2.0)
    p = world.route.at(s)
    up = np.tile([0.0, 0.0, 1.0], (s.size, 1))
    tang = world.route.tangent(s)
    left = np.stack([-tang[:, 1], tang[:, 0], np.zeros_like(s)], axis=1)
    o = p + up * 1.0
    # Floor 1 m below, the roof above head height, walls at least 1.2 m to either side.
    assert np.abs(world.cast(o, -up).t - 1.0).max() < 0.2
    assert world.cast(o, up).t.min() > 1.5
    assert min(world.cast(o, left).t.min(), world.cast(o, -left).t.min()) > 1.2
    # Closed: rays in every direction from the route hit a wall (the mine is one watertight piece,
    # tile seams included).
    rng = np.random.default_rng(0)
    d = rng.normal(size=(s.size * 50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert world.cast(np.repeat(o, 50, axis=0), d).valid.mean() > 0.995


def test_network_deposits_along_the_whole_drive_and_not_twice(compact):
    cfg, world, traj = compact
    s0, s1 = traj.driven_range()
    assert s1 - s0 > 250.0
    cand = np.array(
        [world.route.s[np.argmin(np.linalg.norm(world.route.xyz - d.center, axis=1))] for d in world.deposits]
    )
    # Every 50 m of drive up to the revisit has deposits beside it.
    again = _revisits(world.route, cfg.drift_width_m)
    first_again = world.route.s[np.flatnonzero(again)[0]]
    edges = np.arange(s0, min(first_again, s1) - 10.0, 50.0)
    counts = np.histogram(cand, bins=np.append(edges, min(first_again, s1)))[0]
    assert (counts >= 3).all(), counts
    # The second pass through a drift adds none: its walls already carry deposits.
    assert s1 > first_again + 40.0
    T_wc = traj.poses(sensor_times(cfg)["camera"]) @ sensor_mounts(cfg)["T_base_camera"]
    again_only = place_deposits(world, (first_again + 5.0, s1), T_wc, camera_model(cfg), cfg, np.random.default_rng(5))
    first_pass = place_deposits(
        world, (s0, s0 + s1 - first_again - 5.0), T_wc, camera_model(cfg), cfg, np.random.default_rng(5)
    )
    assert len(again_only) == 0 and len(first_pass) >= 5
    # Ground-truth surfaces exist for every deposit (the ground-truth file measures them).
    for dep in world.deposits[:: max(len(world.deposits) // 8, 1)]:
        _, area = world.deposit_surface(dep, np.random.default_rng(0), spacing=0.03)
        assert area > 0.02


def test_camera_rate_below_lidar_rate(tmp_path):
    cfg = short_config(
        duration_s=2.0, camera_rate_hz=2.0, camera_width=96, camera_height=72, lidar_columns=256, lidar_beams=16
    )
    result = simulate(cfg, tmp_path / "slow", progress=False)
    topics = [t for t, _, _ in raw_messages(tmp_path / "slow" / "bag")]
    n_cam = sum(t == "/camera/image_raw" for t in topics)
    assert n_cam == result.n_camera == 4  # 0.021, 0.521, 1.021, 1.521 s
    assert sum(t == "/ground_truth/labels" for t in topics) == n_cam
    assert sum(t == "/camera/camera_info" for t in topics) == n_cam
    assert sum(t == "/lidar/points" for t in topics) == result.n_lidar == 21
