"""Static transform trees (odometry interpolation is explorer.track.pose.PoseBuffer). Pure numpy."""

from __future__ import annotations

import numpy as np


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
