"""PJLab SensorsCalibration layout (lidar2camera): calib.pcd + calib.png + JSON intrinsics
(`*-intrinsic.json`: cam_K, cam_dist = k1 k2 p1 p2 k3, image size) and the LiDAR-to-camera
extrinsic (`*-extrinsic.json`: 4x4 sensor_calib, lidar points -> camera frame). The image is
the raw, distorted one; the model is plumb_bob. One frame, stamp 0, no pose."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from explorer.camera import CameraModel
from explorer.frames import CameraImage, LidarCloud, SensorFrame


class PjlabError(ValueError):
    """Missing or malformed PJLab calibration files."""


def _param(path: Path) -> dict:
    doc = json.loads(path.read_text())
    if len(doc) != 1:
        raise PjlabError(f"{path}: expected one top-level sensor entry, got {list(doc)}")
    return next(iter(doc.values()))["param"]


def read_pcd(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """PCD (ascii / binary / binary_compressed, via Open3D) -> points (N, 3) float32, intensity (N,) or None."""
    import open3d as o3d

    pc = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pc.point or len(pc.point["positions"]) == 0:
        raise PjlabError(f"{path}: no points")
    pts = pc.point["positions"].numpy().astype(np.float32)
    inten = pc.point["intensity"].numpy().reshape(-1).astype(np.float32) if "intensity" in pc.point else None
    keep = np.isfinite(pts).all(axis=1)
    return pts[keep], None if inten is None else inten[keep]


def load_pjlab(folder: Path | str) -> SensorFrame:
    folder = Path(folder)
    intr = sorted(folder.glob("*-intrinsic.json"))
    extr = sorted(folder.glob("*-extrinsic.json"))
    if len(intr) != 1 or len(extr) != 1:
        raise PjlabError(
            f"{folder}: need one *-intrinsic.json and one *-extrinsic.json, found {len(intr)} and {len(extr)}"
        )
    pi, pe = _param(intr[0]), _param(extr[0])
    K = np.asarray(pi["cam_K"]["data"], dtype=np.float64).reshape(3, 3)
    dist = np.asarray(pi["cam_dist"]["data"], dtype=np.float64).ravel()
    T = np.asarray(pe["sensor_calib"]["data"], dtype=np.float64).reshape(4, 4)
    images = sorted(folder.glob("*.png")) + sorted(folder.glob("*.jpg"))
    pcds = sorted(folder.glob("*.pcd"))
    if not images or not pcds:
        raise PjlabError(f"{folder}: needs an image (.png/.jpg) and a .pcd")
    bgr = cv2.imread(str(images[0]), cv2.IMREAD_COLOR)
    if bgr is None:
        raise PjlabError(f"cannot read {images[0]}")
    w, h = int(pi.get("img_dist_w", bgr.shape[1])), int(pi.get("img_dist_h", bgr.shape[0]))
    if (w, h) != (bgr.shape[1], bgr.shape[0]):
        raise PjlabError(f"intrinsics are for {w}x{h}, image is {bgr.shape[1]}x{bgr.shape[0]}")
    cam = CameraModel(width=w, height=h, K=K, distortion_model="plumb_bob", distortion=dist)
    pts, inten = read_pcd(pcds[0])
    return SensorFrame(
        image=CameraImage(
            stamp_ns=0,
            image=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
            camera=cam,
            frame_id=pe.get("target_sensor_name", "camera"),
        ),
        cloud=LidarCloud(stamp_ns=0, points=pts, frame_id="lidar", intensity=inten),
        T_camera_lidar=T,
        T_world_lidar=None,
    )
