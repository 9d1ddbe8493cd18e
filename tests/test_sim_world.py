"""World, deposit and determinism tests of the simulator (small, fast configurations)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sim_helpers import raw_messages, short_config

from explorer.sim.config import SimConfig
from explorer.sim.deposits import Deposit
from explorer.sim.layout import LayoutError, procedural_layout
from explorer.sim.run import build_world, simulate


@pytest.fixture(scope="module")
def world():
    return build_world(short_config())


def test_layout_has_junctions_and_length():
    cfg = SimConfig()
    drifts = procedural_layout(cfg, np.random.default_rng([0, 1]))
    assert len(drifts) == cfg.n_junctions + 1
    total = sum(np.linalg.norm(np.diff(d, axis=0), axis=1).sum() for d in drifts)
    assert total == pytest.approx(cfg.total_length_m, rel=0.02)
    for branch in drifts[1:]:
        # A junction: the branch starts on the main drift.
        assert np.linalg.norm(drifts[0] - branch[0], axis=1).min() < 1e-9


def test_layout_rejects_impossible_junction():
    with pytest.raises(LayoutError):
        procedural_layout(SimConfig(total_length_m=20.0, first_junction_m=15.0), np.random.default_rng(0))


def test_cross_section_and_rough_walls(world):
    route = world.route
    s = np.linspace(1.0, 5.0, 40)  # before the first junction at 6 m
    pts = route.at(s)
    tang = route.tangent(s)
    left = np.stack([-tang[:, 1], tang[:, 0], np.zeros_like(s)], axis=1)
    up = np.tile([0.0, 0.0, 1.0], (s.size, 1))
    o = pts + up * 1.0
    width = world.cast(o, left).t + world.cast(o, -left).t
    height = world.cast(pts + up * 0.2, up).t + 0.2
    assert np.median(width) == pytest.approx(4.0, abs=0.4)
    assert np.median(height) == pytest.approx(3.5, abs=0.35)
    # Not a smooth tube: the wall distance varies along the drift by centimetres to decimetres.
    assert 0.02 < np.std(world.cast(o, left).t) < 0.4


def test_mesh_is_closed_around_the_robot(world):
    rng = np.random.default_rng(0)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = world.route.at(np.array([3.0]))[0] + [0, 0, 1.2]
    hits = world.cast(np.broadcast_to(o, d.shape), d)
    assert hits.valid.mean() > 0.98  # only rays along the drift axis may escape far


def test_deposit_contains_vein_and_patch():
    c = np.zeros(3)
    vein = Deposit(
        id=1,
        mineral="iron",
        center=c,
        normal=np.array([0, -1.0, 0]),
        t1=np.array([1.0, 0, 0]),
        t2=np.array([0, 0, 1.0]),
        length=3.0,
        width=0.2,
    )
    pts = np.array([[0, 0, 0], [1.4, 0, 0.05], [1.6, 0, 0], [0, 0, 0.15], [0, 0.6, 0]])
    np.testing.assert_array_equal(vein.contains(pts), [True, True, False, False, False])
    patch = Deposit(
        id=2,
        mineral="magnesite",
        center=c,
        normal=np.array([0, -1.0, 0]),
        t1=np.array([1.0, 0, 0]),
        t2=np.array([0, 0, 1.0]),
        radius=0.5,
        harmonics=np.zeros((3, 2)),
    )
    np.testing.assert_array_equal(
        patch.contains(np.array([[0.4, 0, 0], [0.6, 0, 0], [0, 0.1, 0.3]])), [True, False, True]
    )


def test_label_lookup_agrees_with_shape(world):
    from explorer.sim.run import sensor_mounts, sensor_times
    from explorer.sim.sensors import camera_model
    from explorer.sim.trajectory import Trajectory
    from explorer.sim.world import place_deposits

    cfg = short_config()
    traj = Trajectory(world.route, cfg, cfg.seed)
    T_wc = traj.poses(sensor_times(cfg)["camera"]) @ sensor_mounts(cfg)["T_base_camera"]
    deps = place_deposits(
        world, traj.driven_range(), T_wc, camera_model(cfg), cfg, np.random.default_rng([cfg.seed, 2])
    )
    world.set_deposits(deps)
    assert len(deps) >= 2
    for dep in deps:
        pts, area = world.deposit_surface(dep, np.random.default_rng(1), spacing=0.02)
        assert area > 0.02 and pts.shape[0] > 20
        # Rays aimed at the deposit's surface samples from the drift get its id back.
        sample = pts[np.random.default_rng(2).choice(pts.shape[0], size=min(300, pts.shape[0]), replace=False)]
        origin = sample + dep.normal * 1.0
        d = sample - origin
        dist = np.linalg.norm(d, axis=1)
        hits = world.cast(origin, d / dist[:, None])
        ids = world.deposit_ids(hits.points, hits.prim)
        close = np.abs(hits.t - dist) < 0.01
        assert close.mean() > 0.8 and (ids[close] == dep.id).mean() > 0.97


def test_deposits_sharing_a_large_triangle_keep_their_own_hits():
    """A flat face of a real mesh is a few large triangles: two deposits side by side on one
    triangle each keep every point of their own shape (before, the one installed last owned
    the triangle and the other's hits on it rendered as rock)."""
    from explorer.sim.trajectory import Route
    from explorer.sim.world import World

    # A 6 x 3 m wall in the plane y = 2 facing -y, two triangles only.
    verts = np.array([[-3.0, 2, 0], [3.0, 2, 0], [3.0, 2, 3], [-3.0, 2, 3]])
    wall = World(
        "flat-face",
        verts,
        np.array([[0, 1, 2], [0, 2, 3]]),
        Route.from_polyline(np.array([[-2.0, 0, 0], [2.0, 0, 0]])),
        seed=0,
    )
    patch = dict(
        mineral="magnesite",
        normal=np.array([0, -1.0, 0]),
        t1=np.array([1.0, 0, 0]),
        t2=np.array([0, 0, 1.0]),
        radius=0.4,
        harmonics=np.zeros((3, 2)),
    )
    left = Deposit(id=1, center=np.array([-0.6, 2.0, 1.5]), **patch)
    right = Deposit(id=2, center=np.array([0.6, 2.0, 1.5]), **patch)
    wall.set_deposits([left, right])
    for dep in (left, right):
        pts, area, tris, _ = wall.deposit_surface(dep, np.random.default_rng(0), spacing=0.02, return_triangles=True)
        assert area == pytest.approx(np.pi * 0.4**2, rel=0.05)
        np.testing.assert_array_equal(wall.deposit_ids(pts, tris), dep.id)
    between = np.array([[0.0, 2.0, 1.5], [0.0, 2.0, 0.3]])
    np.testing.assert_array_equal(wall.deposit_ids(between, np.array([0, 0])), 0)


def _tiny(seed: int) -> SimConfig:
    return short_config(
        seed=seed,
        duration_s=0.35,
        camera_width=96,
        camera_height=72,
        lidar_columns=256,
        lidar_beams=16,
        total_length_m=30.0,
    )


def test_same_seed_identical_and_different_seed_differs(tmp_path):
    a = simulate(_tiny(5), tmp_path / "a", progress=False)
    b = simulate(_tiny(5), tmp_path / "b", progress=False)
    c = simulate(_tiny(6), tmp_path / "c", progress=False)
    ma, mb, mc = (raw_messages(r.out_dir / "bag") for r in (a, b, c))
    assert len(ma) == len(mb) > 10
    assert ma == mb
    assert (tmp_path / "a" / "ground_truth.json").read_bytes() == (tmp_path / "b" / "ground_truth.json").read_bytes()
    gta = json.loads((tmp_path / "a" / "ground_truth.json").read_text())
    gtc = json.loads((tmp_path / "c" / "ground_truth.json").read_text())
    assert gta["route"]["polyline"] != gtc["route"]["polyline"]
    images_a = [raw for topic, _, raw in ma if topic == "/camera/image_raw"]
    images_c = [raw for topic, _, raw in mc if topic == "/camera/image_raw"]
    assert images_a[0] != images_c[0]


def test_gm_kum_route_found_and_recorded(tmp_path):
    from explorer.datasets import load_ground_truth
    from explorer.sim.run import GM_KUM_PATH

    if not GM_KUM_PATH.exists():
        pytest.skip(f"{GM_KUM_PATH} not present (needs ../shared/data)")
    cfg = short_config(world="gm-kum", duration_s=1.5, camera_width=160, camera_height=120, lidar_columns=512)
    world = build_world(cfg)
    assert world.route.length > 50.0
    s = np.linspace(0, world.route.length, 60)
    p = world.route.at(s)
    up = np.tile([0.0, 0.0, 1.0], (s.size, 1))
    # The route runs on the floor with headroom: a ray down from 1 m finds the floor about 1 m
    # below, a ray up finds the roof more than 1 m above.
    down = world.cast(p + up, -up).t
    assert np.median(np.abs(down - 1.0)) < 0.2
    assert np.median(world.cast(p + up, up).t) > 1.0
    simulate(cfg, tmp_path / "gm", progress=False)
    gt = load_ground_truth(tmp_path / "gm")
    assert gt.world == "gm-kum" and len(gt.deposits) >= 1
    assert all(d.extra["camera_frames_seen"] >= 1 for d in gt.deposits)


def test_user_mesh_errors_are_clear(tmp_path):
    from explorer.sim.meshworld import load_mesh_world
    from explorer.sim.world import WorldError

    with pytest.raises(WorldError, match="does not exist"):
        load_mesh_world(tmp_path / "none.stl", SimConfig())
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(WorldError, match="unsupported"):
        load_mesh_world(tmp_path / "x.txt", SimConfig())


def test_odometry_drift_is_optional_and_grows():
    from explorer.sim.trajectory import Trajectory, odometry

    cfg = short_config(duration_s=20.0, odom_drift=True, odom_yaw_drift_deg_per_m=0.5)
    from explorer.sim.trajectory import Route

    route = Route.from_polyline(np.array([[0.0, 0, 0], [40.0, 0, 0]]))
    traj = Trajectory(route, cfg, 0)
    t = np.arange(0, 20.0, 0.02)
    truth = traj.poses(t)
    np.testing.assert_array_equal(odometry(truth, cfg.model_copy(update={"odom_drift": False}), 0), truth)
    odo = odometry(truth, cfg, 0)
    err = np.linalg.norm(odo[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert err[0] == 0 and err[-1] > 0.05 and err[-1] > err[len(err) // 4]
    speed = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1) / 0.02
    assert speed.mean() == pytest.approx(cfg.speed_mps, rel=0.05) and 0.5 <= cfg.speed_mps <= 1.0


def test_rolling_lidar_skews_a_moving_scan(world):
    from explorer.sim.run import sensor_mounts
    from explorer.sim.sensors import LidarScanner
    from explorer.sim.trajectory import Trajectory

    cfg = short_config(lidar_dropout=0.0, lidar_range_noise_m=0.0)
    traj = Trajectory(world.route, cfg, 0)
    T_bl = sensor_mounts(cfg)["T_base_lidar"]
    still = LidarScanner(world, cfg).scan(traj.poses(np.array([1.0]))[0] @ T_bl, np.random.default_rng(0))
    cols = 1.0 + np.arange(cfg.lidar_columns) / cfg.lidar_columns / cfg.lidar_rate_hz
    rolled = LidarScanner(world, cfg.model_copy(update={"lidar_rolling": True})).scan(
        traj.poses(cols) @ T_bl, np.random.default_rng(0)
    )
    assert still.points.shape[0] > 30000
    r_still = np.linalg.norm(still.points, axis=1)
    assert 0.3 <= r_still.min() and r_still.max() <= cfg.lidar_max_range_m
    # The last columns fire ~0.1 s later, about 7 cm further along: the scans differ.
    assert abs(rolled.points.shape[0] - still.points.shape[0]) < 0.02 * still.points.shape[0]
    assert not np.allclose(np.sort(np.linalg.norm(rolled.points, axis=1))[:1000], np.sort(r_still)[:1000], atol=1e-3)


def test_user_mesh_route_follows_the_drifts(tmp_path, world):
    """A procedural mine saved as PLY and loaded as a user mesh: the route finder, knowing
    nothing of the centrelines, drives along them."""
    import open3d as o3d

    from explorer.sim.meshworld import load_mesh_world

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(world.vertices), o3d.utility.Vector3iVector(world.triangles)
    )
    path = tmp_path / "mine.ply"
    o3d.io.write_triangle_mesh(str(path), mesh)
    found = load_mesh_world(path, short_config())
    centre = np.vstack(world.drifts)
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(centre).query(found.route.xyz[:, :2])
    main_len = np.linalg.norm(np.diff(world.drifts[0], axis=0), axis=1).sum()
    assert found.route.length > 0.6 * main_len
    assert np.percentile(dist, 95) < 0.8
    assert np.abs(found.route.xyz[:, 2]).max() < 0.3  # on the floor
