"""KITTI object layout adapter: training/{image_2, velodyne, calib}/NNNNNN.

Images are rectified (no distortion). The camera model is K = P2[:, :3]; the rectified
camera-2 frame is reached from the Velodyne by T_camera_lidar = [I | K^-1 P2[:, 3]] @ R0_rect @
Tr_velo_to_cam, so that K @ (T_camera_lidar @ X)[:3] equals KITTI's P2 @ R0_rect @ Tr @ X.
The object layout has no timestamps: stamps are index * 100 ms (the Velodyne's 10 Hz), and
no pose is known.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from explorer.camera import CameraModel
from explorer.frames import CameraImage, LidarCloud, SensorFrame


class KittiError(ValueError):
    """Missing or malformed KITTI files."""


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """calib/NNNNNN.txt -> {key: flat float64 array}."""
    out = {}
    for line in Path(path).read_text().splitlines():
        if ":" not in line:
            continue
        key, values = line.split(":", 1)
        out[key.strip()] = np.array([float(v) for v in values.split()], dtype=np.float64)
    for key in ("P2", "R0_rect", "Tr_velo_to_cam"):
        if key not in out:
            raise KittiError(f"{path}: no {key}")
    return out


def calibration(calib: dict[str, np.ndarray], width: int, height: int) -> tuple[CameraModel, np.ndarray]:
    """(camera model of image_2, T_camera_lidar (4, 4)) from a parsed calib file."""
    P2 = calib["P2"].reshape(3, 4)
    K = P2[:, :3].copy()
    T_cam2_rect = np.eye(4)
    T_cam2_rect[:3, 3] = np.linalg.solve(K, P2[:, 3])
    R0 = np.eye(4)
    R0[:3, :3] = calib["R0_rect"].reshape(3, 3)
    Tr = np.eye(4)
    Tr[:3, :] = calib["Tr_velo_to_cam"].reshape(3, 4)
    return CameraModel(width=width, height=height, K=K, distortion_model="none"), T_cam2_rect @ R0 @ Tr


class KittiObjectDataset:
    """Frames of a KITTI object split folder (the one holding image_2/, velodyne/, calib/)."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        for sub in ("image_2", "velodyne", "calib"):
            if not (self.root / sub).is_dir():
                raise KittiError(f"{self.root}: no {sub}/ folder (expected the KITTI object layout)")
        self.ids = sorted(p.stem for p in (self.root / "velodyne").glob("*.bin"))
        if not self.ids:
            raise KittiError(f"{self.root}/velodyne holds no .bin scans")

    def __len__(self) -> int:
        return len(self.ids)

    def frame(self, frame_id: str) -> SensorFrame:
        img_path = self.root / "image_2" / f"{frame_id}.png"
        bgr = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise KittiError(f"cannot read {img_path}")
        scan = np.fromfile(self.root / "velodyne" / f"{frame_id}.bin", dtype=np.float32)
        if scan.size % 4:
            raise KittiError(f"{frame_id}.bin: size {scan.size} is not a multiple of 4 floats")
        scan = scan.reshape(-1, 4)
        cam, T_cl = calibration(read_calib(self.root / "calib" / f"{frame_id}.txt"), bgr.shape[1], bgr.shape[0])
        stamp = int(frame_id) * 100_000_000 if frame_id.isdigit() else 0
        image = CameraImage(
            stamp_ns=stamp, image=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), camera=cam, frame_id="camera_2_rect"
        )
        cloud = LidarCloud(
            stamp_ns=stamp,
            points=np.ascontiguousarray(scan[:, :3]),
            frame_id="velodyne",
            intensity=np.ascontiguousarray(scan[:, 3]),
        )
        return SensorFrame(image=image, cloud=cloud, T_camera_lidar=T_cl, T_world_lidar=None)

    def __iter__(self) -> Iterator[SensorFrame]:
        for frame_id in self.ids:
            yield self.frame(frame_id)
