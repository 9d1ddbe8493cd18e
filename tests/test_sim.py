"""Acceptance tests of a short simulated recording: outputs, bag readability (rosbags and the
mcap package), camera/LiDAR agreement through the recorded calibration, deposit visibility,
ground-truth geometry, stream rates and unsynchronised clocks."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from scipy import ndimage
from sim_helpers import nearest_pixel_labels, raw_messages, short_config, topic_messages

from explorer.camera import CameraModel
from explorer.datasets import load_ground_truth
from explorer.datasets import ros_messages as rm
from explorer.datasets.rosbag import RosbagDataset, bag_summary
from explorer.sim.recorder import TOPICS
from explorer.sim.run import simulate
from explorer.sim.sensors import camera_model


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "run"
    config = short_config()
    result = simulate(config, out, progress=False)
    return out, config, result


def test_outputs_exist(recording):
    out, config, result = recording
    assert (out / "bag" / "metadata.yaml").exists()
    preview = cv2.imread(str(out / "preview.png"))
    assert preview is not None and preview.shape[0] > 100 and preview.std() > 5
    gt = json.loads((out / "ground_truth.json").read_text())
    assert gt["seed"] == config.seed and len(gt["deposits"]) == result.n_deposits >= 2
    assert set(gt["classes"].values()) <= {"iron", "magnesite"}


def test_mcap_package_reads_the_bag(recording):
    out, _, _ = recording
    files = list((out / "bag").glob("*.mcap"))
    assert len(files) == 1
    with files[0].open("rb") as f:
        reader = make_reader(f)
        counts: dict[str, int] = {}
        for _schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            assert len(message.data) > 0
    ours = {}
    for topic, _, _ in raw_messages(out / "bag"):
        ours[topic] = ours.get(topic, 0) + 1
    assert counts == ours
    assert set(TOPICS.values()) <= set(counts)


def test_rates_and_unsynchronised_clocks(recording):
    out, config, _ = recording
    rows = {r["topic"]: r for r in bag_summary(out / "bag")}
    assert rows["/odom"]["rate_hz"] == pytest.approx(config.odom_rate_hz, rel=0.02)
    assert rows["/camera/image_raw"]["rate_hz"] == pytest.approx(config.camera_rate_hz, rel=0.02)
    assert rows["/lidar/points"]["rate_hz"] == pytest.approx(config.lidar_rate_hz, rel=0.02)
    cam = np.array([rm.stamp_ns(m.header) for m in topic_messages(out / "bag", "/camera/image_raw")])
    lid = np.array([rm.stamp_ns(m.header) for m in topic_messages(out / "bag", "/lidar/points")])
    # One ground-truth label image per camera frame, with its image's stamp and size.
    label_msgs = topic_messages(out / "bag", "/ground_truth/labels")
    assert [rm.stamp_ns(m.header) for m in label_msgs] == cam.tolist()
    assert {(m.height, m.width, m.encoding) for m in label_msgs} == {
        (config.camera_height, config.camera_width, "mono16")
    }
    gaps = np.abs(cam[:, None] - lid[None, :]).min(axis=1)
    assert gaps.min() > 1_000_000  # no image shares a stamp with a scan: the clocks are not triggered together
    assert gaps.max() < 50_000_000


def test_camera_info_round_trip(recording):
    out, config, _ = recording
    ds = RosbagDataset(out / "bag")
    want = camera_model(config)
    assert ds.camera.distortion_model == config.camera_distortion_model
    np.testing.assert_allclose(ds.camera.K, want.K)
    np.testing.assert_allclose(ds.camera.distortion, want.distortion)
    ds.close()


def test_camera_lidar_agreement(recording):
    """>= 95 % of LiDAR returns on a deposit land on a pixel labelled with that deposit, using
    only what the bag records: CameraInfo, /tf_static and odometry (for the motion between the
    unsynchronised image and scan stamps)."""
    out, _, _ = recording
    lidar_labels = {
        rm.stamp_ns(m.header): rm.cloud_fields(m)["deposit_id"].astype(np.int64)
        for m in topic_messages(out / "bag", "/ground_truth/lidar_labels")
    }
    with RosbagDataset(out / "bag") as ds:
        odom = ds.pose_buffer()
        T_base_camera = ds.tf.lookup("base_link", "camera_optical")
        hit = total = 0
        n_frames = 0
        for frame in ds.frames():
            n_frames += 1
            assert frame.image.labels is not None and frame.T_world_lidar is not None
            labels = lidar_labels[frame.cloud.stamp_ns]
            assert labels.size == frame.cloud.points.shape[0]
            P = np.c_[frame.cloud.points.astype(np.float64), np.ones(labels.size)]
            T_camera_world = np.linalg.inv(odom.at(frame.image.stamp_ns) @ T_base_camera)
            pc = (T_camera_world @ frame.T_world_lidar @ P.T).T[:, :3]
            uv, front = frame.image.camera.project(pc)
            got, inside = nearest_pixel_labels(frame.image.labels, np.where(front[:, None], uv, -10.0))
            on = (labels > 0) & front & inside
            total += int(on.sum())
            hit += int((got[on] == labels[on]).sum())
            # Misses are rim effects only: each lies within 1.5 px of its deposit's region.
            for i in np.flatnonzero(on & (got != labels)):
                region = frame.image.labels == labels[i]
                assert region.any()
                far = ndimage.distance_transform_edt(~region)[int(round(uv[i, 1])), int(round(uv[i, 0]))]
                assert far <= 1.5, f"return of deposit {labels[i]} lands {far:.1f} px from it"
        assert n_frames >= 20
    assert total > 1000
    print(f"camera/LiDAR agreement {hit / total:.3f} over {total} deposit returns")
    assert hit / total >= 0.95, f"agreement {hit / total:.3f} over {total} deposit returns"


def test_static_extrinsic_alone_matches_closely(recording):
    """Without motion compensation the agreement drops only by the robot's motion over the
    stamp offset (<= 50 ms): a 2-degree extrinsic error, or projecting without the lens
    distortion the image was rendered through, drops it far more."""
    out, _, _ = recording
    lidar_labels = {
        rm.stamp_ns(m.header): rm.cloud_fields(m)["deposit_id"].astype(np.int64)
        for m in topic_messages(out / "bag", "/ground_truth/lidar_labels")
    }
    hit = total = wrong_hit = pinhole_hit = 0
    with RosbagDataset(out / "bag") as ds:
        # The same intrinsics with the lens distortion ignored: the image was rendered through
        # the distortion, so projecting without it must miss the deposits' pixels.
        pinhole = CameraModel(width=ds.camera.width, height=ds.camera.height, K=ds.camera.K, distortion_model="none")
        assert ds.camera.distortion_model != "none"
        for frame in ds.frames():
            labels = lidar_labels[frame.cloud.stamp_ns]
            for T, cam, case in (
                (frame.T_camera_lidar, frame.image.camera, "good"),
                (_perturbed(frame.T_camera_lidar), frame.image.camera, "extrinsic"),
                (frame.T_camera_lidar, pinhole, "distortion"),
            ):
                pc = frame.cloud.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
                uv, front = cam.project(pc)
                got, inside = nearest_pixel_labels(frame.image.labels, np.where(front[:, None], uv, -10.0))
                on = (labels > 0) & front & inside
                agree = int((got[on] == labels[on]).sum())
                if case == "good":
                    total += int(on.sum())
                    hit += agree
                elif case == "extrinsic":
                    wrong_hit += agree
                else:
                    pinhole_hit += agree
    assert hit / total >= 0.9
    assert wrong_hit < 0.8 * hit  # a 2-degree extrinsic error is caught
    print(
        f"agreement {hit / total:.3f}, 2-degree extrinsic {wrong_hit / total:.3f}, no distortion {pinhole_hit / total:.3f}"
    )
    assert pinhole_hit < 0.8 * hit, f"ignoring the distortion kept {pinhole_hit} of {hit} agreeing returns"


def _perturbed(T: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    out = T.copy()
    out[:3, :3] = Rotation.from_euler("y", 2.0, degrees=True).as_matrix() @ T[:3, :3]
    return out


def test_every_deposit_seen_by_a_camera_frame(recording):
    out, _, _ = recording
    gt = load_ground_truth(out)
    seen: set[int] = set()
    for msg in topic_messages(out / "bag", "/ground_truth/labels"):
        seen |= set(np.unique(rm.label_image(msg)).tolist())
    ids = {d.id for d in gt.deposits}
    assert ids == set(gt.classes)
    assert ids <= seen, f"deposits never in view: {sorted(ids - seen)}"
    assert seen - {0} <= ids


def test_ground_truth_geometry(recording):
    out, _, _ = recording
    gt = load_ground_truth(out)
    route = np.asarray(gt.raw["route"]["polyline"])
    for d in gt.deposits:
        assert np.linalg.norm(d.normal) == pytest.approx(1.0, abs=1e-9)
        # The normal points into the drift: towards the nearest route point.
        near = route[np.argmin(np.linalg.norm(route[:, :2] - d.centroid[:2], axis=1))]
        to_route = near - d.centroid
        to_route[2] = 0
        assert d.normal @ to_route > 0
        # Rectangle: planar, perpendicular to the normal, contains the surface's area.
        rel = d.rectangle - d.centroid
        assert np.abs(rel @ d.normal).max() < 0.3
        e1, e2 = d.rectangle[1] - d.rectangle[0], d.rectangle[2] - d.rectangle[1]
        assert abs(e1 @ e2) < 1e-6 * np.linalg.norm(e1) * np.linalg.norm(e2) + 1e-9
        rect_area = np.linalg.norm(e1) * np.linalg.norm(e2)
        assert rect_area == pytest.approx(d.extra["rectangle_area_m2"], rel=1e-6)
        assert rect_area >= 0.8 * d.area_m2
        long_side, short_side = d.extra["rectangle_size_m"]
        if d.mineral == "iron":
            assert 1.0 <= long_side <= 6.6 and short_side <= 1.5
        else:
            assert 0.15 <= long_side <= 3.2


def test_ground_truth_surface_cells(recording, tmp_path):
    out, _, _ = recording
    gt = load_ground_truth(out)
    for d in gt.deposits:
        cells = d.extra["surface_cells"]
        xyz, normal, area = (np.asarray(cells[k]) for k in ("xyz", "normal", "area"))
        assert xyz.shape == normal.shape and area.shape == (xyz.shape[0],) and area.min() > 0
        assert area.sum() == pytest.approx(d.area_m2, rel=1e-3)
        assert np.allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-4)
        # every cell faces into the drift with the deposit, and they average to about its normal
        # (not exactly: each cell's normal is made unit, so a cell whose faces disagree on the
        # rough wall weighs more than its share; up to 3.8 degrees measured here)
        assert (normal @ d.normal).min() > 0
        mean = (area[:, None] * normal).sum(axis=0)
        assert np.degrees(np.arccos(min(1.0, mean @ d.normal / np.linalg.norm(mean)))) < 6.0
        # the cells lie on the deposit: within its rectangle's extent of its centroid
        assert (
            np.linalg.norm(xyz - d.centroid, axis=1).max()
            <= 0.5 * np.linalg.norm(d.rectangle[2] - d.rectangle[0]) + 0.3
        )
    # A recording made before the cells gets the same ones from its own config, nothing rendered.
    from explorer.sim.run import add_surface_cells

    old = json.loads((out / "ground_truth.json").read_text())
    for d in old["deposits"]:
        del d["surface_cells"]
    (tmp_path / "ground_truth.json").write_text(json.dumps(old))
    (tmp_path / "sim_config.yaml").write_text((out / "sim_config.yaml").read_text())
    assert add_surface_cells(tmp_path) is True
    assert json.loads((tmp_path / "ground_truth.json").read_text()) == json.loads(
        (out / "ground_truth.json").read_text()
    )
    assert add_surface_cells(tmp_path) is False


def test_cli_sim_and_bag_info(tmp_path):
    from typer.testing import CliRunner

    from explorer.cli import app

    runner = CliRunner()
    out = tmp_path / "cli"
    args = [
        "sim",
        "--world",
        "procedural",
        "--seed",
        "3",
        "--duration",
        "0.3",
        "--out",
        str(out),
        "--set",
        "camera_width=64",
        "--set",
        "camera_height=48",
        "--set",
        "lidar_columns=128",
        "--set",
        "lidar_beams=8",
        "--set",
        "total_length_m=30",
        "--set",
        "n_junctions=1",
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert (out / "bag").is_dir() and (out / "ground_truth.json").exists() and (out / "preview.png").exists()
    # The progress bar (tqdm, on stderr) counted every rendered image and scan.
    streams = json.loads((out / "ground_truth.json").read_text())["streams"]
    n_frames = streams["camera"] + streams["lidar"]
    assert "simulate: 100%" in result.output and f"{n_frames}/{n_frames}" in result.output, result.output
    info = runner.invoke(app, ["bag-info", str(out)])
    assert info.exit_code == 0, info.output
    table, streams_used = info.output.split("\n\n", 1)  # the topic table, then what a run uses
    rows = {line.split()[0]: line.split() for line in table.splitlines()[1:] if line.strip()}
    assert (
        "format: simulator output, rosbag2 (MCAP)" in streams_used and "posed by odometry topic /odom" in streams_used
    )
    assert set(rows) == set(TOPICS.values())
    for topic, stream, rate in (
        ("/camera/image_raw", "camera", 10.0),
        ("/lidar/points", "lidar", 10.0),
        ("/odom", "odom", 50.0),
        ("/ground_truth/labels", "camera", 10.0),
    ):
        assert int(rows[topic][2]) == streams[stream], rows[topic]
        assert float(rows[topic][3]) == pytest.approx(rate, rel=0.02), rows[topic]
    assert rows["/tf_static"][1:] == ["tf2_msgs/msg/TFMessage", "1", "0.00"]
    again = runner.invoke(app, args)
    assert again.exit_code == 2 and "exists" in "".join(again.output.split())  # a usage error, the bag untouched
    bad = runner.invoke(app, [*args[:-2], "--out", str(tmp_path / "bad"), "--set", "n_junctions=3"])
    assert bad.exit_code != 0 and "too short" in str(bad.exception)
