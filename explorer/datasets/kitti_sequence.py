"""KITTI sequences as recordings: the odometry benchmark's layout and the raw drives, and the
object layout's frames, each yielding `SensorFrame`s in order with the pose the data holds.

Odometry layout (`sequences/NN/`): `velodyne/NNNNNN.bin` (float32 x y z reflectance),
`image_2/NNNNNN.png` (rectified left colour camera), `calib.txt` (P2, Tr = velodyne -> rectified
camera 0), optional `times.txt` (seconds) and ground-truth poses `poses/NN.txt` two levels up (or
`poses.txt` beside): one 3x4 row-major T_cam0(0)_cam0(i) per frame. The world frame is the first
scan's Velodyne frame (z up): T_world_lidar(i) = Tr^-1 @ P_i @ Tr.

Raw layout (`YYYY_MM_DD/YYYY_MM_DD_drive_NNNN_sync/`): `velodyne_points/data/*.bin`,
`image_02/data/*.png`, `*/timestamps.txt`, optional `oxts/data/*.txt` (GPS/IMU), and the date
folder's `calib_cam_to_cam.txt` (P_rect_02, R_rect_00), `calib_velo_to_cam.txt` (R, T) and
`calib_imu_to_velo.txt` (R, T, needed for oxts poses). The oxts poses follow the raw devkit's
Mercator projection (scale from the first latitude); the world frame is east-north-up at the
first fix: T_world_lidar(i) = T_world_imu(i) @ T_imu_velo.

Object layout (`training/`): `KittiObjectDataset`'s independent frames, no pose.

A damaged frame (a scan whose size is not whole points, an image that does not decode, a
missing file) ends the reading there: the frames before it are yielded, `damage` says where.
"""

from __future__ import annotations

from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np

from explorer.datasets.detect import kitti_raw_calib_dir
from explorer.datasets.kitti import KittiError, KittiObjectDataset, calibration
from explorer.frames import CameraImage, LidarCloud, SensorFrame

KITTI_SCAN_PERIOD_NS = 100_000_000  # the Velodyne's 10 Hz, the stamps of frames without times


def read_kv_file(path: Path) -> dict[str, np.ndarray]:
    """`key: v v v` lines (KITTI calibration files) -> {key: float64 array}; non-numeric values skipped."""
    out = {}
    for line in Path(path).read_text().splitlines():
        if ":" not in line:
            continue
        key, values = line.split(":", 1)
        try:
            out[key.strip()] = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError:
            continue  # calib_time: 15-Mar-2012 11:37:16
    return out


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, np.float64).reshape(3)
    return T


def read_scan(path: Path) -> np.ndarray:
    """velodyne .bin -> (N, 4) float32 x y z reflectance; KittiError when not whole points."""
    raw = np.fromfile(path, dtype=np.uint8)
    if raw.size == 0 or raw.size % 16:
        raise KittiError(f"{path.name}: {raw.size} bytes is not a whole number of 16-byte points")
    scan = raw.view(np.float32).reshape(-1, 4)
    if not np.isfinite(scan[:, :3]).all():
        raise KittiError(f"{path.name}: non-finite coordinates")
    return scan


def read_image(path: Path) -> np.ndarray:
    """PNG -> (H, W, 3) uint8 RGB; KittiError when it does not decode."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
    if bgr is None:
        raise KittiError(f"cannot read {path.name}" + ("" if path.is_file() else " (missing)"))
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_poses(path: Path) -> np.ndarray:
    """KITTI odometry poses file -> (N, 4, 4) float64."""
    rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if rows.shape[1] != 12:
        raise KittiError(f"{path}: {rows.shape[1]} values a line, expected 12 (a 3x4 pose)")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


def parse_raw_stamp(text: str) -> int:
    """`2011-09-26 13:02:25.964389445` -> ns since the epoch (UTC), nanoseconds kept."""
    day, _, frac = text.strip().partition(".")
    whole = datetime.strptime(day, "%Y-%m-%d %H:%M:%S")
    seconds = int((whole - datetime(1970, 1, 1)).total_seconds())
    return seconds * 1_000_000_000 + int((frac + "000000000")[:9])


def oxts_poses(rows: np.ndarray) -> np.ndarray:
    """(N, >=6) oxts rows (lat, lon, alt, roll, pitch, yaw, ...) -> (N, 4, 4) T_world_imu, world
    = east-north-up at the first fix (the raw devkit's Mercator projection)."""
    earth_radius = 6378137.0
    lat, lon, alt = rows[:, 0], rows[:, 1], rows[:, 2]
    scale = np.cos(np.deg2rad(lat[0]))
    tx = scale * np.deg2rad(lon) * earth_radius
    ty = scale * earth_radius * np.log(np.tan(np.deg2rad(90.0 + lat) / 2.0))
    t = np.stack([tx, ty, alt], axis=1)
    t -= t[0]
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, (roll, pitch, yaw) in enumerate(rows[:, 3:6]):
        cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        out[i, :3, :3] = Rz @ Ry @ Rx
    out[:, :3, 3] = t
    return out


class _Sequence:
    """What the KITTI readers share: frames by index from (scan, image) paths, one calibration."""

    kind = ""
    sync_stats = None

    def __init__(self) -> None:
        self.damage: str | None = None
        self.frames_read = 0
        self.scans: list[Path] = []
        self.images: list[Path] = []
        self.stamps_ns: np.ndarray = np.zeros(0, np.int64)
        self.T_world_lidar: np.ndarray | None = None  # (N, 4, 4) when the data holds poses
        self.pose_source: str | None = None
        self.no_pose_reason = ""
        self.pose_fix = ""  # how to give the frames poses in the data itself
        self.found: list[str] = []
        self._calib: tuple | None = None  # (T_camera_lidar (4, 4), dict the CameraModel is made from)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        pass

    def __iter__(self) -> Iterator[SensorFrame]:
        return self.frames()

    def describe(self) -> list[str]:
        return list(self.found)

    def check(self) -> int:
        """Cheap look over every frame without decoding it (for `explorer bag-info`): each scan a
        whole number of points, each image present. Returns the frames before the first that
        fails (all of them when none does) and sets `damage` for it."""
        for i, (scan, image) in enumerate(zip(self.scans, self.images, strict=True)):
            size = scan.stat().st_size if scan.is_file() else 0
            if size == 0 or size % 16 or not image.is_file():
                what = f"{size} bytes is not whole 16-byte points" if size % 16 or not size else f"no {image.name}"
                self.damage = f"{self.kind} frame {i} ({scan.stem}) is damaged: {what}"
                return i
        return len(self.scans)

    def _calibration(self, width: int, height: int):
        raise NotImplementedError

    @property
    def has_odometry(self) -> bool:
        """The frames carry poses of their own (poses/NN.txt, oxts), as a bag's odometry topic."""
        return self.pose_source is not None

    def frames(self, unpaired: bool = False) -> Iterator[SensorFrame]:
        """The frames in order; stops at the first damaged one (`damage` says which). Every scan
        has its image here, so `unpaired` (RosbagDataset's: scans without an image too) changes
        nothing."""
        for i, scan_path in enumerate(self.scans):
            try:
                scan = read_scan(scan_path)
                rgb = read_image(self.images[i])
                camera, T_cl = self._calibration(rgb.shape[1], rgb.shape[0])
            except (KittiError, OSError, ValueError) as exc:
                self.damage = f"{self.kind} frame {i} ({scan_path.stem}) is damaged: {exc}"
                return
            stamp = int(self.stamps_ns[i])
            pose = None if self.T_world_lidar is None or i >= len(self.T_world_lidar) else self.T_world_lidar[i]
            self.frames_read = i + 1
            yield SensorFrame(
                image=CameraImage(stamp_ns=stamp, image=rgb, camera=camera, frame_id="camera_2_rect"),
                cloud=LidarCloud(
                    stamp_ns=stamp,
                    points=np.ascontiguousarray(scan[:, :3]),
                    frame_id="velodyne",
                    intensity=np.ascontiguousarray(scan[:, 3]),
                ),
                T_camera_lidar=T_cl,
                T_world_lidar=pose,
            )

    def _stamps(self, times: Path | None, parse) -> None:
        n = len(self.scans)
        self.stamps_ns = np.arange(n, dtype=np.int64) * KITTI_SCAN_PERIOD_NS
        if times is not None and times.is_file():
            lines = [line for line in times.read_text().splitlines() if line.strip()]
            if len(lines) >= n:
                self.stamps_ns = np.array([parse(line) for line in lines[:n]], dtype=np.int64)
                self.found.append(f"stamps: {times.name} ({len(lines)} lines)")
                return
            self.found.append(f"stamps: {times.name} has {len(lines)} lines for {n} scans, ignored")
        self.found.append(f"stamps: none, frame index x {KITTI_SCAN_PERIOD_NS // 1_000_000} ms")


class KittiOdometrySequence(_Sequence):
    """A KITTI odometry benchmark sequence folder (velodyne/, image_2/, calib.txt)."""

    kind = "KITTI odometry sequence"

    def __init__(self, root: Path | str):
        super().__init__()
        self.root = Path(root)
        self.scans = sorted((self.root / "velodyne").glob("*.bin"))
        if not self.scans:
            raise KittiError(f"{self.root}/velodyne holds no .bin scans")
        self.images = [self.root / "image_2" / f"{p.stem}.png" for p in self.scans]
        calib = read_kv_file(self.root / "calib.txt")
        for key in ("P2", "Tr"):
            if key not in calib:
                raise KittiError(f"{self.root / 'calib.txt'}: no {key}")
        self._kitti_calib = {"P2": calib["P2"], "R0_rect": np.eye(3).ravel(), "Tr_velo_to_cam": calib["Tr"]}
        self.found += [f"scans: velodyne/ {len(self.scans)} .bin", f"images: image_2/ for {len(self.scans)} scans"]
        self.found.append("calibration: calib.txt (P2, Tr)")
        self._stamps(self.root / "times.txt", lambda line: int(round(float(line) * 1e9)))
        for poses in (self.root.parent.parent / "poses" / f"{self.root.name}.txt", self.root / "poses.txt"):
            if poses.is_file():
                P = read_poses(poses)
                Tr = _rigid(calib["Tr"].reshape(3, 4)[:, :3], calib["Tr"].reshape(3, 4)[:, 3])
                self.T_world_lidar = np.linalg.inv(Tr) @ P @ Tr
                self.pose_source = f"ground-truth poses {poses} ({len(P)})"
                if len(P) < len(self.scans):
                    self.pose_source += f", none for the last {len(self.scans) - len(P)} scans"
                break
        else:
            self.no_pose_reason = (
                f"the sequence has no poses (looked for {self.root.parent.parent.name}/poses/{self.root.name}.txt "
                "and poses.txt)"
            )
            self.pose_fix = (
                f"put its poses (3x4 camera-0 poses, a line a scan) in poses/{self.root.name}.txt beside sequences/"
            )
        self.found.append(f"poses: {self.pose_source or 'none'}")

    def _calibration(self, width: int, height: int):
        return calibration(self._kitti_calib, width, height)


class KittiRawDrive(_Sequence):
    """A KITTI raw drive folder (velodyne_points/, image_02/, oxts/; calibration beside it or in
    its date folder)."""

    kind = "KITTI raw drive"

    def __init__(self, root: Path | str):
        super().__init__()
        self.root = Path(root)
        self.scans = sorted((self.root / "velodyne_points" / "data").glob("*.bin"))
        if not self.scans:
            raise KittiError(f"{self.root}/velodyne_points/data holds no .bin scans")
        self.images = [self.root / "image_02" / "data" / f"{p.stem}.png" for p in self.scans]
        calib_dir = kitti_raw_calib_dir(self.root)
        if calib_dir is None:
            raise KittiError(f"{self.root}: no calib_cam_to_cam.txt and calib_velo_to_cam.txt beside it or one up")
        cam = read_kv_file(calib_dir / "calib_cam_to_cam.txt")
        velo = read_kv_file(calib_dir / "calib_velo_to_cam.txt")
        for key, doc in (("P_rect_02", cam), ("R_rect_00", cam), ("R", velo), ("T", velo)):
            if key not in doc:
                raise KittiError(f"{calib_dir}: no {key} in its calibration files")
        Tr = _rigid(velo["R"], velo["T"])
        self._kitti_calib = {"P2": cam["P_rect_02"], "R0_rect": cam["R_rect_00"], "Tr_velo_to_cam": Tr[:3].ravel()}
        self.found += [
            f"scans: velodyne_points/data/ {len(self.scans)} .bin",
            f"images: image_02/data/ for {len(self.scans)} scans",
            f"calibration: {calib_dir.name}/calib_cam_to_cam.txt (P_rect_02, R_rect_00), calib_velo_to_cam.txt",
        ]
        self._stamps(self.root / "velodyne_points" / "timestamps.txt", parse_raw_stamp)
        oxts = sorted((self.root / "oxts" / "data").glob("*.txt"))
        imu = calib_dir / "calib_imu_to_velo.txt"
        if oxts and imu.is_file():
            rows = np.stack([np.loadtxt(p, dtype=np.float64, ndmin=1)[:6] for p in oxts[: len(self.scans)]])
            imu_velo = read_kv_file(imu)
            T_velo_imu = _rigid(imu_velo["R"], imu_velo["T"])
            self.T_world_lidar = oxts_poses(rows) @ np.linalg.inv(T_velo_imu)
            self.pose_source = f"oxts/data/ GPS/IMU poses ({len(rows)})"
        elif oxts:
            self.no_pose_reason = f"the drive has oxts/ but no {imu.name} to place the LiDAR on the IMU"
            self.pose_fix = f"put the date's {imu.name} beside its other calib_*.txt"
        else:
            self.no_pose_reason = "the drive has no oxts/ (GPS/IMU) poses"
            self.pose_fix = "take the drive's oxts/ folder from the same KITTI download"
        self.found.append(f"poses: {self.pose_source or 'none'}")

    def _calibration(self, width: int, height: int):
        return calibration(self._kitti_calib, width, height)


class KittiObjectFrames(_Sequence):
    """The object layout's frames (`KittiObjectDataset`: one calibration each), no pose."""

    kind = "KITTI object frames"

    def __init__(self, root: Path | str):
        super().__init__()
        self._dataset = KittiObjectDataset(root)
        self.root = self._dataset.root
        self.scans = [self.root / "velodyne" / f"{i}.bin" for i in self._dataset.ids]
        self.images = [self.root / "image_2" / f"{i}.png" for i in self._dataset.ids]
        self.stamps_ns = np.array([int(i) * KITTI_SCAN_PERIOD_NS if i.isdigit() else 0 for i in self._dataset.ids])
        self.no_pose_reason = "KITTI object frames are single snapshots without poses"
        self.found += [
            f"frames: velodyne/, image_2/, calib/ {len(self.scans)} ({', '.join(self._dataset.ids[:5])}"
            + (", ...)" if len(self.scans) > 5 else ")"),
            "stamps: frame number x 100 ms",
            "poses: none",
        ]

    def frames(self, unpaired: bool = False) -> Iterator[SensorFrame]:
        for i, frame_id in enumerate(self._dataset.ids):
            try:
                read_scan(self.scans[i])  # whole points, finite: the object reader checks less
                frame = self._dataset.frame(frame_id)
            except (KittiError, OSError, ValueError) as exc:
                self.damage = f"{self.kind} frame {frame_id} is damaged: {exc}"
                return
            self.frames_read = i + 1
            yield frame
