"""KITTI and PJLab real frames through their adapters (skip without ../shared/data)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"
pytestmark = pytest.mark.needs_shared


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not present (needs ../shared/data)")
    return path


def test_kitti_projection_matches_the_kitti_formula():
    from explorer.datasets.kitti import KittiObjectDataset, read_calib

    root = _need(DATA / "kitti" / "training")
    ds = KittiObjectDataset(root)
    assert len(ds) == 3
    for frame_id, frame in zip(ds.ids, ds, strict=True):
        calib = read_calib(root / "calib" / f"{frame_id}.txt")
        P2 = calib["P2"].reshape(3, 4)
        R0 = np.eye(4)
        R0[:3, :3] = calib["R0_rect"].reshape(3, 3)
        Tr = np.eye(4)
        Tr[:3, :] = calib["Tr_velo_to_cam"].reshape(3, 4)
        X = np.c_[frame.cloud.points.astype(np.float64), np.ones(len(frame.cloud.points))]
        ref = (P2 @ R0 @ Tr @ X.T).T
        front = ref[:, 2] > 0.5
        ref_uv = ref[front, :2] / ref[front, 2:3]
        pc = (frame.T_camera_lidar @ X.T).T[:, :3]
        uv, ok = frame.image.camera.project(pc[front])
        assert ok.all()
        np.testing.assert_allclose(uv, ref_uv, atol=1e-6)
        inside = (
            (uv[:, 0] >= 0)
            & (uv[:, 0] < frame.image.camera.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < frame.image.camera.height)
        )
        assert inside.sum() > 10000
        assert frame.image.image.shape == (frame.image.camera.height, frame.image.camera.width, 3)


def test_pjlab_frame_loads_with_distortion():
    from explorer.datasets.pjlab import load_pjlab

    folder = _need(DATA / "pjlab_lidar2camera" / "auto_calib")
    frame = load_pjlab(folder)
    assert frame.cloud.points.shape[0] > 80000 and frame.cloud.intensity is not None
    cam = frame.image.camera
    assert (cam.width, cam.height) == (1920, 1200) and cam.distortion_model == "plumb_bob"
    pc = frame.cloud.points.astype(np.float64) @ frame.T_camera_lidar[:3, :3].T + frame.T_camera_lidar[:3, 3]
    front = pc[:, 2] > 1.0
    uv, _ = cam.project(pc[front])
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    assert inside.sum() > 5000
    # Same result as OpenCV with the file's coefficients, and the distortion matters (pixels move).
    # (The file's rotation is not exactly orthonormal, so OpenCV gets camera-frame points.)
    ref, _ = cv2.projectPoints(pc[front], np.zeros(3), np.zeros(3), cam.K, cam.distortion)
    np.testing.assert_allclose(uv[inside], ref.reshape(-1, 2)[inside], atol=1e-6)
    pin = pc[front][inside]
    shift = np.linalg.norm(uv[inside] - (pin[:, :2] / pin[:, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy]), axis=1)
    assert shift.max() > 10.0
