"""End to end without the simulator: an analytic drift with four wall deposits, seen from a
moving robot with range noise and odometry jitter -> Locate -> Track -> Model -> Plan ->
Evaluate gives one polygon per deposit with small normal error and high IoU."""

import numpy as np
import pytest

from explorer.config import LocateConfig, ModelConfig, PlanConfig, TrackConfig
from explorer.evaluate import Deposit, evaluate
from explorer.files import write_atomic
from explorer.locate import LidarProjector
from explorer.model import model_boxes
from explorer.plan import build_scene_graph
from explorer.testing.drift import (
    T_CAMERA_LIDAR,
    DriftScene,
    camera,
    lidar_directions,
    pose,
    scan,
    segment,
)
from explorer.track import DepositMap, PoseBuffer

MINERALS = {1: "iron", 2: "magnesite"}


def _run(tmp_path=None, interrupt_at=None):
    scene = DriftScene()
    cam = camera()
    projector = LidarProjector(cam, T_CAMERA_LIDAR, LocateConfig())
    dirs = lidar_directions(64, 1024)  # 65k points, 0.7 degree rings: 5 cm apart at 4 m
    rng = np.random.default_rng(7)
    odom = PoseBuffer()
    frames = []
    for k, x in enumerate(np.arange(0.0, 12.5, 0.75)):
        yaw = 55.0 if k % 2 == 0 else -55.0
        stamp = 1_000_000_000 + k * 100_000_000
        true_pose = pose(x, 0.1 * np.sin(k), 1.2, yaw)
        # Odometry 20 ms either side of the scan; the scan stamp sits between them.
        odom.append(stamp - 20_000_000, true_pose)
        odom.append(stamp + 20_000_000, true_pose)
        frames.append((stamp, true_pose))
    dm = DepositMap(TrackConfig())
    for k, (stamp, true_pose) in enumerate(frames):
        if interrupt_at is not None and k == interrupt_at:
            write_atomic(tmp_path / "map.npz", dm.to_bytes())
            dm = DepositMap.from_bytes((tmp_path / "map.npz").read_bytes())
        points = scan(scene, true_pose, dirs, range_noise_m=0.01, rng=rng)
        conf, labels, inst, rgb = segment(scene, cam, true_pose)
        cloud = projector.augment(points, conf, labels, inst, rgb)
        T = odom.at(stamp)
        # Odometry jitter: 1 cm, 0.2 degree.
        jitter = pose(*rng.normal(0, 0.01, 3), rng.normal(0, 0.2))
        dm.add_cloud(cloud, T @ jitter, stamp)
    polys = model_boxes(dm.iter_boxes(), ModelConfig(ransac_backend="numpy"))
    return scene, dm, polys


def test_pipeline_recovers_each_wall_deposit(tmp_path):
    scene, dm, polys = _run()
    truth = scene.ground_truth()
    assert len(dm) == len(truth)
    assert len(polys) == len(truth)
    pred = [Deposit.from_polygon(p, MINERALS[p.label]) for p in polys]
    r = evaluate(pred, truth, gate_m=0.5)
    assert r["overall"]["precision"] == 1.0 and r["overall"]["recall"] == 1.0
    assert r["overall"]["normal_error_deg"]["max"] < 5.0
    assert r["overall"]["iou"]["median"] > 0.6
    assert r["overall"]["centroid_error_m"]["max"] < 0.15
    graph = build_scene_graph(polys, PlanConfig(area_linkage_m=3.0, n_inspectors=2))
    assert {d.box_id for d in graph.deposits} == set(dm.boxes)
    assert {a.inspector for a in graph.areas} == {0, 1}


@pytest.mark.slow
def test_checkpoint_resume_mid_run_gives_the_same_polygons(tmp_path):
    _, dm_a, polys_a = _run()
    _, dm_b, polys_b = _run(tmp_path, interrupt_at=7)
    assert len(polys_a) == len(polys_b)
    for a, b in zip(polys_a, polys_b, strict=True):
        np.testing.assert_array_equal(a.corners, b.corners)
        np.testing.assert_array_equal(a.normal, b.normal)
