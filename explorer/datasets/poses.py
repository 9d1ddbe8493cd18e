"""Pose interpolation and static transform trees. Pure numpy/scipy."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


class PoseInterpolator:
    """T(t) from timestamped poses: linear in translation, slerp in rotation.

    stamps_ns: (N,) int64 strictly increasing; poses: (N, 4, 4) float64. Queries outside
    [stamps[0] - tolerance, stamps[-1] + tolerance] return None; inside the tolerance they are
    clamped to the end pose.
    """

    def __init__(self, stamps_ns: np.ndarray, poses: np.ndarray, tolerance_ns: int = 0):
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        poses = np.asarray(poses, dtype=np.float64)
        if stamps.ndim != 1 or poses.shape != (stamps.size, 4, 4) or stamps.size == 0:
            raise ValueError(f"need N stamps and (N, 4, 4) poses, got {stamps.shape} and {poses.shape}")
        if np.any(np.diff(stamps) <= 0):
            raise ValueError("pose stamps must be strictly increasing")
        self.stamps = stamps
        self.poses = poses
        self.tolerance_ns = int(tolerance_ns)
        self._t = (stamps - stamps[0]).astype(np.float64) * 1e-9
        self._slerp = Slerp(self._t, Rotation.from_matrix(poses[:, :3, :3])) if stamps.size > 1 else None

    def __call__(self, stamp_ns: int) -> np.ndarray | None:
        s = int(stamp_ns)
        if s < self.stamps[0] - self.tolerance_ns or s > self.stamps[-1] + self.tolerance_ns:
            return None
        if self._slerp is None or s <= self.stamps[0]:
            return self.poses[0].copy()
        if s >= self.stamps[-1]:
            return self.poses[-1].copy()
        t = (s - self.stamps[0]) * 1e-9
        T = np.eye(4)
        T[:3, :3] = self._slerp([t]).as_matrix()[0]
        T[:3, 3] = [np.interp(t, self._t, self.poses[:, k, 3]) for k in range(3)]
        return T


class TransformTree:
    """Static transforms between named frames; `lookup(a, b)` returns T_a_b (maps b-frame
    points into frame a) by walking the tree in either direction."""

    def __init__(self) -> None:
        self.edges: dict[str, dict[str, np.ndarray]] = {}

    def add(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        T = np.asarray(T_parent_child, dtype=np.float64)
        self.edges.setdefault(parent, {})[child] = T
        self.edges.setdefault(child, {})[parent] = np.linalg.inv(T)

    @property
    def frames(self) -> list[str]:
        return sorted(self.edges)

    def lookup(self, target: str, source: str) -> np.ndarray:
        if target == source:
            return np.eye(4)
        # Breadth-first from target; path products accumulate T_target_frame.
        seen = {target: np.eye(4)}
        queue = [target]
        while queue:
            frame = queue.pop(0)
            for nxt, T in self.edges.get(frame, {}).items():
                if nxt not in seen:
                    seen[nxt] = seen[frame] @ T
                    if nxt == source:
                        return seen[nxt]
                    queue.append(nxt)
        raise KeyError(f"no transform between {target!r} and {source!r}; known frames: {self.frames}")
