"""The bars of bench/scale.py and bench/live.py, fixed here before any run, and the arithmetic
that grades a run against them: pure functions on per-scan, per-version and per-poll rows (plain
lists and numpy arrays, no I/O), so the grading is unit-tested on synthetic rows.

A bar is a constant of this module. Nothing here derives a bar from what the run measured (a
bar computed from the run's own keyframe rate or segmentation time grades itself: segment fewer
keyframes and it loosens).

Windows. "Last 5 minutes over first 5" pools the *per-scan* values of the first `WINDOW_MINUTES`
mission minutes (after the warm-up minute 0, when the run is long enough to drop it) and of the
last ones, and compares a quantile of each pool (median, p95): not a median of per-minute
medians. A run shorter than two windows compares its first half with its second half, and says
so (`window_minutes` in the result).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

# --- bench/scale.py (issue 25's bars) ------------------------------------------------------------

WINDOW_MINUTES = 5
# Map node CPU per scan (decode + Track + geometry map + the checkpoint saves' CPU spread over the
# scans since the previous save), last 5 minutes over first 5:
SCAN_MEDIAN_LAST_OVER_FIRST = 1.3
SCAN_P95_LAST_OVER_FIRST = 2.0
# CPU of one version (the map node's publish: Model + Plan + the MapTiles delta; the handover
# node's version: tiles + bundle), median, last 5 minutes over first 5. A version every
# `nodes.publish_every_frames` scans covers about the same new ground late as early, so its cost
# must not follow the mission's age.
VERSION_CPU_LAST_OVER_FIRST = 1.3
# Checkpoint bytes written per scan, last 5 minutes over first 5.
CHECKPOINT_BYTES_LAST_OVER_FIRST = 1.3
# A version cut after real scans that changed no tile, against a full encode of the whole map.
NO_CHANGE_OVER_FULL = 0.05
# The map node's resident growth per map voxel, bytes.
RSS_BYTES_PER_VOXEL = 400
# Through the processes at rate 1: how far the newest scan the map integrated may fall behind
# wall time, beyond where it stood at the first poll (a version's Model + Plan holds the map
# node about a second; polls are 5 s apart), seconds, at every poll.
REPLAY_LAG_MAX_S = 5.0
# ... and no frame dropped for overflow at perceive, nor a cloud at the map node's full inbox (a
# replay that drops frames keeps up trivially).
REPLAY_DROPPED_MAX = 0
# At rate 0 (as fast as possible): the replay's wall time over the mission's, at most.
REPLAY_WALL_OVER_MISSION_RATE0 = 1.0

SCALE_BARS = {
    "scan_median_last_over_first": SCAN_MEDIAN_LAST_OVER_FIRST,
    "scan_p95_last_over_first": SCAN_P95_LAST_OVER_FIRST,
    "version_cpu_last_over_first": VERSION_CPU_LAST_OVER_FIRST,
    "checkpoint_bytes_last_over_first": CHECKPOINT_BYTES_LAST_OVER_FIRST,
    "no_change_over_full": NO_CHANGE_OVER_FULL,
    "map_rss_growth_bytes_per_voxel": RSS_BYTES_PER_VOXEL,
    "replay_lag_max_s": REPLAY_LAG_MAX_S,
    "replay_dropped": REPLAY_DROPPED_MAX,
    # the processes run: the map process's CPU per scan integrated, per 5 s poll interval
    "proc_scan_median_last_over_first": SCAN_MEDIAN_LAST_OVER_FIRST,
    "proc_scan_p95_last_over_first": SCAN_P95_LAST_OVER_FIRST,
}

# --- bench/live.py -------------------------------------------------------------------------------

# Arrival at perceive -> integrated in the map node, p95 over the replay (worst poll), seconds.
# A geometry-only scan waits at most behind one keyframe's segmentation (keyframe_wait_factor x
# the median, at least keyframe_max_interval_s), so its budget is two seconds; a labelled keyframe
# carries its own segmentation on top.
GEOMETRY_LATENCY_P95_S = 2.0
LABELLED_LATENCY_P95_S = 3.0
# Labelled keyframes per second of replay, at least: half the keyframe policy's floor of one per
# keyframe_max_interval_s (1 s), about one labelled image per 1.5 m at 0.75 m/s.
MIN_KEYFRAMES_PER_S = 0.5
# Map-node resident growth per new map voxel on a recording that does not repeat, bytes; every
# other process's RSS, last window over first, at most this ratio.
LIVE_RSS_BYTES_PER_NEW_VOXEL = 400
LIVE_OTHER_RSS_RATIO = 1.2

LIVE_BARS = {
    "geometry_latency_p95_s": GEOMETRY_LATENCY_P95_S,
    "labelled_latency_p95_s": LABELLED_LATENCY_P95_S,
    "min_keyframes_per_s": MIN_KEYFRAMES_PER_S,
    "map_rss_bytes_per_new_voxel": LIVE_RSS_BYTES_PER_NEW_VOXEL,
    "other_rss_ratio": LIVE_OTHER_RSS_RATIO,
}


@dataclass(frozen=True)
class WindowRatio:
    """`quantile` of the last window's values over the first window's; `value` is NaN when a
    window is empty or the first is 0. Minutes are mission minutes (inclusive ranges)."""

    value: float
    first: float
    last: float
    first_minutes: tuple[int, int]
    last_minutes: tuple[int, int]
    window_minutes: int
    n_first: int
    n_last: int

    def as_dict(self) -> dict:
        return asdict(self)


def windows(minutes: Sequence[int], window: int = WINDOW_MINUTES) -> tuple[tuple[int, int], tuple[int, int], int]:
    """The first and last windows of whole mission minutes, ((a, b), (c, d), width), over the
    minutes present. Minute 0 (warm-up: first allocations, the first tile of every kind) is left
    out when at least two full windows remain; a shorter run compares its first half with its
    second half (width = half the minutes, at least 1). ValueError without minutes."""
    present = sorted({int(m) for m in minutes})
    if not present:
        raise ValueError("no minutes")
    if len(present) - 1 >= 2 * window:
        present = present[1:]
    width = min(window, max(1, len(present) // 2))
    return (present[0], present[width - 1]), (present[-width], present[-1]), width


def last_over_first(
    minutes: Sequence[int] | np.ndarray,
    values: Sequence[float] | np.ndarray,
    q: float = 0.5,
    window: int = WINDOW_MINUTES,
) -> WindowRatio:
    """Pooled per-item values (`values[i]` observed in mission minute `minutes[i]`): the `q`
    quantile of the last window's pool over the first's. NaN values are left out."""
    m = np.asarray(minutes, dtype=np.int64)
    v = np.asarray(values, dtype=np.float64)
    if m.shape != v.shape:
        raise ValueError(f"{m.shape[0]} minutes for {v.shape[0]} values")
    keep = np.isfinite(v)
    m, v = m[keep], v[keep]
    if len(m) == 0:
        nan = float("nan")
        return WindowRatio(nan, nan, nan, (0, -1), (0, -1), 0, 0, 0)
    (a, b), (c, d), width = windows(m.tolist(), window)
    first_pool = v[(m >= a) & (m <= b)]
    last_pool = v[(m >= c) & (m <= d)]
    first = float(np.quantile(first_pool, q)) if len(first_pool) else float("nan")
    last = float(np.quantile(last_pool, q)) if len(last_pool) else float("nan")
    value = last / first if first > 0 and np.isfinite(last) else float("nan")
    return WindowRatio(value, first, last, (a, b), (c, d), width, len(first_pool), len(last_pool))


def amortise(per_scan_cpu_s: Sequence[float], saves: Sequence[tuple[int, float]]) -> np.ndarray:
    """Per-scan CPU with each checkpoint save's CPU spread evenly over the scans it covers.

    `saves`: (index of the scan after which the save ran, CPU seconds of the save), in scan
    order; a save covers the scans after the previous save up to and including its own. Scans
    after the last save carry nothing extra (their save has not happened). Returns float64 (N,).
    """
    cost = np.asarray(per_scan_cpu_s, dtype=np.float64).copy()
    start = 0
    for index, seconds in saves:
        if not start <= index < len(cost):
            raise ValueError(f"save after scan {index}: scans {start}..{len(cost) - 1} are left")
        cost[start : index + 1] += seconds / (index + 1 - start)
        start = index + 1
    return cost


def replay_lag(polls: Sequence[tuple[float, int]]) -> list[float]:
    """How far the map's newest integrated scan fell behind wall time, per poll, relative to the
    first poll that saw a scan: (wall_s - wall_s0) - (stamp_ns - stamp_ns0) * 1e-9, seconds.

    `polls`: (wall seconds of the poll, newest integrated scan stamp in ns; < 0 when none yet).
    Positive and growing: the map falls behind real time. Polls before the first scan are left
    out, and so are those after the first that saw the newest stamp (the replay is over; wall
    time goes on while the nodes finish).
    """
    seen = [(float(t), int(s)) for t, s in polls if s is not None and s >= 0]
    if not seen:
        return []
    newest = max(s for _, s in seen)
    seen = seen[: next(i for i, (_, s) in enumerate(seen) if s == newest) + 1]
    t0, s0 = seen[0]
    return [(t - t0) - (s - s0) * 1e-9 for t, s in seen]


def grade(measured: dict[str, float | None], limits: dict[str, float]) -> dict[str, dict]:
    """Every bar in `limits` that was measured: {name: {value, bar, met}} (every bar here is an
    upper bound except min_*, a lower one). A bar with no value (None or NaN) is not met."""
    out = {}
    for name, bar in limits.items():
        if name not in measured:
            continue
        value = measured[name]
        finite = value is not None and np.isfinite(value)
        met = bool(finite and (value >= bar if name.startswith("min_") else value <= bar))
        out[name] = {"value": float(value) if finite else None, "bar": bar, "met": met}
    return out


def memory_per_new_voxel(polls: Sequence[tuple[float, float, int]], warmup_s: float) -> dict[str, float]:
    """Resident growth per new map voxel: `polls` are (seconds since start, map-node RSS MiB, map
    voxels); from the first poll at or after `warmup_s` to the last poll, bytes of RSS growth
    (peak since the first kept poll minus the first kept RSS) per voxel added in between.
    NaN when no voxel was added (a recording that repeats adds none: not a flatness figure)."""
    kept = [(t, r, v) for t, r, v in polls if t >= warmup_s and r == r and v is not None]
    if len(kept) < 2:
        nan = float("nan")
        return {"bytes_per_new_voxel": nan, "new_voxels": 0, "rss_growth_mib": nan}
    r0, v0 = kept[0][1], kept[0][2]
    growth = max(r for _, r, _ in kept) - r0
    new = kept[-1][2] - v0
    return {
        "bytes_per_new_voxel": growth * 2**20 / new if new > 0 else float("nan"),
        "new_voxels": int(new),
        "rss_growth_mib": float(growth),
    }


def window_rate(rows: Sequence[dict], numerator: str, denominator: str, window: int = WINDOW_MINUTES) -> WindowRatio:
    """Per-minute rows ({"minute", numerator, denominator, ...}): sum(numerator) / sum(denominator)
    over the last window's minutes against the first window's (e.g. checkpoint bytes per scan)."""
    if not rows:
        nan = float("nan")
        return WindowRatio(nan, nan, nan, (0, -1), (0, -1), 0, 0, 0)
    (a, b), (c, d), width = windows([r["minute"] for r in rows], window)

    def rate(lo: int, hi: int) -> tuple[float, int]:
        inside = [r for r in rows if lo <= r["minute"] <= hi]
        den = sum(r[denominator] for r in inside)
        return (sum(r[numerator] for r in inside) / den if den else float("nan")), len(inside)

    (first, n_first), (last, n_last) = rate(a, b), rate(c, d)
    value = last / first if first > 0 else float("nan")
    return WindowRatio(value, first, last, (a, b), (c, d), width, n_first, n_last)


def poll_intervals(samples: Sequence[dict], process: str = "map") -> tuple[list[int], list[float]]:
    """From a processes run's polls ({"t_s", "cpu_s": {process: s}, "map": {"frames": n} | None}):
    per interval between two polls in which the map integrated scans, the wall minute of its end
    and `process`'s CPU milliseconds per scan integrated in it (all it did: decode, Track, map,
    checkpoints, publishes, stats answers)."""
    minutes, cost = [], []
    previous = None
    for s in samples:
        frames = (s.get("map") or {}).get("frames")
        cpu = (s.get("cpu_s") or {}).get(process)
        if frames is None or cpu is None:
            continue
        if previous is not None and frames > previous[0] and cpu >= previous[1]:
            minutes.append(int(s["t_s"] // 60))
            cost.append(1e3 * (cpu - previous[1]) / (frames - previous[0]))
        previous = (frames, cpu)
    return minutes, cost


def scale_measured(offline: dict | None, processes: dict | None, mission_s: float | None) -> dict[str, dict]:
    """Every figure bench/scale.py grades, with its windows: {name: {"value", ...}} from the
    offline run's `scans`, `versions`, `per_minute` and `probes`, and the processes run's
    `samples` and `final` (see bench/scale.py for their fields)."""
    out: dict[str, dict] = {}
    if offline:
        scans = offline["scans"]
        out["scan_median_last_over_first"] = last_over_first(scans["minute"], scans["cpu_ms"], 0.5).as_dict()
        out["scan_p95_last_over_first"] = last_over_first(scans["minute"], scans["cpu_ms"], 0.95).as_dict()
        v = offline["versions"]
        out["version_cpu_last_over_first"] = last_over_first(
            [x["minute"] for x in v], [x["cpu_s"] for x in v], 0.5
        ).as_dict()
        out["checkpoint_bytes_last_over_first"] = window_rate(
            offline["per_minute"], "checkpoint_bytes", "scans"
        ).as_dict()
        ratios = [
            p["no_change_cpu_s"] / p["full_encode_cpu_s"] for p in offline["probes"] if p["full_encode_cpu_s"] > 0
        ]
        out["no_change_over_full"] = {"value": max(ratios) if ratios else float("nan"), "probes": len(ratios)}
    if processes:
        samples, final = processes["samples"], processes.get("final") or {}
        voxels = (final.get("map") or {}).get("map_points") or 0
        # from the first poll after the map published a version: the process's lazy imports
        # (Open3D, Model, Plan) land with its first scans and first publish, and are not the map's
        mapping = [
            (s["rss_mb"]["map"], (s.get("map") or {}).get("map_points") or 0)
            for s in samples
            if "map" in (s.get("rss_mb") or {}) and ((s.get("map") or {}).get("graph_version") or 0) > 0
        ]
        new_voxels = voxels - mapping[0][1] if mapping else 0
        growth = (max(r for r, _ in mapping) - mapping[0][0]) * 2**20 / new_voxels if new_voxels > 0 else float("nan")
        out["map_rss_growth_bytes_per_voxel"] = {"value": growth, "voxels": voxels, "new_voxels": new_voxels}
        minutes, cost = poll_intervals(samples)
        out["proc_scan_median_last_over_first"] = last_over_first(minutes, cost, 0.5).as_dict()
        out["proc_scan_p95_last_over_first"] = last_over_first(minutes, cost, 0.95).as_dict()
        perceive = final.get("perceive") or {}
        dropped = int((perceive.get("dropped") or {}).get("overflow", 0)) + int(
            ((final.get("map") or {}).get("errors") or {}).get("inbox_full", 0)
        )
        out["replay_dropped"] = {"value": dropped}
        if processes.get("rate", 0) > 0:
            lag = replay_lag(
                [(s["t_s"], (s.get("map") or {}).get("last_stamp_ns", -1)) for s in samples if s.get("map")]
            )
            out["replay_lag_max_s"] = {
                "value": max(lag) if lag else float("nan"),
                "end_s": lag[-1] if lag else float("nan"),
                "polls": len(lag),
            }
        if mission_s:
            out["replay_wall_over_mission"] = {"value": processes["wall_s"] / mission_s}
    return out
