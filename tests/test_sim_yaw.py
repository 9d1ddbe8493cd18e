"""`world_yaw_deg` turns the whole simulated world about the vertical through the origin: the
ground truth at yaw theta is the yaw-0 ground truth turned by theta, the odometry and true
poses are turned, and the sensor-frame streams (scans, images, labels) are unchanged."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sim_helpers import raw_messages, short_config, topic_messages

from explorer.sim.run import rotate_ground_truth, simulate, world_rotation

YAW = 45.0


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    root = tmp_path_factory.mktemp("yaw")
    out = {}
    for yaw in (0.0, YAW):
        # odom_drift on: the drift must turn with the world as well
        simulate(short_config(duration_s=2.5, world_yaw_deg=yaw, odom_drift=True), root / f"yaw{yaw:g}", progress=False)
        out[yaw] = root / f"yaw{yaw:g}"
    return out


def _Rz(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def test_world_rotation_known_answer():
    assert np.array_equal(world_rotation(0.0), np.eye(4))
    T = world_rotation(90.0)
    assert np.allclose(T[:3, :3] @ [1.0, 2.0, 3.0], [-2.0, 1.0, 3.0], atol=1e-12)
    assert np.allclose(T[:3, :3], _Rz(90.0), atol=1e-12) and np.allclose(T[:3, 3], 0.0)


@settings(max_examples=30, deadline=None)
@given(yaw=st.floats(-360.0, 360.0), a=st.floats(-360.0, 360.0))
def test_rotating_ground_truth_composes_and_keeps_geometry(yaw, a):
    rng = np.random.default_rng(7)
    c = rng.normal(size=3) * 10
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    rect = (c + rng.normal(size=(4, 3))).tolist()
    gt = {
        "deposits": [
            {
                "centroid": c.tolist(),
                "normal": n.tolist(),
                "rectangle": rect,
                "shape": {"center": c.tolist(), "normal": n.tolist(), "t1": [1.0, 0.0, 0.0], "t2": [0.0, 0.0, 1.0]},
            }
        ],
        "route": {"polyline": [[0.0, 0.0, 0.0], [1.0, 2.0, 0.5]]},
    }
    once = rotate_ground_truth(rotate_ground_truth(gt, world_rotation(a)), world_rotation(yaw))
    both = rotate_ground_truth(gt, world_rotation(a + yaw))
    d1, d2 = once["deposits"][0], both["deposits"][0]
    for key in ("centroid", "normal", "rectangle"):
        assert np.allclose(d1[key], d2[key], atol=1e-9)
    # distances and angles are kept; heights are untouched
    r = np.asarray(d1["rectangle"])
    assert np.allclose(np.linalg.norm(r - r[0], axis=1), np.linalg.norm(np.asarray(rect) - rect[0], axis=1), atol=1e-9)
    assert np.allclose(r[:, 2], np.asarray(rect)[:, 2], atol=1e-12)
    assert np.isclose(np.linalg.norm(d1["normal"]), 1.0)
    assert gt["deposits"][0]["centroid"] == c.tolist()  # the input is not modified


def test_ground_truth_is_the_unturned_one_turned(recordings):
    g0 = json.loads((recordings[0.0] / "ground_truth.json").read_text())
    g1 = json.loads((recordings[YAW] / "ground_truth.json").read_text())
    assert "world_yaw_deg" not in g0 and g1["world_yaw_deg"] == YAW
    assert len(g0["deposits"]) == len(g1["deposits"]) >= 2
    R = _Rz(YAW)
    for d0, d1 in zip(g0["deposits"], g1["deposits"], strict=True):
        assert d0["id"] == d1["id"] and d0["mineral"] == d1["mineral"]
        assert np.allclose(R @ np.asarray(d0["centroid"]), d1["centroid"], atol=1e-9)
        assert np.allclose(R @ np.asarray(d0["normal"]), d1["normal"], atol=1e-9)
        assert np.allclose(np.asarray(d0["rectangle"]) @ R.T, d1["rectangle"], atol=1e-9)
        for key in ("t1", "t2", "normal"):
            assert np.allclose(R @ np.asarray(d0["shape"][key]), d1["shape"][key], atol=1e-9)
        c0, c1 = d0["surface_cells"], d1["surface_cells"]
        assert np.allclose(np.asarray(c0["xyz"]) @ R.T, c1["xyz"], atol=2e-4)  # rounded to 0.1 mm
        assert np.allclose(np.asarray(c0["normal"]) @ R.T, c1["normal"], atol=2e-5)
        assert c0["area"] == c1["area"]
        # scalars, visibility and the recording's own counts are the same
        for key in (
            "rectangle_size_m",
            "rectangle_area_m2",
            "area_m2",
            "plane_rms_m",
            "camera_frames_seen",
            "max_pixels",
            "lidar_points",
        ):
            assert d0[key] == d1[key], key
    assert np.allclose(np.asarray(g0["route"]["polyline"]) @ R.T, g1["route"]["polyline"], atol=2e-3)
    assert g0["mounts"] == g1["mounts"] and g0["camera"] == g1["camera"] and g0["streams"] == g1["streams"]


def test_sensor_streams_unchanged_and_poses_turned(recordings):
    m0 = raw_messages(recordings[0.0] / "bag")
    m1 = raw_messages(recordings[YAW] / "bag")
    same = (
        "/lidar/points",
        "/ground_truth/lidar_labels",
        "/camera/image_raw",
        "/ground_truth/labels",
        "/camera/camera_info",
        "/tf_static",
    )
    for topic in same:
        a = [(t, raw) for tp, t, raw in m0 if tp == topic]
        b = [(t, raw) for tp, t, raw in m1 if tp == topic]
        assert a and a == b, topic  # the LiDAR returns in the sensor frame: bit for bit
    R = _Rz(YAW)
    for topic in ("/odom", "/ground_truth/odom"):
        o0 = topic_messages(recordings[0.0] / "bag", topic)
        o1 = topic_messages(recordings[YAW] / "bag", topic)
        assert len(o0) == len(o1) > 10
        for a, b in zip(o0, o1, strict=True):
            p0 = np.array([a.pose.pose.position.x, a.pose.pose.position.y, a.pose.pose.position.z])
            p1 = np.array([b.pose.pose.position.x, b.pose.pose.position.y, b.pose.pose.position.z])
            assert np.allclose(R @ p0, p1, atol=1e-9)
            from scipy.spatial.transform import Rotation

            q0 = a.pose.pose.orientation
            q1 = b.pose.pose.orientation
            R0 = Rotation.from_quat([q0.x, q0.y, q0.z, q0.w]).as_matrix()
            R1 = Rotation.from_quat([q1.x, q1.y, q1.z, q1.w]).as_matrix()
            assert np.allclose(R @ R0, R1, atol=1e-9)
            # body-frame twist does not turn
            assert np.isclose(a.twist.twist.linear.x, b.twist.twist.linear.x, atol=1e-9)


def test_pipeline_polygons_turn_with_the_world(recordings, tmp_path):
    """Track and Model on the turned recording give the unturned polygons turned: nothing of
    the pipeline depends on the world's orientation beyond its world-aligned voxel grids."""
    import json as _json

    from explorer.config import load_config
    from explorer.run import run_offline

    cfg = load_config(None, ["model.ransac_backend=numpy"])
    polys = {}
    for yaw, rec in recordings.items():
        run_offline(rec, tmp_path / f"run{yaw:g}", cfg, progress=False)
        polys[yaw] = _json.loads((tmp_path / f"run{yaw:g}" / "handover.json").read_text())["polygons"]
    assert len(polys[0.0]) == len(polys[YAW]) >= 1
    R = _Rz(YAW)
    for p0 in polys[0.0]:
        c = R @ np.asarray(p0["centroid"])
        p1 = min(
            (p for p in polys[YAW] if p["mineral"] == p0["mineral"]),
            key=lambda p: np.linalg.norm(np.asarray(p["centroid"]) - c),
        )
        err = {
            "centroid_m": float(np.linalg.norm(np.asarray(p1["centroid"]) - c)),
            "normal_deg": float(
                np.degrees(np.arccos(np.clip(np.asarray(p1["normal"]) @ (R @ np.asarray(p0["normal"])), -1, 1)))
            ),
            "area": p1["area_m2"] / p0["area_m2"],
        }
        # measured on this 2.5 s mine: 9.5 mm, 0.17 degrees, area ratio 0.9999 (one iron vein)
        assert err["centroid_m"] < 0.05 and err["normal_deg"] < 2.0 and 0.9 < err["area"] < 1.1, err
