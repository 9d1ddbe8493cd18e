"""One way for every command that takes `--input` to open a recording of any format
(`explorer.datasets.detect`): rosbag2 (MCAP, sqlite3), ROS 1 `.bag`, KITTI odometry sequences,
raw drives and object frames, the PJLab calibration layout.

Every recording it returns has what a driver uses: `frames()` (SensorFrames in time order, up
to any damage; `frames(unpaired=True)` as RosbagDataset takes it), `has_odometry`, `damage` (None, or one line saying where the reading stopped), `sync_stats`
(the camera-LiDAR pairing's counts, or None), `pose_source` (where the frames' world poses come
from, or None) and `no_pose_reason`, `describe()` (lines for `explorer bag-info`), and it is a
context manager.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from explorer.datasets.detect import DetectedInput, detect_input
from explorer.frames import SensorFrame

if TYPE_CHECKING:
    from explorer.config import MissionConfig


class PjlabRecording:
    """The PJLab SensorsCalibration layout as a one-frame recording (`pjlab.load_pjlab`); no pose."""

    kind = "PJLab calibration layout"
    sync_stats = None
    pose_source = None
    no_pose_reason = "the PJLab calibration layout is one scan and one image, without a pose"
    pose_fix = ""

    def __init__(self, folder: Path | str):
        self.folder = Path(folder)
        self.damage: str | None = None
        self.frames_read = 0
        names = sorted(p.name for p in self.folder.iterdir())
        self.found = [
            "files: " + ", ".join(n for n in names if n.endswith((".json", ".pcd", ".png", ".jpg"))),
            "frames: 1 (stamp 0)",
            "poses: none",
        ]

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    def close(self) -> None:
        pass

    has_odometry = False

    def frames(self, unpaired: bool = False) -> Iterator[SensorFrame]:
        """The one frame (`unpaired`, as RosbagDataset takes it, changes nothing: it has its image)."""
        from explorer.datasets.pjlab import PjlabError, load_pjlab

        try:
            frame = load_pjlab(self.folder)
        except (PjlabError, OSError, ValueError, RuntimeError) as exc:  # Open3D raises RuntimeError on a bad PCD
            self.damage = f"PJLab frame is damaged: {exc}"
            return
        self.frames_read = 1
        yield frame

    def __iter__(self) -> Iterator[SensorFrame]:
        return self.frames()

    def describe(self) -> list[str]:
        return self.found


def open_recording(path: Path | str, config: MissionConfig, detected: DetectedInput | None = None):
    """The recording at `path` (any format `detect_input` knows), opened with the mission's `bag`
    topics and pairing tolerance where it is a bag."""
    detected = detected or detect_input(path)
    if detected.kind in ("rosbag2", "ros1"):
        from explorer.datasets.rosbag import open_recording as open_bag

        dataset = open_bag(detected.path, config)
        dataset.kind = detected.name
        return dataset
    from explorer.datasets import kitti_sequence as ks

    opener = {
        "kitti_odometry": ks.KittiOdometrySequence,
        "kitti_raw": ks.KittiRawDrive,
        "kitti_object": ks.KittiObjectFrames,
        "pjlab": PjlabRecording,
    }[detected.kind]
    return opener(detected.path)


def pose_source(dataset) -> str | None:
    """Where a recording's frames get their world pose (None: nowhere)."""
    if hasattr(dataset, "pose_source"):
        return dataset.pose_source
    odom = dataset.topics.odom  # a RosbagDataset
    return f"odometry topic {odom}" if odom else None


def no_pose_reason(dataset) -> str:
    """Why a recording's frames have no pose, one clause."""
    if hasattr(dataset, "no_pose_reason"):
        return dataset.no_pose_reason
    odom = dataset.topics.odom
    if odom is None:
        return "the bag has no nav_msgs/Odometry topic (bag.odom)"
    buffer = dataset.pose_buffer()
    span = buffer.span() if buffer is not None else None
    if span is None:
        return f"its odometry topic {odom} has no message"
    first, last = (f"{t * 1e-9:.3f}" for t in span)
    return f"the odometry on {odom} spans {first} to {last} s and no scan's stamp falls inside it (another clock?)"


def pose_fix(dataset) -> str:
    """How to give this format's frames poses in the data itself ("" where it has no way)."""
    if dataset is None:
        return ""
    if hasattr(dataset, "pose_fix"):
        return dataset.pose_fix
    return "record a nav_msgs/Odometry topic (several: name one with --set bag.odom=TOPIC)"


def describe(dataset) -> list[str]:
    """What a recording holds and which of its streams a run uses, one line each."""
    if hasattr(dataset, "describe"):
        return list(dataset.describe())
    t = dataset.topics
    lines = [
        f"image: {t.image} ({dataset.topic_types[t.image]}, {dataset.camera.width}x{dataset.camera.height}, "
        f"{dataset.camera.distortion_model})",
        f"camera_info: {t.camera_info}",
        f"cloud: {t.cloud}",
        f"poses: odometry topic {t.odom}" if t.odom else "poses: none (no nav_msgs/Odometry topic)",
        f"extrinsics: {t.tf_static} "
        + (f"({len(dataset.tf.frames)} frames: {', '.join(dataset.tf.frames)})" if dataset.tf.frames else "(absent)"),
    ]
    if t.labels:
        lines.append(f"labels: {t.labels} (ground truth, for the oracle segmenter)")
    return lines


def _topic_table(path: Path) -> tuple[list[str], str | None]:
    """The bag's topics (type, count, mean rate) as table lines, read up to any damage."""
    import numpy as np

    from explorer.datasets.rosbag import _open_reader

    class _Holder:
        damage: str | None = None

    holder = _Holder()
    reader = _open_reader(path, holder)  # type: ignore[arg-type]
    stamps: dict[str, list[int]] = {c.topic: [] for c in reader.connections}
    types = {c.topic: c.msgtype for c in reader.connections}
    damage = holder.damage
    try:
        messages = iter(reader.messages(connections=reader.connections))
        while True:
            try:
                conn, t, _ = next(messages)
            except StopIteration:
                break
            except Exception as exc:  # noqa: BLE001 - reading the file's bytes only
                damage = damage or f"{path.name} is damaged: {type(exc).__name__}: {exc}"
                break
            stamps[conn.topic].append(t)
        damage = damage or (f"{path.name} is damaged: {reader.damage}" if getattr(reader, "damage", None) else None)
    finally:
        reader.close()
    width = max((len(t) for t in stamps), default=5)
    lines = [f"{'topic':<{width}}  {'type':<32} {'count':>7} {'rate_hz':>8}"]
    for topic in sorted(stamps):
        s = np.sort(np.asarray(stamps[topic], dtype=np.int64))
        rate = (s.size - 1) / ((s[-1] - s[0]) * 1e-9) if s.size > 1 and s[-1] > s[0] else 0.0
        lines.append(f"{topic:<{width}}  {types[topic]:<32} {s.size:>7} {rate:>8.2f}")
    return lines, damage


def _uses(dataset, config: MissionConfig) -> str:
    """Which scans a run maps and where their poses come from, as `--odometry`
    (`odometry.source`) chooses on this recording (explorer/track/lidar_odometry.py)."""
    from explorer.track.lidar_odometry import OdometryError, choose_source

    scans = (
        "every paired camera + LiDAR frame"
        if config.locate.unpaired_scans == "drop"
        else "every scan, labelled where a camera image pairs with it"
    )
    source = pose_source(dataset)
    try:
        chosen, _ = choose_source(config.odometry.source, source is not None)
    except OdometryError as exc:
        return f"{scans}; no pose: {exc}"
    if chosen == "topic":
        return f"{scans}, posed by {source}"
    if chosen == "none":
        return f"{scans}, every scan at the origin (--odometry none)"
    why = (
        f"its own poses not used (--odometry lidar), {source}"
        if source
        else f"the recording has no pose ({no_pose_reason(dataset)})"
    )
    return f"{scans}, posed by LiDAR odometry (KISS-ICP): {why}"


def info_lines(path: Path | str, config: MissionConfig) -> tuple[list[str], str | None]:
    """`explorer bag-info`: what the recording at `path` holds and which streams a run uses, as
    lines, and the damage found reading it (None when it read to the end). A bag's topic table
    comes first, then a blank line, then `format:` and one line per stream."""
    detected = detect_input(path)
    lines: list[str] = []
    damage = None
    if detected.kind in ("rosbag2", "ros1"):
        lines, damage = _topic_table(detected.path)
        lines.append("")
    lines.append(f"format: {detected.name} at {detected.path}")
    if detected.truth is not None:
        lines.append(f"ground truth: {detected.truth} (the oracle segmenter can run)")
    try:
        dataset = open_recording(detected.path, config, detected)
    except ValueError as exc:  # several topics of one role, no camera_info, ...: what to name
        lines.append(f"streams: not usable as they are: {' '.join(str(exc).split())}")
        return lines, damage
    with dataset:
        lines += [f"  {line}" for line in describe(dataset)]
        lines.append(f"uses: {_uses(dataset, config)}")
        if hasattr(dataset, "check"):  # KITTI: every file looked at, none decoded (a sequence is GBs)
            lines.append(f"frames: {dataset.check()} whole (scan sizes and images checked, not decoded)")
        elif detected.kind not in ("rosbag2", "ros1"):
            lines.append(f"frames: {sum(1 for _ in dataset.frames())} read")
        damage = damage or dataset.damage
    return lines, damage
