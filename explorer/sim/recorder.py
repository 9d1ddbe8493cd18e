"""rosbag2 (MCAP storage) writer for the simulator's streams, standard ROS 2 Humble messages.

Only serialisation lives here; what to write and when is decided by `explorer.sim.run`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from explorer.camera import CameraModel

TOPICS = {
    "image": "/camera/image_raw",
    "camera_info": "/camera/camera_info",
    "points": "/lidar/points",
    "odom": "/odom",
    "tf_static": "/tf_static",
    "labels": "/ground_truth/labels",
    "lidar_labels": "/ground_truth/lidar_labels",
    "gt_odom": "/ground_truth/odom",
}
FRAMES = {"odom": "odom", "base": "base_link", "lidar": "lidar", "camera": "camera_optical", "world": "world"}
TYPES = {
    "image": "sensor_msgs/msg/Image",
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "points": "sensor_msgs/msg/PointCloud2",
    "odom": "nav_msgs/msg/Odometry",
    "tf_static": "tf2_msgs/msg/TFMessage",
    "labels": "sensor_msgs/msg/Image",
    "lidar_labels": "sensor_msgs/msg/PointCloud2",
    "gt_odom": "nav_msgs/msg/Odometry",
}


class BagRecorder:
    """Context manager writing one rosbag2 folder at `path` (must not exist)."""

    def __init__(self, path: Path, compress: bool = True, topics: dict[str, str] | None = None):
        """topics: override topic names by key of TOPICS (e.g. {"image": "/front/image"})."""
        self.path = Path(path)
        unknown = set(topics or {}) - set(TOPICS)
        if unknown:
            raise ValueError(f"unknown topic keys {sorted(unknown)}; known: {sorted(TOPICS)}")
        self.topics = {**TOPICS, **(topics or {})}
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists; rosbag2 output must go to a new folder")
        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self.compress = compress
        self.writer: Writer | None = None
        self.conns: dict = {}
        t = self.ts.types
        self._Header, self._Time = t["std_msgs/msg/Header"], t["builtin_interfaces/msg/Time"]

    def __enter__(self) -> BagRecorder:
        self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        if self.compress:
            self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self.writer.open()
        for key, topic in self.topics.items():
            self.conns[key] = self.writer.add_connection(topic, TYPES[key], typestore=self.ts)
        return self

    def __exit__(self, *exc) -> None:
        if self.writer is not None:
            self.writer.close()

    def _header(self, stamp_ns: int, frame_id: str):
        return self._Header(
            stamp=self._Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)),
            frame_id=frame_id,
        )

    def _write(self, key: str, stamp_ns: int, msg) -> None:
        self.writer.write(self.conns[key], int(stamp_ns), self.ts.serialize_cdr(msg, TYPES[key]))

    def image(self, stamp_ns: int, rgb: np.ndarray, key: str = "image") -> None:
        """rgb: (H, W, 3) uint8."""
        h, w, _ = rgb.shape
        Image = self.ts.types["sensor_msgs/msg/Image"]
        msg = Image(
            header=self._header(stamp_ns, FRAMES["camera"]),
            height=h,
            width=w,
            encoding="rgb8",
            is_bigendian=0,
            step=3 * w,
            data=np.ascontiguousarray(rgb).reshape(-1),
        )
        self._write(key, stamp_ns, msg)

    def labels(self, stamp_ns: int, labels: np.ndarray) -> None:
        """labels: (H, W) deposit ids, written as mono16 (ids <= 65535)."""
        if labels.max(initial=0) > 65535 or labels.min(initial=0) < 0:
            raise ValueError("label ids must lie in 0..65535 for mono16")
        h, w = labels.shape
        Image = self.ts.types["sensor_msgs/msg/Image"]
        data = np.ascontiguousarray(labels.astype("<u2")).view(np.uint8).reshape(-1)
        msg = Image(
            header=self._header(stamp_ns, FRAMES["camera"]),
            height=h,
            width=w,
            encoding="mono16",
            is_bigendian=0,
            step=2 * w,
            data=data,
        )
        self._write("labels", stamp_ns, msg)

    def camera_info(self, stamp_ns: int, cam: CameraModel) -> None:
        CameraInfo = self.ts.types["sensor_msgs/msg/CameraInfo"]
        ROI = self.ts.types["sensor_msgs/msg/RegionOfInterest"]
        P = np.zeros((3, 4))
        P[:, :3] = cam.K
        msg = CameraInfo(
            header=self._header(stamp_ns, FRAMES["camera"]),
            height=cam.height,
            width=cam.width,
            distortion_model=cam.distortion_model if cam.distortion_model != "none" else "plumb_bob",
            d=np.asarray(cam.distortion, dtype=np.float64) if cam.distortion_model != "none" else np.zeros(5),
            k=cam.K.reshape(-1).astype(np.float64),
            r=np.eye(3).reshape(-1),
            p=P.reshape(-1),
            binning_x=0,
            binning_y=0,
            roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )
        self._write("camera_info", stamp_ns, msg)

    def _cloud(self, key: str, stamp_ns: int, fields: list[tuple[str, str, int]], columns: list[np.ndarray]) -> None:
        PointCloud2 = self.ts.types["sensor_msgs/msg/PointCloud2"]
        PointField = self.ts.types["sensor_msgs/msg/PointField"]
        dtype = np.dtype([(name, np_t) for name, np_t, _ in fields])
        n = columns[0].shape[0]
        arr = np.empty(n, dtype=dtype)
        for (name, _, _), col in zip(fields, columns, strict=True):
            arr[name] = col
        pf = [PointField(name=name, offset=dtype.fields[name][1], datatype=code, count=1) for name, _, code in fields]
        msg = PointCloud2(
            header=self._header(stamp_ns, FRAMES["lidar"]),
            height=1,
            width=n,
            fields=pf,
            is_bigendian=False,
            point_step=dtype.itemsize,
            row_step=dtype.itemsize * n,
            data=arr.view(np.uint8).reshape(-1),
            is_dense=True,
        )
        self._write(key, stamp_ns, msg)

    def points(self, stamp_ns: int, xyz: np.ndarray, intensity: np.ndarray, t_ns: np.ndarray | None = None) -> None:
        """xyz: (N, 3) float32 lidar frame metres; intensity (N,) float32; t_ns: (N,) each point's
        time after the stamp, nanoseconds, written as Ouster's `t` (uint32) when given."""
        fields = [("x", "<f4", 7), ("y", "<f4", 7), ("z", "<f4", 7), ("intensity", "<f4", 7)]
        columns = [xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity]
        if t_ns is not None:
            fields.append(("t", "<u4", 6))
            columns.append(np.asarray(t_ns, np.uint32))
        self._cloud("points", stamp_ns, fields, columns)

    def lidar_labels(self, stamp_ns: int, labels: np.ndarray) -> None:
        """Per-point deposit ids (N,), aligned with the /lidar/points message of the same stamp."""
        self._cloud("lidar_labels", stamp_ns, [("deposit_id", "<u4", 6)], [labels.astype(np.uint32)])

    def odometry(
        self, stamp_ns: int, T_odom_base: np.ndarray, v_base: np.ndarray, w_base: np.ndarray, key: str = "odom"
    ) -> None:
        t = self.ts.types
        q = Rotation.from_matrix(T_odom_base[:3, :3]).as_quat()  # x y z w
        frame = FRAMES["odom"] if key == "odom" else FRAMES["world"]
        cov = np.zeros(36)
        cov[[0, 7, 14, 21, 28, 35]] = [1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-4]
        msg = t["nav_msgs/msg/Odometry"](
            header=self._header(stamp_ns, frame),
            child_frame_id=FRAMES["base"],
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](
                        x=float(T_odom_base[0, 3]), y=float(T_odom_base[1, 3]), z=float(T_odom_base[2, 3])
                    ),
                    orientation=t["geometry_msgs/msg/Quaternion"](
                        x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
                    ),
                ),
                covariance=cov,
            ),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](
                    linear=t["geometry_msgs/msg/Vector3"](x=float(v_base[0]), y=float(v_base[1]), z=float(v_base[2])),
                    angular=t["geometry_msgs/msg/Vector3"](x=float(w_base[0]), y=float(w_base[1]), z=float(w_base[2])),
                ),
                covariance=cov.copy(),
            ),
        )
        self._write(key, stamp_ns, msg)

    def tf_static(self, stamp_ns: int, transforms: list[tuple[str, str, np.ndarray]]) -> None:
        """transforms: (parent, child, T_parent_child (4, 4))."""
        t = self.ts.types
        out = []
        for parent, child, T in transforms:
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            out.append(
                t["geometry_msgs/msg/TransformStamped"](
                    header=self._header(stamp_ns, parent),
                    child_frame_id=child,
                    transform=t["geometry_msgs/msg/Transform"](
                        translation=t["geometry_msgs/msg/Vector3"](
                            x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])
                        ),
                        rotation=t["geometry_msgs/msg/Quaternion"](
                            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
                        ),
                    ),
                )
            )
        self._write("tf_static", stamp_ns, t["tf2_msgs/msg/TFMessage"](transforms=out))
