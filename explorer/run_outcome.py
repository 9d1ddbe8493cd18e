"""How an offline run ends when its input let it map nothing, or stopped at damage.

A run that placed no scan in the map has no result: it fails with one line naming the cause
(no pose, no pair, every frame refused, damage before the first frame) and the fix, and
writes no map (`NothingMapped`, an InputError: exit 2). A run whose input is damaged part-way
maps the frames before the damage, writes its outputs, then fails with one line saying where
the reading stopped (`damaged_line`, exit 2 from the CLI).

`SkipLog` keeps the log of refused frames short: the first few of each reason are logged,
the rest counted.
"""

from __future__ import annotations

import logging
import re
import sys
from collections import Counter

from explorer.inputs import InputError

log = logging.getLogger("explorer.run")

NO_POSE = "no odometry pose"  # explorer.pipeline's refusal of a frame without T_world_lidar


class NothingMapped(InputError):
    """No scan of the input could be placed in the map."""

    def __init__(self, message: str, fix: str):
        super().__init__(message)
        self.hint = fix  # cli_errors.run_cli prints it after the message


class SkipLog:
    """Refused frames by reason (the exception's message up to its first ':' after the frame
    number), the first `shown` of each logged as a warning."""

    def __init__(self, shown: int = 3):
        self.shown = shown
        self.count: Counter[str] = Counter()
        self.first: dict[str, str] = {}

    def skipped(self, index: int, exc: Exception) -> None:
        text = " ".join(str(exc).split())
        reason = NO_POSE if NO_POSE in text else re.sub(r"^(frame|scan) \d+: ", "", text)[:160]
        self.count[reason] += 1
        self.first.setdefault(reason, text)
        if self.count[reason] <= self.shown:
            log.warning("frame %d skipped: %s", index, exc)
        elif self.count[reason] == self.shown + 1:
            log.warning("more frames skipped for the same reason (%s): counted in stats.json", reason[:60])

    @property
    def total(self) -> int:
        return sum(self.count.values())


def _run_has_option(option: str) -> bool:
    """Whether the `explorer run` command line in this process takes `option` (the fix names
    only options that exist). Read from the loaded CLI: run_offline called from Python has none."""
    cli = sys.modules.get("explorer.cli")  # not imported here: the CLI imports this module
    if cli is None:
        return False
    try:
        import typer.main

        command = typer.main.get_command(cli.app).commands["run"]  # type: ignore[attr-defined]
        return any(option in p.opts for p in command.params)
    except Exception:  # noqa: BLE001 - a hint, never a reason to fail
        return False


def lidar_odometry_fix() -> str | None:
    """How to ask for LiDAR odometry here: the run option where the CLI has it, else the config
    field where the config has it, else None (this checkout has no LiDAR odometry)."""
    from explorer.config import MissionConfig

    if _run_has_option("--odometry"):
        return "run with `--odometry lidar` (LiDAR odometry from the scans themselves)"
    if "odometry" in MissionConfig.model_fields:
        return "run with `--set odometry.source=lidar` (LiDAR odometry from the scans themselves)"
    return None


def no_pose_fix(dataset=None) -> str:
    """How to give a recording's scans a pose: LiDAR odometry, the format's own way (`pose_fix`)."""
    from explorer.datasets.recording import pose_fix

    given = pose_fix(dataset)
    lidar = lidar_odometry_fix()
    if lidar:
        return lidar + (f", or {given}" if given else "")
    return (
        f"{given}, or " if given else ""
    ) + "run a LiDAR odometry such as KISS-ICP over the scans first (docs/own-data.md)"


def check_mapped(
    map_points: int,
    placed: int,
    frames_seen: int,
    skips: SkipLog,
    dataset,
    input_name: str,
    lidar_refused: int | None = None,
) -> None:
    """Raise NothingMapped when the map holds no point. map_points: points in the world map;
    placed: scans integrated this run; frames_seen: frames the input yielded; dataset: the
    recording (its damage, pose source, pairing counts); lidar_refused: with LiDAR odometry,
    the scans it could not register (None: another pose source)."""
    if map_points > 0:
        return
    from explorer.datasets.recording import no_pose_reason

    damage = getattr(dataset, "damage", None)
    where = f"{input_name} (a {getattr(dataset, 'kind', 'recording')})"
    if frames_seen == 0:
        if damage:
            raise NothingMapped(
                f"nothing mapped: {damage}, before any frame could be read",
                "the start of the file is gone; copy the recording again",
            )
        sync = getattr(dataset, "sync_stats", None)
        if sync is not None and sync.unmatched_images and sync.unmatched_clouds:
            raise NothingMapped(
                f"nothing mapped: {where} holds {sync.unmatched_images} images and {sync.unmatched_clouds} scans but "
                "no image within locate.sync_slop_s of a scan",
                "check both streams' header stamps, or widen the pairing with --set locate.sync_slop_s=0.1",
            )
        raise NothingMapped(
            f"nothing mapped: {where} yields no camera + LiDAR frame",
            "check with `explorer bag-info` that it holds images, camera_info and point clouds",
        )
    if placed > 0:
        raise NothingMapped(
            f"nothing mapped: the {placed} scans placed left no point in the map",
            "check locate.min_depth_m / max_depth_m and the scans' units (metres)",
        )
    if skips.count.get(NO_POSE, 0) == skips.total and skips.total and lidar_refused:
        # The poses were LiDAR odometry's, so "use LiDAR odometry" is no fix: say why it failed.
        raise NothingMapped(
            f"nothing mapped: LiDAR odometry registered none of the {frames_seen} scans ({lidar_refused} refused: "
            "too few points within odometry.min_range_m..max_range_m)",
            "check the scans' units (metres) and --set odometry.max_range_m / min_range_m, or give the recording's "
            "own poses (--odometry topic)",
        )
    if skips.count.get(NO_POSE, 0) == skips.total and skips.total:
        frames = "the only frame has no pose" if frames_seen == 1 else f"none of the {frames_seen} frames has a pose"
        raise NothingMapped(f"nothing mapped: {frames}: {no_pose_reason(dataset)}", no_pose_fix(dataset))
    reason, n = skips.count.most_common(1)[0] if skips.count else ("unknown", 0)
    others = f" ({skips.total - n} for other reasons)" if skips.total > n else ""
    raise NothingMapped(
        f"nothing mapped: every one of the {frames_seen} frames was refused, {n} with: {reason}{others}",
        "fix what the refusal names; the frame warnings above show the first few",
    )


def damaged_line(damage: str, frames: int, out) -> str:
    """The one line of a run that stopped at damage after mapping `frames` frames."""
    return f"input damaged: {damage}; {frames} frames were read before it, their map and bundle are in {out}"
