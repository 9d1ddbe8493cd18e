"""A fleet Inspector registering an Explorer's map itself (docs/fleet.md, Frames).

An Explorer whose start was not surveyed cannot register its own map live (Explorers do not talk
to each other): its handover node publishes the alignment `refused` / `not_registered`. The fleet
Inspector is the one process that holds every Explorer's map, so it registers such an Explorer's
received map (its decoded tiles, odometry frame) to the reference Explorer's (mission frame) with
`explorer.fleet.align.register_maps`, and plans and publishes it by the result.

Pure, apart from `register`'s CPU: what to register (`registrations_due`), the registration of one
map pair (`register`) and the bundles as planned with the results applied (`apply_registrations`).
The fleet receiver (inspector_stub/fleet.py) runs `register` on its own thread and writes the
records into OUT/fleet.json.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from explorer.config import FleetRegisterConfig
from explorer.fleet.align import register_maps
from schema.messages import FrameAlignment, HandoverBundle

# The alignment reason a handover node gives a start that was not surveyed: the bundles this
# Inspector registers itself.
NOT_REGISTERED = "not_registered"
# Where a fleet Inspector keeps an Explorer's latest registration (under OUT/explorers/<explorer>/).
REGISTRATION_FILE = "registration.json"


@dataclass
class Registration:
    """One registration of `explorer`'s map to `reference_explorer`'s, made by Inspector `by`.

    status `registered` or `refused` (then `reason`, one of explorer.fleet.align.REFUSALS, and a
    sentence in `detail`); world_from_odom (4x4 nested lists, T_world_odom; the identity when
    refused); fitness, rmse_m (metres), overlap_points, constraint as `Alignment` has them;
    `tiles` and `reference_tiles`: tile key -> content hash of both maps as registered (what a
    later bundle is compared with); `seconds`: wall time the registration took; `attempts`:
    how many registrations of this Explorer this Inspector has made, this one included."""

    explorer: str
    reference_explorer: str
    status: str
    by: str
    world_from_odom: list[list[float]] = field(default_factory=lambda: np.eye(4).tolist())
    reason: str = ""
    detail: str = ""
    fitness: float = 0.0
    rmse_m: float = 0.0
    overlap_points: int = 0
    constraint: float = 0.0
    bundle_version: int = 0
    reference_version: int = 0
    seconds: float = 0.0
    attempts: int = 1  # registrations of this Explorer here so far, this one included
    tiles: dict[str, str] = field(default_factory=dict)
    reference_tiles: dict[str, str] = field(default_factory=dict)

    def to_json(self) -> bytes:
        """The whole record (tile lists included): OUT/explorers/<explorer>/registration.json."""
        return json.dumps(asdict(self), indent=1).encode()

    def summary(self) -> dict:
        """The record as OUT/fleet.json carries it (without the tile lists)."""
        out = asdict(self)
        out["tiles"], out["reference_tiles"] = len(self.tiles), len(self.reference_tiles)
        return out


def read_registration(path: Path) -> Registration | None:
    """A record `Registration.to_json` wrote; None when there is none or it does not read as one
    (then the Explorer is simply registered again)."""
    try:
        return Registration(**json.loads(path.read_text()))
    except (OSError, ValueError, TypeError):
        return None


def not_surveyed(bundle: HandoverBundle) -> bool:
    """Whether the bundle's Explorer says its start was not surveyed and nothing registered it."""
    a = bundle.alignment
    return a is not None and a.status == "refused" and a.reason == NOT_REGISTERED


def in_mission_frame(bundle: HandoverBundle) -> bool:
    """Whether the bundle may be a reference: surveyed (or no alignment: its frame is the mission's)."""
    return bundle.alignment is None or bundle.alignment.status == "surveyed"


def reference_for(bundles: Mapping[str, HandoverBundle], config: FleetRegisterConfig) -> str | None:
    """The Explorer to register to: the configured one when its bundle is in the mission frame,
    else (none configured) the lowest Explorer id whose bundle is; None when there is none."""
    if config.reference_explorer:
        b = bundles.get(config.reference_explorer)
        return config.reference_explorer if b is not None and in_mission_frame(b) else None
    return next((e for e in sorted(bundles) if in_mission_frame(bundles[e])), None)


def tile_hashes(bundle: HandoverBundle) -> dict[str, str]:
    return {t.tile_key: t.content_hash for t in bundle.tiles}


def tiles_changed(before: Mapping[str, str], now: Mapping[str, str]) -> int:
    """How many tiles are new, changed (another content hash) or gone between two maps."""
    return sum(before.get(k) != h for k, h in now.items()) + sum(k not in now for k in before)


def registrations_due(
    bundles: Mapping[str, HandoverBundle], done: Mapping[str, Registration], config: FleetRegisterConfig
) -> list[tuple[str, str]]:
    """(explorer, reference) of every not-surveyed Explorer to register now, in id order: never
    registered, registered to another reference, or `config.min_changed_tiles` or more of its or
    the reference's tiles changed since (`tiles_changed`). Empty when registration is off or no
    reference is in the mission frame."""
    if not config.enabled:
        return []
    reference = reference_for(bundles, config)
    if reference is None:
        return []
    due = []
    for explorer in sorted(bundles):
        if explorer == reference or not not_surveyed(bundles[explorer]):
            continue
        last = done.get(explorer)
        if (
            last is None
            or last.reference_explorer != reference
            or tiles_changed(last.tiles, tile_hashes(bundles[explorer])) >= config.min_changed_tiles
            or tiles_changed(last.reference_tiles, tile_hashes(bundles[reference])) >= config.min_changed_tiles
        ):
            due.append((explorer, reference))
    return due


def reference_world(bundle: HandoverBundle, points_odom: np.ndarray) -> np.ndarray:
    """(M, 3) float64: the reference's map (its odometry frame) in the mission frame by its alignment."""
    t = np.eye(4) if bundle.alignment is None else np.asarray(bundle.alignment.world_from_odom, np.float64)
    p = np.asarray(points_odom, np.float64).reshape(-1, 3)
    return p @ t[:3, :3].T + t[:3, 3]


def register(
    explorer: str,
    bundle: HandoverBundle,
    moving_odom: np.ndarray,
    reference: str,
    reference_bundle: HandoverBundle,
    reference_odom: np.ndarray,
    config: FleetRegisterConfig,
    by: str,
) -> Registration:
    """Register `explorer`'s map (moving_odom, (N, 3) float, its odometry frame, metres) to the
    reference's (reference_odom, (M, 3), the reference's odometry frame, put in the mission frame by
    its bundle's alignment). Seconds of CPU (FPFH, RANSAC, ICP: docs/fleet.md, Measured)."""
    started = time.monotonic()
    result = register_maps(moving_odom, reference_world(reference_bundle, reference_odom), config.align)
    registered = result.status == "registered"
    return Registration(
        explorer=explorer,
        reference_explorer=reference,
        status=result.status,
        by=by,
        world_from_odom=(result.T_ref_odom if registered else np.eye(4)).tolist(),
        reason=result.reason,
        detail=result.detail,
        fitness=float(result.fitness),
        rmse_m=float(result.rmse_m) if np.isfinite(result.rmse_m) else 0.0,
        overlap_points=int(result.overlap_points),
        constraint=float(result.constraint),
        bundle_version=bundle.bundle_version,
        reference_version=reference_bundle.bundle_version,
        seconds=time.monotonic() - started,
        tiles=tile_hashes(bundle),
        reference_tiles=tile_hashes(reference_bundle),
    )


def frame_alignment(record: Registration) -> FrameAlignment:
    """The record as the schema's FrameAlignment: registered (to its reference), or refused with its reason."""
    registered = record.status == "registered"
    return FrameAlignment(
        world_from_odom=np.asarray(record.world_from_odom if registered else np.eye(4), np.float64),
        status="registered" if registered else "refused",
        reason="" if registered else record.reason,
        reference_explorer=record.reference_explorer,
        fitness=float(np.clip(record.fitness, 0.0, 1.0)),
        rmse_m=max(0.0, record.rmse_m),
    )


def apply_registrations(
    bundles: Mapping[str, HandoverBundle], done: Mapping[str, Registration]
) -> dict[str, HandoverBundle]:
    """The bundles as this Inspector plans them: a not-surveyed Explorer's alignment replaced by
    its latest registration here (registered: planned in the mission frame; refused: not planned,
    with the refusal's reason). Every other bundle as received."""
    return {
        e: b.model_copy(update={"alignment": frame_alignment(done[e])}) if not_surveyed(b) and e in done else b
        for e, b in bundles.items()
    }
