"""Loader of the simulator's ground_truth.json (format in docs/simulator.md)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

GT_FORMAT = "explorer-sim-ground-truth"


class GroundTruthError(ValueError):
    """The file is not a simulator ground truth, or an entry is malformed."""


@dataclass
class GroundTruthDeposit:
    id: int
    mineral: str
    centroid: np.ndarray  # (3,) world metres
    normal: np.ndarray  # (3,) unit, pointing into the drift
    rectangle: np.ndarray  # (4, 3) corners of the minimum-area rectangle on the best plane, in order
    area_m2: float  # surface area of the deposit
    extra: dict = field(default_factory=dict)  # everything else in the entry (shape, visibility counts)


@dataclass
class GroundTruth:
    deposits: list[GroundTruthDeposit]
    classes: dict[int, str]  # deposit id -> mineral
    world: str
    seed: int
    frame_id: str
    raw: dict

    def by_id(self, deposit_id: int) -> GroundTruthDeposit:
        for d in self.deposits:
            if d.id == deposit_id:
                return d
        raise KeyError(f"no deposit {deposit_id}; ids: {[d.id for d in self.deposits]}")


def load_ground_truth(path: Path | str) -> GroundTruth:
    """path: ground_truth.json or the simulation output folder containing it."""
    p = Path(path)
    if p.is_dir():
        p = p / "ground_truth.json"
    try:
        raw = json.loads(p.read_text())
    except FileNotFoundError:
        raise GroundTruthError(f"{p} not found") from None
    except json.JSONDecodeError as exc:
        raise GroundTruthError(f"{p}: not JSON ({exc})") from None
    if raw.get("format") != GT_FORMAT:
        raise GroundTruthError(f"{p}: format {raw.get('format')!r}, expected {GT_FORMAT!r}")
    deposits = []
    for e in raw["deposits"]:
        try:
            rect = np.asarray(e["rectangle"], dtype=np.float64)
            if rect.shape != (4, 3):
                raise GroundTruthError(f"{p}: deposit {e.get('id')} rectangle has shape {rect.shape}, expected (4, 3)")
            extra = {
                k: v for k, v in e.items() if k not in ("id", "mineral", "centroid", "normal", "rectangle", "area_m2")
            }
            deposits.append(
                GroundTruthDeposit(
                    id=int(e["id"]),
                    mineral=str(e["mineral"]),
                    centroid=np.asarray(e["centroid"], dtype=np.float64),
                    normal=np.asarray(e["normal"], dtype=np.float64),
                    rectangle=rect,
                    area_m2=float(e["area_m2"]),
                    extra=extra,
                )
            )
        except KeyError as exc:
            raise GroundTruthError(f"{p}: deposit entry lacks {exc}") from None
    classes = {int(k): v for k, v in raw["classes"].items()}
    return GroundTruth(
        deposits=deposits,
        classes=classes,
        world=raw.get("world", ""),
        seed=int(raw.get("seed", -1)),
        frame_id=raw.get("frame_id", "world"),
        raw=raw,
    )
