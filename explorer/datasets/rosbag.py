"""rosbag2 (MCAP or sqlite3) / ROS 1 bag adapter: yields `SensorFrame`s and odometry.

Works on any bag with a camera (sensor_msgs/Image or CompressedImage + CameraInfo) and a
LiDAR (sensor_msgs/PointCloud2). Topics are found by message type unless given; extrinsics
come from /tf_static; the camera model from CameraInfo (plumb_bob, rational_polynomial,
equidistant). Images and scans are paired by `ApproximateTimeSync`; the LiDAR pose at the
scan stamp is interpolated from nav_msgs/Odometry when the bag has it (T_world_lidar =
T_odom_base(t) @ T_base_lidar). Ground-truth label images (the simulator's
/ground_truth/labels) are attached to the image with the same stamp.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from explorer.camera import CameraModel
from explorer.datasets import ros_messages as rm
from explorer.datasets.poses import TransformTree
from explorer.frames import CameraImage, LidarCloud, OdometrySample, SensorFrame
from explorer.locate.sync import ApproximateTimeSync
from explorer.track.pose import PoseBuffer, PoseError

if TYPE_CHECKING:
    from explorer.config import MissionConfig

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


class BagError(ValueError):
    """The bag lacks what the adapter needs (topics, calibration), or a topic is ambiguous."""


@dataclass
class BagTopics:
    image: str | None = None
    camera_info: str | None = None
    cloud: str | None = None
    odom: str | None = None
    labels: str | None = None
    tf_static: str = "/tf_static"


def open_recording(bag: Path | str, config: MissionConfig) -> RosbagDataset:
    """The mission's bag, read with its configured topics (`bag.*`) and camera-LiDAR pairing
    tolerance (`locate.sync_slop_s`)."""
    return RosbagDataset(bag, topics=BagTopics(**config.bag.model_dump()), slop_s=config.locate.sync_slop_s)


def _is_gt(topic: str) -> bool:
    return "ground_truth" in topic or "label" in topic


class RosbagDataset:
    """Frames from one bag folder (rosbag2) or file (ROS 1 .bag / single .mcap via its folder).

    path: bag folder. topics: override any auto-detected topic. slop_s: pairing tolerance.
    camera_frame / lidar_frame: tf frame names, default the frame_id of the first image /
    scan header. base_frame: odometry child frame, default its child_frame_id.
    """

    def __init__(
        self,
        path: Path | str,
        topics: BagTopics | None = None,
        slop_s: float = 0.05,
        camera_frame: str | None = None,
        lidar_frame: str | None = None,
    ):
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"bag {self.path} does not exist")
        self.slop_ns = int(round(slop_s * 1e9))
        self.damage: str | None = None  # where reading stopped early (a damaged or truncated file)
        self._reader = _open_reader(self.path, self)
        self.topic_types = {c.topic: c.msgtype for c in self._reader.connections}
        self.topics = self._resolve_topics(topics or BagTopics())
        self.camera = self._read_camera_info()
        self.tf = self._read_tf_static()
        self._camera_frame = camera_frame
        self._lidar_frame = lidar_frame
        self._odom: PoseBuffer | None = None
        self._base_frame: str | None = None
        self.sync_stats = None

    # ---- setup --------------------------------------------------------------------------
    def close(self) -> None:
        self._reader.close()

    def __enter__(self) -> RosbagDataset:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _pick(
        self, wanted: tuple[str, ...], given: str | None, role: str, gt: bool | None, required: bool
    ) -> str | None:
        if given is not None:
            if given not in self.topic_types:
                raise BagError(f"{role} topic {given!r} not in bag; topics: {sorted(self.topic_types)}")
            if self.topic_types[given] not in wanted:
                raise BagError(f"{role} topic {given!r} has type {self.topic_types[given]}, expected {wanted}")
            return given
        cands = sorted(t for t, ty in self.topic_types.items() if ty in wanted and (gt is None or _is_gt(t) == gt))
        if not cands:
            if required:
                raise BagError(f"no {role} topic ({' or '.join(wanted)}) in bag; topics: {self.topic_types}")
            return None
        if len(cands) > 1:
            raise BagError(f"several {role} topics {cands}: name one explicitly")
        return cands[0]

    def _resolve_topics(self, t: BagTopics) -> BagTopics:
        return BagTopics(
            image=self._pick(IMAGE_TYPES, t.image, "image", gt=False, required=True),
            camera_info=self._pick(
                ("sensor_msgs/msg/CameraInfo",), t.camera_info, "camera_info", gt=None, required=True
            ),
            cloud=self._pick(("sensor_msgs/msg/PointCloud2",), t.cloud, "point cloud", gt=False, required=True),
            odom=self._pick(("nav_msgs/msg/Odometry",), t.odom, "odometry", gt=False, required=False),
            labels=self._pick(("sensor_msgs/msg/Image",), t.labels, "labels", gt=True, required=False),
            tf_static=t.tf_static,
        )

    def _messages(self, *topics: str | None):
        """(topic, message) of `topics` in time order, up to the first message that does not read
        (a damaged file: `damage` says where; what came before is yielded)."""
        conns = [c for c in self._reader.connections if c.topic in {t for t in topics if t}]
        messages = iter(self._reader.messages(connections=conns))
        while True:
            try:
                conn, _, raw = next(messages)
                msg = self._reader.deserialize(raw, conn.msgtype)
            except StopIteration:
                break
            except Exception as exc:  # noqa: BLE001 - only reading and decoding the file's bytes is in here
                self.damage = self.damage or f"{self.path.name} is damaged: {type(exc).__name__}: {exc}"
                return
            yield conn.topic, msg
        salvaged = getattr(self._reader, "damage", None)
        if salvaged is not None:
            self.damage = self.damage or f"{self.path.name} is damaged: {salvaged}"

    def _read_camera_info(self) -> CameraModel:
        for _, msg in self._messages(self.topics.camera_info):
            return rm.camera_model(msg)
        if self.damage:
            raise BagError(f"{self.damage}; no camera_info message before the damage")
        raise BagError(f"camera_info topic {self.topics.camera_info!r} has no messages")

    def _read_tf_static(self) -> TransformTree:
        tree = TransformTree()
        if self.topics.tf_static in self.topic_types:
            for _, msg in self._messages(self.topics.tf_static):
                for tf in msg.transforms:
                    tree.add(tf.header.frame_id, tf.child_frame_id, rm.transform_matrix(tf.transform))
        return tree

    # ---- odometry -----------------------------------------------------------------------
    def odometry(self) -> Iterator[OdometrySample]:
        """Every odometry message in time order (empty when the bag has none)."""
        if self.topics.odom is None:
            return
        for _, msg in self._messages(self.topics.odom):
            yield OdometrySample(
                stamp_ns=rm.stamp_ns(msg.header),
                T_world_base=rm.pose_matrix(msg.pose.pose),
                frame_id=msg.header.frame_id,
                child_frame_id=msg.child_frame_id,
            )

    def pose_buffer(self) -> PoseBuffer | None:
        """T_odom_base(t) over the bag's odometry (`.at(stamp_ns)`), or None without odometry."""
        if self._odom is None and self.topics.odom is not None:
            samples = list(self.odometry())
            if samples:
                stamps = np.array([s.stamp_ns for s in samples], dtype=np.int64)
                order = np.argsort(stamps, kind="stable")
                stamps = stamps[order]
                keep = np.concatenate([[True], np.diff(stamps) > 0])
                poses = np.stack([samples[i].T_world_base for i in order])[keep]
                self._odom = PoseBuffer(max_samples=len(poses))
                for stamp, pose in zip(stamps[keep], poses, strict=True):
                    self._odom.append(int(stamp), pose)
                self._base_frame = samples[0].child_frame_id
        return self._odom

    @property
    def has_odometry(self) -> bool:
        """The bag has an odometry topic (nav_msgs/Odometry)."""
        return self.topics.odom is not None

    def T_base_lidar(self, lidar_frame: str) -> np.ndarray | None:
        """(4, 4) LiDAR mounting on the robot's base from /tf_static (the odometry's child frame,
        else base_link or base_footprint), or None when the bag names no base."""
        for base in (self._base_frame, "base_link", "base_footprint"):
            if base is None:
                continue
            try:
                return self.tf.lookup(base, lidar_frame)
            except KeyError:
                continue
        return None

    # ---- frames -------------------------------------------------------------------------
    def T_camera_lidar(self, camera_frame: str, lidar_frame: str) -> np.ndarray:
        try:
            return self.tf.lookup(camera_frame, lidar_frame)
        except KeyError as exc:
            raise BagError(f"no /tf_static chain from {lidar_frame!r} to {camera_frame!r}: {exc}") from None

    def frames(self, unpaired: bool = False) -> Iterator[SensorFrame]:
        """Paired camera + LiDAR frames in time order; with `unpaired`, every scan, those no
        image pairs with as frames with image None (geometry only), in their place in time."""
        odom = self.pose_buffer()
        sync: ApproximateTimeSync = ApproximateTimeSync(slop_ns=self.slop_ns, emit_unpaired=unpaired)
        self.sync_stats = sync.stats
        pending_labels: dict[int, np.ndarray] = {}
        pending_images: dict[int, CameraImage] = {}
        T_cl_cache: dict[tuple[str, str], np.ndarray] = {}
        t = self.topics

        def make_frame(image: CameraImage | None, cloud: LidarCloud) -> SensorFrame:
            T_camera_lidar = None
            if image is not None:
                key = (image.frame_id, cloud.frame_id)
                if key not in T_cl_cache:
                    T_cl_cache[key] = self.T_camera_lidar(*key)
                T_camera_lidar = T_cl_cache[key]
            T_wl = None
            if odom is not None:
                try:
                    T_wl = odom.at(cloud.stamp_ns) @ self.tf.lookup(self._base_frame, cloud.frame_id)
                except PoseError:
                    pass  # a scan outside the odometry span has no world pose
            return SensorFrame(image=image, cloud=cloud, T_camera_lidar=T_camera_lidar, T_world_lidar=T_wl)

        for topic, msg in self._messages(t.image, t.cloud, t.labels):
            stamp = rm.stamp_ns(msg.header)
            if topic == t.labels:
                labels = rm.label_image(msg)
                if stamp in pending_images:
                    pending_images.pop(stamp).labels = labels
                else:
                    pending_labels[stamp] = labels
                continue
            if topic == t.image:
                img = CameraImage(
                    stamp_ns=stamp,
                    image=rm.rgb_image(msg),
                    camera=self.camera,
                    frame_id=self._camera_frame or msg.header.frame_id,
                )
                if stamp in pending_labels:
                    img.labels = pending_labels.pop(stamp)
                elif t.labels is not None:
                    # The label message may come right after its image; it fills in by identity.
                    pending_images[stamp] = img
                    if len(pending_images) > 8:
                        pending_images.pop(min(pending_images))
                pairs = sync.push_image(stamp, img)
            else:
                pts, inten, keep = rm.cloud_xyz(msg)
                cloud = LidarCloud(
                    stamp_ns=stamp,
                    points=pts,
                    frame_id=self._lidar_frame or msg.header.frame_id,
                    intensity=inten,
                    times=rm.point_times(msg, keep, stamp),
                )
                pairs = sync.push_cloud(stamp, cloud)
            for image, cloud in pairs:
                yield make_frame(image, cloud)
        for image, cloud in sync.flush():
            yield make_frame(image, cloud)

    def __iter__(self) -> Iterator[SensorFrame]:
        return self.frames()


def _open_reader(path: Path, dataset: RosbagDataset):
    """`AnyReader` on the bag, or, where its index does not read (a truncated or damaged file),
    `salvage.SalvageReader` walking it front to back (`dataset.damage` says so)."""
    from explorer.datasets.salvage import SalvageError, salvage_reader

    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
        return reader
    except Exception as exc:  # noqa: BLE001 - rosbags', sqlite's and the decompressors' errors alike
        opened = exc
    try:
        salvaged = salvage_reader(path)
    except (SalvageError, OSError):
        raise opened from None
    if not salvaged.connections:
        raise opened
    dataset.damage = f"{path.name} is damaged: " + (salvaged.damage or f"its index does not read ({opened})")
    return salvaged


def bag_summary(path: Path | str) -> list[dict]:
    """Per topic: name, type, message count, mean rate (Hz) from header/log stamps."""
    path = Path(path)
    out = []
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        stamps: dict[str, list[int]] = {c.topic: [] for c in reader.connections}
        for conn, t, _ in reader.messages():
            stamps[conn.topic].append(t)
        for conn in sorted(reader.connections, key=lambda c: c.topic):
            s = np.sort(np.asarray(stamps[conn.topic], dtype=np.int64))
            rate = (s.size - 1) / ((s[-1] - s[0]) * 1e-9) if s.size > 1 and s[-1] > s[0] else 0.0
            out.append({"topic": conn.topic, "type": conn.msgtype, "count": int(s.size), "rate_hz": float(rate)})
    return out
