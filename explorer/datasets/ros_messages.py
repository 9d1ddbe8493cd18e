"""Decoding of ROS 2 sensor messages (as deserialised by rosbags) into numpy arrays and
explorer types. Pure functions, no bag access."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from explorer.camera import CameraModel


class MessageError(ValueError):
    """A message cannot be decoded (unknown encoding, missing field, bad sizes)."""


_IMAGE_CHANNELS = {
    "rgb8": 3,
    "bgr8": 3,
    "rgba8": 4,
    "bgra8": 4,
    "mono8": 1,
    "8UC1": 1,
    "8UC3": 3,
    "mono16": 1,
    "16UC1": 1,
    "32SC1": 1,
}
_IMAGE_DTYPE = {"mono16": "u2", "16UC1": "u2", "32SC1": "i4"}
_POINT_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
DISTORTION_ALIASES = {
    "plumb_bob": "plumb_bob",
    "rational_polynomial": "rational_polynomial",
    "equidistant": "equidistant",
    "fisheye": "equidistant",
    "": "none",
    "none": "none",
}


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def image_array(msg) -> np.ndarray:
    """sensor_msgs/Image -> (H, W) or (H, W, C) array in the message's own dtype and channel
    order (use `rgb_image` for RGB uint8)."""
    enc = msg.encoding
    if enc not in _IMAGE_CHANNELS:
        raise MessageError(f"unsupported image encoding {enc!r}; supported: {sorted(_IMAGE_CHANNELS)}")
    ch = _IMAGE_CHANNELS[enc]
    dt = np.dtype(_IMAGE_DTYPE.get(enc, "u1")).newbyteorder(">" if msg.is_bigendian else "<")
    raw = np.asarray(msg.data, dtype=np.uint8)
    row = msg.width * ch * dt.itemsize
    if msg.step < row or raw.size < msg.step * msg.height:
        raise MessageError(f"image {msg.width}x{msg.height} {enc}: step {msg.step} / {raw.size} bytes too small")
    rows = raw[: msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    arr = np.ascontiguousarray(rows).view(dt).reshape(msg.height, msg.width, ch)
    return arr[:, :, 0] if ch == 1 else arr


def rgb_image(msg) -> np.ndarray:
    """sensor_msgs/Image or CompressedImage -> (H, W, 3) uint8 RGB."""
    if hasattr(msg, "format") and not hasattr(msg, "encoding"):
        import cv2

        bgr = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise MessageError(f"cannot decode compressed image (format {msg.format!r})")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    arr = image_array(msg)
    enc = msg.encoding
    if enc in ("rgb8", "8UC3"):
        return arr
    if enc == "bgr8":
        return np.ascontiguousarray(arr[:, :, ::-1])
    if enc == "rgba8":
        return np.ascontiguousarray(arr[:, :, :3])
    if enc == "bgra8":
        return np.ascontiguousarray(arr[:, :, 2::-1])
    if arr.dtype != np.uint8:
        arr = (arr.astype(np.float64) * (255.0 / max(float(arr.max()), 1.0))).astype(np.uint8)
    return np.repeat(arr[:, :, None], 3, axis=2)


def label_image(msg) -> np.ndarray:
    """A ground-truth label image (mono8 / mono16 / 16UC1 / 32SC1) -> (H, W) int32 ids."""
    arr = image_array(msg)
    if arr.ndim != 2:
        raise MessageError(f"label image must have one channel, got encoding {msg.encoding!r}")
    return arr.astype(np.int32)


def camera_model(msg) -> CameraModel:
    """sensor_msgs/CameraInfo (ROS 2 or ROS 1) -> CameraModel (plumb_bob, rational_polynomial, equidistant)."""
    model = DISTORTION_ALIASES.get(msg.distortion_model)
    if model is None:
        raise MessageError(
            f"unsupported distortion_model {msg.distortion_model!r}; supported: {sorted(DISTORTION_ALIASES)}"
        )
    # ROS 2 names the arrays d, k; ROS 1 (a .bag read by rosbags) D, K.
    d = np.asarray(msg.d if hasattr(msg, "d") else msg.D, dtype=np.float64)
    if model == "plumb_bob" and d.size == 0:
        model = "none"
    K = np.asarray(msg.k if hasattr(msg, "k") else msg.K, dtype=np.float64).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise MessageError(f"CameraInfo has no intrinsics (K = {K.ravel().tolist()})")
    return CameraModel(width=int(msg.width), height=int(msg.height), K=K, distortion_model=model, distortion=d)


def cloud_fields(msg) -> np.ndarray:
    """sensor_msgs/PointCloud2 -> structured array (height*width,) with one field per PointField."""
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _POINT_DTYPES:
            raise MessageError(f"PointField {f.name!r}: unknown datatype {f.datatype}")
        base = np.dtype(_POINT_DTYPES[f.datatype]).newbyteorder(order)
        names.append(f.name)
        formats.append(base if f.count <= 1 else (base, (f.count,)))
        offsets.append(f.offset)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_step})
    n = msg.width * msg.height
    raw = np.asarray(msg.data, dtype=np.uint8)
    if msg.height > 1 and msg.row_step != msg.width * msg.point_step:
        raw = raw.reshape(msg.height, msg.row_step)[:, : msg.width * msg.point_step].reshape(-1)
    if raw.size < n * msg.point_step:
        raise MessageError(f"PointCloud2 holds {raw.size} bytes, needs {n * msg.point_step}")
    return np.frombuffer(raw[: n * msg.point_step].tobytes(), dtype=dtype, count=n)


def cloud_xyz(msg) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """PointCloud2 -> (points (N, 3) float32, intensity (N,) float32 or None, keep (M,) bool),
    non-finite points dropped; keep marks which of the message's M points were kept."""
    arr = cloud_fields(msg)
    for axis in "xyz":
        if axis not in arr.dtype.names:
            raise MessageError(f"PointCloud2 has no {axis!r} field (fields: {arr.dtype.names})")
    pts = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float32)
    keep = np.isfinite(pts).all(axis=1)
    inten = None
    for name in ("intensity", "reflectivity", "i"):
        if name in arr.dtype.names:
            inten = arr[name].astype(np.float32)[keep]
            break
    return pts[keep], inten, keep


def _rigid(q, t) -> np.ndarray:
    """Quaternion message (x, y, z, w) + vector message (x, y, z) -> (4, 4) float64."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [t.x, t.y, t.z]
    return T


def transform_matrix(tf) -> np.ndarray:
    """geometry_msgs/Transform -> (4, 4) float64."""
    return _rigid(tf.rotation, tf.translation)


def pose_matrix(pose) -> np.ndarray:
    """geometry_msgs/Pose -> (4, 4) float64."""
    return _rigid(pose.orientation, pose.position)


# Per-point time fields of common LiDAR drivers: Ouster `t` (uint32 ns after the scan's stamp),
# Velodyne `time` (float32 s after it), Hesai `timestamp` (float64 absolute s), Livox
# `offset_time` / `timestamp` (ns). The first one present is used.
POINT_TIME_FIELDS = ("t", "time", "timestamp", "time_stamp", "offset_time")


def point_times(msg, keep: np.ndarray, stamp_ns: int) -> np.ndarray | None:
    """PointCloud2 -> (K,) float64 seconds after stamp_ns of the kept points (keep from
    `cloud_xyz`), or None without a time field. Integer fields are nanoseconds, floats seconds;
    values beyond a day are absolute and made relative to the stamp."""
    arr = cloud_fields(msg)
    name = next((n for n in POINT_TIME_FIELDS if n in (arr.dtype.names or ())), None)
    if name is None:
        return None
    raw = arr[name][keep]
    seconds = raw.astype(np.float64) * (1e-9 if np.issubdtype(raw.dtype, np.integer) else 1.0)
    if seconds.size and float(np.nanmax(np.abs(seconds))) > 86400.0:
        seconds = seconds - stamp_ns * 1e-9
    return seconds
