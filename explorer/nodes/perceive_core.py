"""The perceive node's core, with no Zenoh in it: a perceived scan in, its two messages out.

`PerceiveCore.scan_out(scan, segmented)` numbers the scans it sends (the envelope's seq: only
scans sent are numbered, so a frame perception refused is no gap for the map node) and returns
one `Odometry` (the LiDAR's pose at the scan's stamp, frame `map` -> `lidar`) and one
`AugmentedCloud` (the whole scan in the LiDAR frame, metres, with semantics where it projected)
to put on `odom` and `cloud`, in that order. It counts segmented and geometry-only scans, the
live policy's reasons for not segmenting a frame, and the latencies, and reports them as a typed
`PerceiveStatus` (`status()`). The input threads, the scan archive and the puts are the shell's
(`explorer.nodes.perceive`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from explorer.keyframes import NOT_KEYFRAME, OVERFLOW, SEGMENTATION_LATE, SEGMENTER_BUSY, LatencyWindow
from explorer.nodes.outputs import Put
from explorer.pipeline import PerceivedScan
from explorer.status import NodeStats, PerceiveStatus
from schema.messages import AugmentedCloud, Odometry


def scan_messages(scan: PerceivedScan, prompts: list[str], segmenter: str = "") -> tuple[AugmentedCloud, Odometry]:
    """One perceived scan as its two messages; `segmenter` names what made its labels."""
    c = scan.cloud
    cloud = AugmentedCloud(
        stamp_ns=scan.stamp_ns,
        frame_id="lidar",
        prompts=prompts,
        segmenter=segmenter,
        xyz=np.stack([c["x"], c["y"], c["z"]], axis=1),
        confidence=c["c"],
        label=c["L"],
        instance=c["S"],
        rgb=c["rgb"],
        in_image=scan.in_image,
    )
    T = scan.T_world_lidar
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    odom = Odometry(
        stamp_ns=scan.stamp_ns,
        frame_id="map",
        child_frame_id="lidar",
        position=T[:3, 3],
        orientation_xyzw=q / np.linalg.norm(q),
    )
    return cloud, odom


# A scan no image paired with (the camera slower than the LiDAR): sent as geometry only, in
# both policies, unless `locate.unpaired_scans: drop` left it out of the replay.
NO_IMAGE = "no_image"
NOT_SEGMENTED = (NOT_KEYFRAME, SEGMENTER_BUSY, SEGMENTATION_LATE, NO_IMAGE)


class PerceiveCore:
    """`online`: the live policy runs (keyframes segmented), else every frame is segmented;
    `prompts` and `segmenter` (its description) go into every cloud."""

    def __init__(self, online: bool, prompts: list[str], segmenter: str):
        self.online = online
        self.prompts = list(prompts)
        self.segmenter = segmenter
        self.stats = NodeStats("perceive")
        # segmented / geometry_only: scans sent; the others: frames not segmented, by reason (the
        # live policy's, and no_image)
        self.counts: dict[str, int] = {"segmented": 0, "geometry_only": 0, **dict.fromkeys(NOT_SEGMENTED, 0)}
        self.latency = LatencyWindow()  # arrival at perceive -> scan put, seconds
        self.segment_time = LatencyWindow()  # one keyframe's See + Locate (perception.perceive), seconds
        self.next_seq = 0
        self.last_sent, self.last_stamp = -1, -1  # seq and stamp of the last scan sent (-1: none)

    def scan_out(self, scan: PerceivedScan, segmented: bool) -> list[Put]:
        """The messages of one scan to send, with its seq (odometry first: the map node pairs
        the two by stamp, and a cloud without its pose waits)."""
        self.counts["segmented" if segmented else "geometry_only"] += 1
        cloud, odom = scan_messages(scan, self.prompts, self.segmenter)
        seq = self.next_seq
        self.next_seq += 1
        self.last_sent, self.last_stamp = seq, scan.stamp_ns
        return [Put("odom", odom, seq), Put("cloud", cloud, seq)]

    def sent(self, seconds_since_arrival: float) -> None:
        """A scan's messages are out, this long after its frame arrived."""
        self.latency.add(seconds_since_arrival)

    def status(self, buffered: int = 0, waiting: int = 0) -> PerceiveStatus:
        """The typed status (`buffered`: frames in the input buffer; `waiting`: scans waiting
        behind a keyframe being segmented; both the shell's)."""
        return self.stats.status(
            PerceiveStatus,
            policy="live" if self.online else "every_frame",
            segmented=self.counts["segmented"],
            geometry_only=self.counts["geometry_only"],
            not_segmented={reason: self.counts[reason] for reason in NOT_SEGMENTED},
            dropped={OVERFLOW: self.stats.errors.get(f"frames_{OVERFLOW}", 0)},
            buffered=buffered,
            waiting=waiting,
            latency_to_put=self.latency.as_dict(),
            segment_s=self.segment_time.as_dict(),
        )
