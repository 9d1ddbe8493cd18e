"""Which frames the segmenter sees on a live robot, and how late the map is.

The segmenter (CLIPSeg: 0.4-1.6 s per frame on a 2-core CPU) is slower than the camera
(10 Hz), so online not every frame can be segmented. Perceive keeps the newest frames in a
short bounded buffer and hands a frame to the segmenter (its own thread) only if it is a
*keyframe* — the robot moved `keyframe_distance_m`, turned `keyframe_rotation_deg` or
`keyframe_max_interval_s` passed since the last keyframe — and the segmenter is free; every
other frame goes on as geometry only while a segmentation runs (the map node still gets every
scan for the point-cloud map). Pure logic on poses and stamps, no I/O.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

NOT_KEYFRAME = "not_keyframe"  # too close in distance, angle and time to the last keyframe
SEGMENTER_BUSY = "segmenter_busy"  # a keyframe came while the segmenter was still on an earlier one
SEGMENTATION_LATE = "segmentation_late"  # segmented too slowly: it went out as geometry, its labels dropped
OVERFLOW = "overflow"  # the input buffer was full: the frame was dropped entirely


@dataclass
class KeyframePolicy:
    """Keyframe selection by motion and time since the last keyframe.

    distance_m: translation (metres) of the LiDAR; rotation_deg: rotation angle of the
    LiDAR's orientation (degrees); max_interval_s: sensor time (seconds). The first frame is
    always a keyframe. A threshold of 0 makes every frame qualify on that criterion."""

    distance_m: float
    rotation_deg: float
    max_interval_s: float
    _last_T: np.ndarray | None = None
    _last_stamp_ns: int = 0

    def qualifies(self, stamp_ns: int, T_world_lidar: np.ndarray) -> bool:
        """Would this frame (4x4 world-from-LiDAR pose at its stamp) be a keyframe now?"""
        if self._last_T is None:
            return True
        T = np.asarray(T_world_lidar, dtype=np.float64)
        moved = float(np.linalg.norm(T[:3, 3] - self._last_T[:3, 3]))
        relative = self._last_T[:3, :3].T @ T[:3, :3]
        angle = float(np.degrees(np.arccos(np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0))))
        elapsed = (stamp_ns - self._last_stamp_ns) * 1e-9
        return moved >= self.distance_m or angle >= self.rotation_deg or elapsed >= self.max_interval_s

    def take(self, stamp_ns: int, T_world_lidar: np.ndarray) -> None:
        """Record that this frame was segmented: the next keyframe is measured from it."""
        self._last_T = np.asarray(T_world_lidar, dtype=np.float64).copy()
        self._last_stamp_ns = int(stamp_ns)


@dataclass
class LatencyWindow:
    """The last `size` latencies (seconds) for p50/p95, plus the count and the maximum ever."""

    size: int = 1000
    count: int = 0
    max_s: float = 0.0
    _recent: deque = field(default_factory=deque)

    def add(self, seconds: float) -> None:
        self._recent.append(float(seconds))
        while len(self._recent) > self.size:
            self._recent.popleft()
        self.count += 1
        self.max_s = max(self.max_s, float(seconds))

    def quantile(self, q: float) -> float:
        return float(np.quantile(np.fromiter(self._recent, float), q)) if self._recent else float("nan")

    def as_dict(self) -> dict[str, float]:
        return {
            "n": self.count,
            "p50_s": round(self.quantile(0.5), 4),
            "p95_s": round(self.quantile(0.95), 4),
            "max_s": round(self.max_s, 4),
        }
