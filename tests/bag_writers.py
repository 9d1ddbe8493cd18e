"""Small recordings in every storage format `explorer run` reads, written with `rosbags` (and
plain files for KITTI): a LiDAR and a camera facing a wall, driving toward it, with odometry
and /tf_static, as another robot would record them (its own topic names).

`write_bag(path, storage)`: storage "mcap" (rosbag2, zstd chunks), "sqlite3" (rosbag2) or
"ros1" (a ROS 1 .bag, path is the file), with an all-rock label image per image (labels=True).
`write_truth(folder)`: a simulator-format
ground_truth.json with no deposits, so the oracle segmenter runs (every pixel rock) and the
runs map geometry only. `damage(file, offset, size)`: overwrite bytes in place.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

WIDTH, HEIGHT = 64, 48
K = np.array([[40.0, 0.0, 31.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]])
R_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera optical axes in the base frame
T_BASE_LIDAR = np.eye(4)
T_BASE_LIDAR[:3, 3] = [0.1, 0.0, 0.5]
T_BASE_CAMERA = np.eye(4)
T_BASE_CAMERA[:3, :3] = R_OPTICAL
T_BASE_CAMERA[:3, 3] = [0.2, 0.0, 0.5]
TOPICS = {
    "image": "/front/image",
    "info": "/front/camera_info",
    "cloud": "/velo/points",
    "odom": "/wheel/odom",
    "labels": "/front/ground_truth/labels",
}
STEP_M = 0.1  # forward per frame
PERIOD_NS = 100_000_000


def wall_points(x_forward: float, seed: int) -> np.ndarray:
    """(N, 3) float32 points of a wall 6 m ahead of the start and a floor, in the LiDAR frame of a
    robot `x_forward` metres along."""
    rng = np.random.default_rng(seed)
    wall = np.stack([np.full(1500, 6.0), rng.uniform(-2.5, 2.5, 1500), rng.uniform(-0.5, 1.5, 1500)], axis=1)
    floor = np.stack([rng.uniform(1.0, 6.0, 800), rng.uniform(-2.5, 2.5, 800), np.zeros(800)], axis=1)
    world = np.concatenate([wall, floor])
    lidar_origin = np.array([x_forward, 0.0, 0.0]) + T_BASE_LIDAR[:3, 3]
    return (world - lidar_origin).astype(np.float32)


def image(k: int, scale: int = 1) -> np.ndarray:
    rng = np.random.default_rng(100 + k)
    return rng.integers(0, 255, (HEIGHT * scale, WIDTH * scale, 3), dtype=np.uint8)


def _time(ts, stamp_ns: int):
    return ts.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)


def _header(ts, ros1: bool, stamp_ns: int, frame: str, seq: int = 0):
    H = ts.types["std_msgs/msg/Header"]
    if ros1:
        return H(seq=seq, stamp=_time(ts, stamp_ns), frame_id=frame)
    return H(stamp=_time(ts, stamp_ns), frame_id=frame)


def _messages(ts, ros1: bool, n: int, odometry: bool, scale: int, labels: bool, odom_clock_ns: int = 0):
    """(topic, msgtype, stamp_ns, message) in time order."""
    t = ts.types
    out = []
    tfs = []
    for child, T in (("velodyne", T_BASE_LIDAR), ("camera_optical", T_BASE_CAMERA)):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        tfs.append(
            t["geometry_msgs/msg/TransformStamped"](
                header=_header(ts, ros1, 0, "base_link"),
                child_frame_id=child,
                transform=t["geometry_msgs/msg/Transform"](
                    translation=t["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                    rotation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                ),
            )
        )
    out.append(("/tf_static", "tf2_msgs/msg/TFMessage", 0, t["tf2_msgs/msg/TFMessage"](transforms=tfs)))
    u8 = np.uint8
    for k in range(n):
        stamp = 1_000_000_000 + k * PERIOD_NS
        if odometry:
            for j in range(2):  # 20 Hz odometry spanning every scan
                s = stamp + j * PERIOD_NS // 2
                x = STEP_M * (s - 1_000_000_000) / PERIOD_NS
                s += odom_clock_ns  # an odometry stamped by another clock
                pose = t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=x, y=0.0, z=0.0),
                    orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                )
                cov = np.zeros(36, np.float64)
                odom = t["nav_msgs/msg/Odometry"](
                    header=_header(ts, ros1, s, "odom", 2 * k + j),
                    child_frame_id="base_link",
                    pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                    twist=t["geometry_msgs/msg/TwistWithCovariance"](
                        twist=t["geometry_msgs/msg/Twist"](
                            linear=t["geometry_msgs/msg/Vector3"](x=1.0, y=0.0, z=0.0),
                            angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                        ),
                        covariance=cov,
                    ),
                )
                out.append((TOPICS["odom"], "nav_msgs/msg/Odometry", s, odom))
        pts = wall_points(STEP_M * k, seed=k)
        intensity = np.full(len(pts), 7.0, np.float32)
        data = np.concatenate([pts, intensity[:, None]], axis=1).astype(np.float32).tobytes()
        fields = [
            t["sensor_msgs/msg/PointField"](name=name, offset=4 * i, datatype=7, count=1)
            for i, name in enumerate(("x", "y", "z", "intensity"))
        ]
        cloud = t["sensor_msgs/msg/PointCloud2"](
            header=_header(ts, ros1, stamp, "velodyne", k),
            height=1,
            width=len(pts),
            fields=fields,
            is_bigendian=False,
            point_step=16,
            row_step=16 * len(pts),
            data=np.frombuffer(data, u8),
            is_dense=True,
        )
        out.append((TOPICS["cloud"], "sensor_msgs/msg/PointCloud2", stamp, cloud))
        img_stamp = stamp + 5_000_000
        rgb = image(k, scale)
        out.append(
            (
                TOPICS["image"],
                "sensor_msgs/msg/Image",
                img_stamp,
                t["sensor_msgs/msg/Image"](
                    header=_header(ts, ros1, img_stamp, "camera_optical", k),
                    height=HEIGHT * scale,
                    width=WIDTH * scale,
                    encoding="rgb8",
                    is_bigendian=0,
                    step=3 * WIDTH * scale,
                    data=rgb.reshape(-1),
                ),
            )
        )
        if labels:  # every pixel rock (0): what the oracle segmenter needs, beside write_truth
            out.append(
                (
                    TOPICS["labels"],
                    "sensor_msgs/msg/Image",
                    img_stamp,
                    t["sensor_msgs/msg/Image"](
                        header=_header(ts, ros1, img_stamp, "camera_optical", k),
                        height=HEIGHT * scale,
                        width=WIDTH * scale,
                        encoding="mono8",
                        is_bigendian=0,
                        step=WIDTH * scale,
                        data=np.zeros(HEIGHT * WIDTH * scale * scale, np.uint8),
                    ),
                )
            )
        Ks = np.diag([scale, scale, 1.0]) @ K
        Ks[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
        P = np.concatenate([Ks, np.zeros((3, 1))], axis=1).ravel()
        roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        common = dict(
            header=_header(ts, ros1, img_stamp, "camera_optical", k),
            height=HEIGHT * scale,
            width=WIDTH * scale,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
        )
        arrays = dict(d=np.zeros(5), k=Ks.ravel(), r=np.eye(3).ravel(), p=P)
        if ros1:
            arrays = {name.upper(): value for name, value in arrays.items()}
        info = t["sensor_msgs/msg/CameraInfo"](**common, **arrays)
        out.append((TOPICS["info"], "sensor_msgs/msg/CameraInfo", img_stamp, info))
    return out


def write_bag(
    path: Path,
    storage: str,
    n: int = 8,
    odometry: bool = True,
    scale: int = 1,
    labels: bool = True,
    odom_clock_ns: int = 0,
) -> Path:
    """A recording of n scans and images (10 Hz, 64x48 times `scale`) in `storage` ("mcap",
    "sqlite3", "ros1") at `path`. rosbags writes 1 MiB chunks: damage that should leave frames
    before it needs a bag of several (n=40, scale=4 is about 7 MB). odom_clock_ns: the odometry's
    stamps shifted by this much (stamped by another clock than the sensors)."""
    path = Path(path)
    ros1 = storage == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:  # ROS 1's tf2_msgs is not in rosbags' Noetic store
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    messages = sorted(
        _messages(ts, ros1, n, odometry, scale, labels, odom_clock_ns), key=lambda m: m[2]
    )  # as a recorder: by time
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        writer = Writer1(path)
        writer.set_compression(Writer1.CompressionFormat.LZ4)
        serialize = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
        if storage == "mcap":
            writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        serialize = ts.serialize_cdr
    with writer:
        conns = {}
        for topic, msgtype, stamp, msg in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], stamp, serialize(msg, msgtype))
    return path


def write_truth(folder: Path) -> Path:
    """ground_truth.json (simulator format) with no deposits: the oracle sees rock everywhere."""
    doc = {
        "format": "explorer-sim-ground-truth",
        "version": 1,
        "world": "test-wall",
        "seed": 0,
        "frame_id": "world",
        "classes": {},
        "deposits": [],
    }
    path = Path(folder) / "ground_truth.json"
    path.write_text(json.dumps(doc))
    return path


def write_kitti_odometry(root: Path, n: int = 6, poses: bool = True) -> Path:
    """`root/sequences/00/` (velodyne, image_2, calib.txt, times.txt) and `root/poses/00.txt`:
    the wall scene in KITTI's odometry layout; returns the sequence folder."""
    seq = Path(root) / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "image_2").mkdir()
    # Velodyne -> camera 0: the optical axes (x right, y down, z forward) of the LiDAR's x forward.
    Tr = np.eye(4)
    Tr[:3, :3] = R_OPTICAL.T
    P2 = np.concatenate([K, np.array([[-0.06 * K[0, 0]], [0.0], [0.0]])], axis=1)
    lines = [f"P{i}: " + " ".join(f"{v:.6e}" for v in P2.ravel()) for i in range(4)]
    lines.append("Tr: " + " ".join(f"{v:.6e}" for v in Tr[:3].ravel()))
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * k:.6e}\n" for k in range(n)))
    rows = []
    for k in range(n):
        pts = wall_points(STEP_M * k, seed=k)
        np.concatenate([pts, np.full((len(pts), 1), 0.5, np.float32)], axis=1).astype(np.float32).tofile(
            seq / "velodyne" / f"{k:06d}.bin"
        )
        cv2.imwrite(str(seq / "image_2" / f"{k:06d}.png"), image(k))
        T_lidar0_lidark = np.eye(4)
        T_lidar0_lidark[0, 3] = STEP_M * k
        rows.append((Tr @ T_lidar0_lidark @ np.linalg.inv(Tr))[:3].ravel())  # camera 0's pose in its first frame
    if poses:
        (Path(root) / "poses").mkdir()
        np.savetxt(Path(root) / "poses" / "00.txt", np.array(rows), fmt="%.9e")
    return seq


def damage(file: Path, offset: int, size: int, seed: int = 0) -> None:
    """Overwrite `size` bytes of `file` at `offset` with random bytes (the file keeps its length)."""
    rng = np.random.default_rng(seed)
    with open(file, "r+b") as f:
        f.seek(offset)
        f.write(rng.integers(0, 256, size, dtype=np.uint8).tobytes())


def truncate(file: Path, keep: int) -> None:
    with open(file, "r+b") as f:
        f.truncate(keep)


def write_kitti_raw(root: Path, n: int = 6, oxts: bool = True) -> Path:
    """`root/2011_09_26/2011_09_26_drive_0001_sync/` (velodyne_points, image_02, oxts, timestamps)
    with the date folder's calib_*.txt: the wall scene in KITTI's raw layout, driving east at
    STEP_M a frame; returns the drive folder."""
    date = Path(root) / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    for sub in ("velodyne_points/data", "image_02/data", "oxts/data"):
        (drive / sub).mkdir(parents=True)
    P2 = np.concatenate([K, np.array([[-0.06 * K[0, 0]], [0.0], [0.0]])], axis=1)
    flat = " ".join
    (date / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\n"
        f"R_rect_00: {flat(f'{v:.6e}' for v in np.eye(3).ravel())}\n"
        f"P_rect_02: {flat(f'{v:.6e}' for v in P2.ravel())}\n"
    )
    (date / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {flat(f'{v:.6e}' for v in R_OPTICAL.T.ravel())}\nT: 0 0 0\n"
    )
    (date / "calib_imu_to_velo.txt").write_text(
        f"calib_time: 25-May-2012 16:47:16\nR: {flat(f'{v:.6e}' for v in np.eye(3).ravel())}\nT: -0.8 0.3 -0.9\n"
    )
    lat0, lon0, earth = 49.0, 8.4, 6378137.0
    dlon = np.rad2deg(STEP_M / (np.cos(np.deg2rad(lat0)) * earth))  # STEP_M east a frame
    stamps = []
    for k in range(n):
        pts = wall_points(STEP_M * k, seed=k)
        np.concatenate([pts, np.full((len(pts), 1), 0.5, np.float32)], axis=1).astype(np.float32).tofile(
            drive / "velodyne_points" / "data" / f"{k:010d}.bin"
        )
        cv2.imwrite(str(drive / "image_02" / "data" / f"{k:010d}.png"), image(k))
        if oxts:
            row = [lat0, lon0 + k * dlon, 110.0, 0.0, 0.0, 0.0] + [0.0] * 24
            (drive / "oxts" / "data" / f"{k:010d}.txt").write_text(" ".join(f"{v:.12f}" for v in row) + "\n")
        stamps.append(f"2011-09-26 13:02:{25 + k // 10:02d}.{(k % 10) * 100_000_000 + 12345:09d}\n")
    (drive / "velodyne_points" / "timestamps.txt").write_text("".join(stamps))
    return drive
