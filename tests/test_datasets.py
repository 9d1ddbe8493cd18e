"""Dataset adapters: pose interpolation, tf trees, ROS message decoding, the rosbag adapter on
a hand-written bag (custom topics, other lens models, no odometry), ground-truth loading."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from explorer.camera import CameraModel
from explorer.config import load_config
from explorer.datasets import load_ground_truth
from explorer.datasets.ground_truth import GroundTruthError
from explorer.datasets.poses import TransformTree
from explorer.datasets.rosbag import BagError, BagTopics, RosbagDataset, open_recording
from explorer.sim.recorder import BagRecorder
from explorer.track.pose import PoseBuffer, PoseError


def _T(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_pose_interpolation_linear_and_slerp():
    a = _T([0, 0, 0], [0, 0, 0])
    b = _T([0, 0, np.pi / 2], [2, 4, 0])
    odom = PoseBuffer()
    odom.append(0, a)
    odom.append(1_000_000_000, b)
    mid = odom.at(250_000_000)
    np.testing.assert_allclose(mid[:3, 3], [0.5, 1.0, 0.0])
    np.testing.assert_allclose(Rotation.from_matrix(mid[:3, :3]).as_rotvec(), [0, 0, np.pi / 8], atol=1e-12)
    for outside in (-1, 1_000_000_001):
        with pytest.raises(PoseError, match="outside the odometry span"):
            odom.at(outside)
    with pytest.raises(PoseError, match="does not increase"):
        odom.append(1_000_000_000, b)


def test_transform_tree_chains_and_inverts():
    tree = TransformTree()
    A = _T([0.1, 0.2, 0.3], [1, 2, 3])
    B = _T([-0.3, 0.0, 0.5], [0.5, -1, 0])
    tree.add("base", "lidar", A)
    tree.add("base", "camera", B)
    np.testing.assert_allclose(tree.lookup("camera", "lidar"), np.linalg.inv(B) @ A, atol=1e-12)
    np.testing.assert_allclose(tree.lookup("lidar", "camera") @ tree.lookup("camera", "lidar"), np.eye(4), atol=1e-12)
    with pytest.raises(KeyError):
        tree.lookup("camera", "imu")


def _write_bag(path, cam: CameraModel, n: int = 6, with_tf: bool = True, labels_topic: str = "/front/label_ids"):
    """A bag shaped like another robot's: its own topic names, no odometry."""
    rec = BagRecorder(
        path,
        compress=False,
        topics={"image": "/front/color", "camera_info": "/front/info", "points": "/os1/points", "labels": labels_topic},
    )
    T_base_lidar = _T([0, 0, 0.02], [0.1, 0, 1.0])
    R_opt = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = R_opt
    T_base_cam[:3, 3] = [0.3, 0, 0.8]
    with rec:
        if with_tf:
            rec.tf_static(0, [("base_link", "lidar", T_base_lidar), ("base_link", "camera_optical", T_base_cam)])
        for k in range(n):
            t_img = 1_000_000_000 + k * 100_000_000 + 13_000_000
            t_cld = 1_000_000_000 + k * 100_000_000
            rec.image(t_img, np.full((cam.height, cam.width, 3), k, dtype=np.uint8))
            rec.camera_info(t_img, cam)
            rec.labels(t_img, np.full((cam.height, cam.width), k, dtype=np.int32))
            pts = np.array([[5.0, 0.0, 0.0], [4.0, 1.0, 0.5], [np.nan, 0, 0]], dtype=np.float32)
            rec.points(t_cld, pts, np.array([1, 2, 3], dtype=np.float32))
    return np.linalg.inv(T_base_cam) @ T_base_lidar


@pytest.mark.parametrize(
    "model,coeffs",
    [
        ("rational_polynomial", [-0.2, 0.05, 0.001, -0.001, 0.0, 0.01, 0.002, 0.0]),
        ("equidistant", [0.1, -0.02, 0.003, -0.001]),
        ("plumb_bob", [-0.1, 0.01, 0, 0, 0]),
    ],
)
def test_rosbag_adapter_reads_any_lens_and_pairs(tmp_path, model, coeffs):
    cam = CameraModel(
        width=64,
        height=48,
        K=np.array([[50.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]]),
        distortion_model=model,
        distortion=np.array(coeffs),
    )
    T_cl = _write_bag(tmp_path / "bag", cam)
    with RosbagDataset(tmp_path / "bag", slop_s=0.02) as ds:
        assert (ds.topics.image, ds.topics.cloud, ds.topics.labels) == (
            "/front/color",
            "/os1/points",
            "/front/label_ids",
        )
        assert ds.camera.distortion_model == model
        np.testing.assert_allclose(ds.camera.distortion, coeffs)
        frames = list(ds.frames())
        assert list(ds.odometry()) == []
    assert len(frames) == 6
    for k, f in enumerate(frames):
        assert f.image.stamp_ns - f.cloud.stamp_ns == 13_000_000
        assert f.image.image[0, 0, 0] == k and f.image.labels is not None and f.image.labels[0, 0] == k
        assert f.cloud.points.shape == (2, 3) and f.cloud.intensity.tolist() == [1.0, 2.0]  # NaN point dropped
        np.testing.assert_allclose(f.T_camera_lidar, T_cl, atol=1e-9)
        assert f.T_world_lidar is None


def test_rosbag_adapter_topics_are_named_when_ambiguous(tmp_path):
    """Two camera-like Image topics: the adapter refuses to guess, and naming them works."""
    cam = CameraModel(width=32, height=24, K=np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]]))
    T_cl = _write_bag(tmp_path / "bag", cam, n=3, labels_topic="/front/mono")
    with pytest.raises(BagError, match="several image topics"):
        RosbagDataset(tmp_path / "bag")
    topics = BagTopics(image="/front/color", camera_info="/front/info", cloud="/os1/points", labels="/front/mono")
    with RosbagDataset(tmp_path / "bag", topics=topics, slop_s=0.02) as ds:
        assert (ds.topics.image, ds.topics.camera_info, ds.topics.cloud, ds.topics.labels) == (
            "/front/color",
            "/front/info",
            "/os1/points",
            "/front/mono",
        )
        frames = list(ds.frames())
    assert len(frames) == 3
    assert [int(f.image.labels[0, 0]) for f in frames] == [0, 1, 2]
    np.testing.assert_allclose(frames[0].T_camera_lidar, T_cl, atol=1e-9)


def test_mission_config_names_the_topics(tmp_path):
    """`--set bag.image=...` (the CLI's overrides, also YAML) reaches the adapter of every command."""
    cam = CameraModel(width=32, height=24, K=np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]]))
    _write_bag(tmp_path / "bag", cam, n=2, labels_topic="/front/mono")
    with pytest.raises(BagError, match="several image topics"):
        open_recording(tmp_path / "bag", load_config())
    config = load_config(overrides=["bag.image=/front/color", "bag.labels=/front/mono", "locate.sync_slop_s=0.02"])
    with open_recording(tmp_path / "bag", config) as ds:
        assert (ds.topics.image, ds.topics.labels, ds.topics.cloud) == ("/front/color", "/front/mono", "/os1/points")
        assert len(list(ds.frames())) == 2
    with pytest.raises(BagError, match="not in bag"):
        open_recording(
            tmp_path / "bag",
            load_config(overrides=["bag.image=/front/color", "bag.labels=/front/mono", "bag.cloud=/velodyne"]),
        )


def test_rosbag_adapter_explains_missing_pieces(tmp_path):
    cam = CameraModel(width=32, height=24, K=np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]]))
    _write_bag(tmp_path / "bag", cam, n=2, with_tf=False)
    with pytest.raises(BagError, match="not in bag"):
        RosbagDataset(tmp_path / "bag", topics=BagTopics(image="/nope"))
    with pytest.raises(BagError, match="has type"):
        RosbagDataset(tmp_path / "bag", topics=BagTopics(image="/os1/points"))
    with RosbagDataset(tmp_path / "bag") as ds, pytest.raises(BagError, match="tf_static"):
        list(ds.frames())
    with pytest.raises(BagError, match="does not exist"):
        RosbagDataset(tmp_path / "missing")


def test_load_ground_truth_validates(tmp_path):
    good = {
        "format": "explorer-sim-ground-truth",
        "version": 1,
        "world": "w",
        "seed": 1,
        "frame_id": "world",
        "classes": {"1": "iron"},
        "deposits": [
            {
                "id": 1,
                "mineral": "iron",
                "centroid": [0, 0, 1],
                "normal": [0, 1, 0],
                "rectangle": [[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]],
                "area_m2": 0.5,
                "max_pixels": 9,
            }
        ],
    }
    (tmp_path / "ground_truth.json").write_text(json.dumps(good))
    gt = load_ground_truth(tmp_path)
    assert gt.classes == {1: "iron"} and gt.by_id(1).rectangle.shape == (4, 3) and gt.by_id(1).extra["max_pixels"] == 9
    bad = dict(good, format="other")
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(GroundTruthError, match="format"):
        load_ground_truth(tmp_path / "bad.json")
    worse = dict(good, deposits=[dict(good["deposits"][0], rectangle=[[0, 0, 0]])])
    (tmp_path / "worse.json").write_text(json.dumps(worse))
    with pytest.raises(GroundTruthError, match="rectangle"):
        load_ground_truth(tmp_path / "worse.json")
