"""What `pipeline.Mapping` keeps for the paper's Fig. 5, bounded whatever the mission's length:
the confidence counts of Fig. 5a and the condensation trace of Fig. 5b. Beside the pipeline
(which fills them every scan) rather than in `explorer.evaluate` (which scores a finished run
and reads them): the runtime never imports the scoring.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class MapStatsError(ValueError):
    """Counts or a trace of the wrong shape."""


# Fig. 5a is kept as fixed-size counts, not samples: CONFIDENCE_BINS equal bins over [0, 1] per
# (rock, mineral), fine enough to be summed into any histogram whose bin count divides it.
CONFIDENCE_BINS = 1000


def confidence_counts(confidence: np.ndarray, is_mineral: np.ndarray) -> np.ndarray:
    """(N,) c in [0, 1] and (N,) bool -> (CONFIDENCE_BINS, 2) int64 counts; column 0 rock,
    column 1 mineral. Bin b holds b/B <= c < (b+1)/B (c = 1 in the last bin)."""
    c = np.asarray(confidence, dtype=np.float64).reshape(-1)
    m = np.asarray(is_mineral, dtype=bool).reshape(-1)
    if c.shape != m.shape:
        raise MapStatsError(f"confidence {c.shape} and is_mineral {m.shape} differ in shape")
    b = np.clip(np.floor(c * CONFIDENCE_BINS), 0, CONFIDENCE_BINS - 1).astype(np.int64)
    return np.bincount(b + CONFIDENCE_BINS * m, minlength=2 * CONFIDENCE_BINS).reshape(2, CONFIDENCE_BINS).T.copy()


def histogram_from_counts(counts: np.ndarray, tau: float, bins: int = 50) -> dict[str, Any]:
    """Fig. 5a from `confidence_counts` (summed over frames): the `confidence_histogram` dict
    with `bins` bins (must divide CONFIDENCE_BINS)."""
    counts = np.asarray(counts, np.int64)
    if counts.shape != (CONFIDENCE_BINS, 2) or CONFIDENCE_BINS % bins:
        raise MapStatsError(
            f"counts must be ({CONFIDENCE_BINS}, 2) and bins divide {CONFIDENCE_BINS}, got {counts.shape}, {bins}"
        )
    coarse = counts.reshape(bins, CONFIDENCE_BINS // bins, 2).sum(axis=1)
    return {
        "bin_edges": np.linspace(0.0, 1.0, bins + 1),
        "mineral": coarse[:, 1],
        "rock": coarse[:, 0],
        "tau": float(tau),
    }


@dataclass
class CondensationTrace:
    """Fig. 5b: per frame, the raw mineral points seen so far, persistent deposits (boxes) and
    polygons. Append once per frame.

    Bounded: at most `capacity` rows. Rows are kept on a stride of frames (frame % stride == 0)
    plus always the latest row; when the rows fill up, every other stride row is dropped and
    the stride doubles. A 30-minute mission at 10 Hz (18,000 scans) keeps <= 2,048 rows spread
    evenly over the whole mission, the same for any length."""

    frame: list[int] = field(default_factory=list)
    raw_mineral_points: list[int] = field(default_factory=list)
    deposits: list[int] = field(default_factory=list)
    polygons: list[int] = field(default_factory=list)
    stride: int = 1
    capacity: int = 2048

    COLUMNS = ("frame", "raw_mineral_points", "deposits", "polygons")

    def __post_init__(self) -> None:
        if self.capacity < 4 or self.stride < 1:
            raise MapStatsError(f"trace capacity must be >= 4 and stride >= 1, got {self.capacity}, {self.stride}")

    def append(self, frame: int, raw_mineral_points: int, deposits: int, polygons: int) -> None:
        if self.frame and self.frame[-1] % self.stride != 0:
            for k in self.COLUMNS:  # the latest row was kept only for being the latest
                getattr(self, k).pop()
        self.frame.append(int(frame))
        self.raw_mineral_points.append(int(raw_mineral_points))
        self.deposits.append(int(deposits))
        self.polygons.append(int(polygons))
        if len(self.frame) > self.capacity:
            self.stride *= 2
            keep = [i for i, f in enumerate(self.frame) if f % self.stride == 0 or i == len(self.frame) - 1]
            for k in self.COLUMNS:
                column = getattr(self, k)
                setattr(self, k, [column[i] for i in keep])

    def __len__(self) -> int:
        return len(self.frame)

    def as_arrays(self) -> dict[str, np.ndarray]:
        """The rows as (n,) int64 columns (frame, raw_mineral_points, deposits, polygons)."""
        return {k: np.asarray(getattr(self, k), np.int64) for k in self.COLUMNS}

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything to restore it: the columns plus (stride, capacity)."""
        return {**self.as_arrays(), "stride": np.array([self.stride, self.capacity], np.int64)}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> CondensationTrace:
        stride, capacity = (int(v) for v in arrays["stride"]) if "stride" in arrays else (1, 2048)
        return cls(*(np.asarray(arrays[k]).tolist() for k in cls.COLUMNS), stride=stride, capacity=capacity)
