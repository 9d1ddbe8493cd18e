"""Live ROS 2 input: CDR-encoded messages as a robot running zenoh-bridge-ros2dds (or rmw_zenoh)
puts them on Zenoh keys, turned into the same `SensorFrame`s the rosbag2 adapter yields.

Pure: `LiveRosFrames.push(role, cdr_bytes)` decodes one message with rosbags' typestore and
returns the frames it completes. Roles: camera_info, tf_static, odom, image, cloud, labels
(optional ground truth). Frames wait until the odometry brackets the scan's stamp, so each gets
an interpolated pose; images before the first CameraInfo, and scans with no extrinsic chain, are
counted and dropped.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from explorer.datasets import ros_messages as rm
from explorer.datasets.poses import TransformTree
from explorer.frames import CameraImage, LidarCloud, SensorFrame
from explorer.locate.sync import ApproximateTimeSync
from explorer.track.pose import PoseBuffer, PoseError

MSGTYPES = {
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "tf_static": "tf2_msgs/msg/TFMessage",
    "odom": "nav_msgs/msg/Odometry",
    "image": "sensor_msgs/msg/Image",
    "cloud": "sensor_msgs/msg/PointCloud2",
    "labels": "sensor_msgs/msg/Image",
}

# Zenoh keys of zenoh-bridge-ros2dds: the ROS topic name without its leading slash.
DEFAULT_KEYS = {
    "camera_info": "camera/camera_info",
    "tf_static": "tf_static",
    "odom": "odom",
    "image": "camera/image_raw",
    "cloud": "lidar/points",
    "labels": "ground_truth/labels",
}


@dataclass
class _Pending:
    image: CameraImage | None  # None: a scan no image paired with (emit_unpaired)
    cloud: LidarCloud


class LiveRosFrames:
    """Streaming assembly of SensorFrames from live CDR messages."""

    def __init__(self, slop_ns: int, base_frame: str | None = None, max_pending: int = 50, emit_unpaired: bool = False):
        """`emit_unpaired`: a scan no image pairs with within `slop_ns` comes out too, as a frame
        with image None and T_camera_lidar None (for the geometry map); else it is counted only."""
        from rosbags.typesys import Stores, get_typestore

        self.typestore = get_typestore(Stores.ROS2_HUMBLE)
        self.sync: ApproximateTimeSync = ApproximateTimeSync(slop_ns=slop_ns, emit_unpaired=emit_unpaired)
        self.tf = TransformTree()
        self.poses = PoseBuffer()
        self.camera = None
        self.base_frame = base_frame
        self.dropped: Counter[str] = Counter()
        self._labels: dict[int, np.ndarray] = {}
        self._recent_images: dict[int, CameraImage] = {}  # a label image may come after its image
        self._pending: deque[_Pending] = deque(maxlen=max_pending)

    def push(self, role: str, cdr: bytes) -> list[SensorFrame]:
        """One message -> the frames it completes (in time order). Raises ValueError for a
        message that does not decode as its role's type."""
        if role not in MSGTYPES:
            raise ValueError(f"unknown role {role!r}; known: {sorted(MSGTYPES)}")
        try:
            msg = self.typestore.deserialize_cdr(bytes(cdr), MSGTYPES[role])
        except Exception as exc:  # rosbags raises assorted errors on bad CDR
            raise ValueError(f"{role}: not a CDR {MSGTYPES[role]} ({type(exc).__name__}: {exc})") from None
        if role == "camera_info":
            self.camera = rm.camera_model(msg)
        elif role == "tf_static":
            for tf in msg.transforms:
                self.tf.add(tf.header.frame_id, tf.child_frame_id, rm.transform_matrix(tf.transform))
        elif role == "odom":
            self.base_frame = self.base_frame or msg.child_frame_id
            try:
                self.poses.append(rm.stamp_ns(msg.header), rm.pose_matrix(msg.pose.pose))
            except PoseError:
                self.dropped["odom_out_of_order"] += 1
            return self._release()
        elif role == "labels":
            stamp = rm.stamp_ns(msg.header)
            if stamp in self._recent_images:
                self._recent_images.pop(stamp).labels = rm.label_image(msg)
            else:
                self._labels[stamp] = rm.label_image(msg)
                while len(self._labels) > 16:
                    self._labels.pop(min(self._labels))
        elif role == "image":
            if self.camera is None:
                self.dropped["image_before_camera_info"] += 1
                return []
            stamp = rm.stamp_ns(msg.header)
            image = CameraImage(
                stamp_ns=stamp,
                image=rm.rgb_image(msg),
                camera=self.camera,
                frame_id=msg.header.frame_id,
                labels=self._labels.pop(stamp, None),
            )
            if image.labels is None:
                self._recent_images[stamp] = image
                while len(self._recent_images) > 16:
                    self._recent_images.pop(min(self._recent_images))
            self._queue(self.sync.push_image(stamp, image))
        elif role == "cloud":
            points, intensity, _ = rm.cloud_xyz(msg)
            stamp = rm.stamp_ns(msg.header)
            self._queue(
                self.sync.push_cloud(
                    stamp, LidarCloud(stamp_ns=stamp, points=points, frame_id=msg.header.frame_id, intensity=intensity)
                )
            )
        return self._release()

    def _queue(self, pairs) -> None:
        for image, cloud in pairs:
            if len(self._pending) == self._pending.maxlen:
                self.dropped["no_odometry"] += 1
            self._pending.append(_Pending(image, cloud))

    def _release(self) -> list[SensorFrame]:
        """Frames whose scan stamp the odometry now brackets."""
        out = []
        while self._pending and len(self.poses) and self._pending[0].cloud.stamp_ns <= self.poses._stamps[-1]:
            p = self._pending.popleft()
            try:
                T_camera_lidar = None if p.image is None else self.tf.lookup(p.image.frame_id, p.cloud.frame_id)
                T_base_lidar = self.tf.lookup(self.base_frame, p.cloud.frame_id)
                T_world_lidar = self.poses.at(p.cloud.stamp_ns) @ T_base_lidar
            except (KeyError, PoseError) as exc:
                self.dropped[type(exc).__name__] += 1
                continue
            out.append(
                SensorFrame(image=p.image, cloud=p.cloud, T_camera_lidar=T_camera_lidar, T_world_lidar=T_world_lidar)
            )
        return out
