"""Odometry pose at an arbitrary stamp: linear interpolation of translation, slerp of rotation.

A scan is stamped at its own time while odometry arrives at another rate, so the pose used to
move a scan into the world is interpolated between the two odometry samples that bracket the
scan's stamp. Stamps outside the buffered span are an error unless within `max_extrapolation_ns`
of an end, where the end pose is held (extrapolating a rotation is not worth the risk).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


class PoseError(ValueError):
    """A pose was asked for outside the odometry buffer, or a pose is malformed."""


def _check_pose(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise PoseError(f"pose must be a (4, 4) homogeneous transform, got shape {T.shape}")
    return T


def interpolate_pose(T_a: np.ndarray, T_b: np.ndarray, alpha: float) -> np.ndarray:
    """(4, 4) pose a fraction alpha in [0, 1] of the way from T_a to T_b (slerp + lerp)."""
    T_a, T_b = _check_pose(T_a), _check_pose(T_b)
    rots = Rotation.from_matrix(np.stack([T_a[:3, :3], T_b[:3, :3]]))
    out = np.eye(4)
    out[:3, :3] = Slerp([0.0, 1.0], rots)([alpha]).as_matrix()[0]
    out[:3, 3] = (1.0 - alpha) * T_a[:3, 3] + alpha * T_b[:3, 3]
    return out


@dataclass
class PoseBuffer:
    """Time-ordered odometry samples (stamp ns, T_world_base (4, 4) float64).

    `at(t_ns)` interpolates; `append` keeps at most `max_samples` newest samples.
    """

    max_extrapolation_ns: int = 0
    max_samples: int = 100_000
    _stamps: list[int] = field(default_factory=list)
    _poses: list[np.ndarray] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self._stamps)

    def span(self) -> tuple[int, int] | None:
        """(first, last) stamp ns held, None when empty."""
        return (self._stamps[0], self._stamps[-1]) if self._stamps else None

    def append(self, stamp_ns: int, T_world_base: np.ndarray) -> None:
        T = _check_pose(T_world_base)
        if self._stamps and stamp_ns <= self._stamps[-1]:
            raise PoseError(f"odometry stamp {stamp_ns} does not increase (last {self._stamps[-1]})")
        self._stamps.append(int(stamp_ns))
        self._poses.append(T)
        if len(self._stamps) > self.max_samples:
            del self._stamps[0], self._poses[0]

    def at(self, t_ns: int) -> np.ndarray:
        """T_world_base (4, 4) at t_ns."""
        if not self._stamps:
            raise PoseError("no odometry received yet")
        first, last = self._stamps[0], self._stamps[-1]
        if t_ns < first - self.max_extrapolation_ns or t_ns > last + self.max_extrapolation_ns:
            raise PoseError(
                f"stamp {t_ns} outside the odometry span [{first}, {last}] (+/- {self.max_extrapolation_ns} ns)"
            )
        if t_ns <= first:
            return self._poses[0].copy()
        if t_ns >= last:
            return self._poses[-1].copy()
        i = bisect.bisect_right(self._stamps, t_ns)
        t0, t1 = self._stamps[i - 1], self._stamps[i]
        return interpolate_pose(self._poses[i - 1], self._poses[i], (t_ns - t0) / (t1 - t0))
