"""LiDAR odometry from KISS-ICP, and the choice of where each scan's pose comes from.

A recording without an odometry topic (most public datasets, many robots' raw bags) still maps:
`LidarOdometry` registers every scan to a local map of the scans before it with KISS-ICP
(PRBonn/kiss-icp, Vizzo et al., RA-L 2023: point-to-point ICP on a voxel hash map, an adaptive
correspondence threshold and a constant-velocity prediction). A scan that carries per-point
times is deskewed first with the motion of the previous scan interval, as KISS-ICP does, to the
time of its latest point; the deskewed points are what the map receives, with that pose.

`choose_source` settles `odometry.source` (auto, topic, lidar, none) against what the recording
has; `with_odometry` puts the chosen poses on a stream of `SensorFrame`s. Re-localisation on
revisits (`explorer.track.relocalise`) then corrects these poses like any other odometry.

Pure: numpy arrays and KISS-ICP's C++ core in memory, no files. KISS-ICP is imported when a
`LidarOdometry` is made, so the rest of the project does not load it.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from explorer.config import MissionConfig, OdometryConfig
from explorer.frames import SensorFrame

# A scan with fewer registrable points than this is not registered (KISS-ICP needs a few
# hundred to constrain six degrees of freedom; an empty one would crash its solver).
MIN_SCAN_POINTS = 100


class OdometryError(ValueError):
    """The odometry asked for cannot be had from this recording (e.g. `topic` without one)."""


class LidarOdometryError(ValueError):
    """One scan could not be registered (too few points); the odometry's state is unchanged."""


@dataclass
class LidarPose:
    """One registered scan. T_world_lidar: (4, 4) float64, world = the base frame at the first
    scan. points: (N, 3) float32 lidar frame, the scan's points in input order (deskewed to the
    time of its latest point when `deskewed`). offset_ns: the pose's time after the scan's stamp
    (its latest point's time when deskewed, else 0)."""

    T_world_lidar: np.ndarray
    points: np.ndarray
    deskewed: bool
    offset_ns: int = 0


class LidarOdometry:
    """KISS-ICP over a stream of scans, in time order.

    config: the `odometry` section (KISS-ICP's parameters). T_world_lidar0: (4, 4) pose of the
    first scan in the world (the LiDAR's mounting on the base, so that the world is the base
    frame at the start, z up like an odometry topic's frame); identity when None."""

    def __init__(self, config: OdometryConfig, T_world_lidar0: np.ndarray | None = None):
        from kiss_icp.config import KISSConfig
        from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig
        from kiss_icp.kiss_icp import KissICP
        from kiss_icp.preprocess import Preprocessor

        self.config = config
        self.T_world_lidar0 = np.eye(4) if T_world_lidar0 is None else np.asarray(T_world_lidar0, np.float64)
        voxel = config.voxel_m if config.voxel_m is not None else config.max_range_m / 100.0
        kiss_config = KISSConfig(
            data=DataConfig(max_range=config.max_range_m, min_range=config.min_range_m, deskew=False),
            mapping=MappingConfig(voxel_size=voxel, max_points_per_voxel=config.max_points_per_voxel),
            registration=RegistrationConfig(
                max_num_iterations=config.max_iterations,
                convergence_criterion=config.convergence,
                max_num_threads=config.threads,
            ),
            adaptive_threshold=AdaptiveThresholdConfig(
                fixed_threshold=config.fixed_threshold_m,
                initial_threshold=config.initial_threshold_m,
                min_motion_th=config.min_motion_m,
            ),
        )
        self._kiss = KissICP(kiss_config)
        # KISS-ICP deskews and crops to the range limits in one call, which drops points: the map
        # needs every point of the scan in order (its intensities, labels and image projection
        # are per point), so the whole scan is deskewed here without cropping, and KISS-ICP's own
        # preprocessor (deskew off) only crops what it registers.
        self._deskewer = Preprocessor(max_range=np.inf, min_range=-1.0, deskew=True, max_num_threads=config.threads)
        self.scans = 0
        self.deskewed_scans = 0

    def register(self, points: np.ndarray, times_s: np.ndarray | None = None) -> LidarPose:
        """points: (N, 3) finite, lidar frame, metres. times_s: (N,) per-point times (seconds
        after the scan's stamp) or None. Raises LidarOdometryError for a scan it cannot use."""
        xyz = np.asarray(points, np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise LidarOdometryError(f"points must be (N, 3), got {xyz.shape}")
        if not np.all(np.isfinite(xyz)):
            raise LidarOdometryError("points must be finite")
        ranges = np.linalg.norm(xyz, axis=1)
        usable = int(np.count_nonzero((ranges < self.config.max_range_m) & (ranges > self.config.min_range_m)))
        if usable < MIN_SCAN_POINTS:
            raise LidarOdometryError(f"{usable} points within range, at least {MIN_SCAN_POINTS} needed")
        deskew = (
            self.config.deskew
            and times_s is not None
            and np.shape(times_s) == (len(xyz),)
            and bool(np.all(np.isfinite(times_s)))
            and float(np.ptp(times_s)) > 0.0
        )
        offset_ns = 0
        if deskew:
            times = np.asarray(times_s, np.float64)
            xyz = self._deskewer.preprocess(xyz, times, self._kiss.last_delta)
            offset_ns = int(round(float(times.max()) * 1e9))
            self.deskewed_scans += 1
        self._kiss.register_frame(xyz, np.zeros(0))
        self.scans += 1
        return LidarPose(
            T_world_lidar=self.T_world_lidar0 @ self._kiss.last_pose,
            points=xyz.astype(np.float32),
            deskewed=deskew,
            offset_ns=offset_ns,
        )


def choose_source(requested: str, has_topic: bool) -> tuple[str, str]:
    """(source, why) for `odometry.source` = requested on a recording that has an odometry
    topic or not. Raises OdometryError for `topic` without one."""
    if requested == "auto":
        if has_topic:
            return "topic", "the recording's own (its odometry topic, or a KITTI sequence's poses or oxts)"
        return "lidar", "LiDAR odometry (KISS-ICP): the recording has no odometry topic"
    if requested == "topic":
        if not has_topic:
            raise OdometryError(
                "--odometry topic: the recording has no odometry topic (nav_msgs/Odometry); "
                "use --odometry lidar (KISS-ICP on the scans)"
            )
        return "topic", "the recording's own (its odometry topic or poses, --odometry topic)"
    if requested == "lidar":
        return "lidar", "LiDAR odometry (KISS-ICP, --odometry lidar)"
    if requested == "none":
        return "none", "none: every scan at the origin, a static sensor (--odometry none)"
    raise OdometryError(f"unknown odometry source {requested!r}: auto, topic, lidar or none")


@dataclass
class OdometryCounts:
    """What the stream did: scans given a LiDAR-odometry pose, deskewed, refused."""

    registered: int = 0
    deskewed: int = 0
    refused: int = 0


def with_odometry(
    frames: Iterable[SensorFrame],
    source: str,
    config: OdometryConfig,
    T_base_lidar_of: Callable[[str], np.ndarray | None] | None = None,
    counts: OdometryCounts | None = None,
) -> Iterator[SensorFrame]:
    """The frames with their poses from `source` (as `choose_source` gave it). topic: as they
    come; lidar: KISS-ICP's (each frame's cloud replaced by its deskewed points); none: every
    scan at the LiDAR's mounting. T_base_lidar_of(lidar frame id) gives that mounting on the
    robot's base (4, 4), so the world is the base frame at the first scan; identity when it or
    its answer is None. Frames must come in scan order, every scan (paired with an image or
    not), so the odometry sees the whole motion. A scan LiDAR odometry refuses keeps no pose
    (the pipeline counts it as a frame without one)."""
    counts = counts if counts is not None else OdometryCounts()
    if source == "topic":
        yield from frames
        return
    if source not in ("none", "lidar"):
        raise OdometryError(f"unknown odometry source {source!r}")
    odometry: LidarOdometry | None = None
    T0: np.ndarray | None = None
    for frame in frames:
        if T0 is None:
            mounting = T_base_lidar_of(frame.cloud.frame_id) if T_base_lidar_of is not None else None
            T0 = np.eye(4) if mounting is None else np.asarray(mounting, np.float64)
            odometry = LidarOdometry(config, T0) if source == "lidar" else None
        if odometry is None:
            yield replace(frame, T_world_lidar=T0.copy())
            continue
        try:
            pose = odometry.register(frame.cloud.points, getattr(frame.cloud, "times", None))
        except LidarOdometryError:
            counts.refused += 1
            yield replace(frame, T_world_lidar=None)
            continue
        counts.registered += 1
        counts.deskewed += int(pose.deskewed)
        cloud = replace(frame.cloud, points=pose.points) if pose.deskewed else frame.cloud
        yield replace(frame, cloud=cloud, T_world_lidar=pose.T_world_lidar)


def odometry_frames(
    dataset, config: MissionConfig, say: Callable[[str], None]
) -> tuple[Iterator[SensorFrame], str, OdometryCounts]:
    """Every scan of an opened recording (a `RosbagDataset`, or any adapter with `frames(unpaired=)`
    and optionally `has_odometry` and `T_base_lidar(frame_id)`), posed by the source
    `config.odometry.source` chooses, which `say` is told in one line: (frames, source, counts).
    Scans no image pairs with come with image None. Raises OdometryError for `topic` without one."""
    has_topic = getattr(dataset, "has_odometry", None)
    if has_topic is None:
        has_topic = getattr(getattr(dataset, "topics", None), "odom", None) is not None
    source, why = choose_source(config.odometry.source, bool(has_topic))
    say(f"odometry: {why}")
    counts = OdometryCounts()
    # An adapter that yields every scan anyway (one scan per frame, e.g. single KITTI frames)
    # need not know the `unpaired` switch.
    takes_unpaired = "unpaired" in inspect.signature(dataset.frames).parameters
    scans = dataset.frames(unpaired=True) if takes_unpaired else dataset.frames()
    frames = with_odometry(scans, source, config.odometry, getattr(dataset, "T_base_lidar", None), counts)
    return frames, source, counts
