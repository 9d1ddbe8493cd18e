"""Live benchmark: a recording replayed at real rate (`--rate 1`) through the Explorer's processes
(`explorer serve`: handover, map, perceive) and an Inspector (`inspector listen`), once per
segmenter (the oracle, full-size random-weight CLIPSeg fp32, and int8), side by side.

Every `--poll-s` seconds (5) the bench reads the stats queryables of perceive, map and handover
(`persephone/<mission>/<robot>/stats/<node>`) and the resident memory (psutil RSS) of every
process: serve's children by their `node <name>` command line, serve itself and the Inspector.
At the end it takes the nodes' last counters from `<state>/stats/<node>.json` and prints:

- frames: scans in the bag, frames perceive sent (= segmented + geometry only), scans the map
  integrated (the geometry map is fed by every scan when mapped == sent), dropped by reason
  (`overflow`: the bounded input buffer was full) and not segmented by reason;
- keyframes segmented per second of replay, and the keyframe period = 1 / that rate;
- one segmentation: the median of perceive's `segment_s` (See + Locate of one keyframe,
  measured inside the perceive process, under the same load);
- latency to map (arrival at perceive -> integrated in the map node): p50/p95 of the map's
  last 1,000 scans at the end, and the max of the p95s polled during the replay (each poll's
  window is the last 1,000 scans, so this covers the whole replay);
- the same latency split into geometry-only scans and labelled keyframes (the map node's
  `latency_geometry` and `latency_labelled`), worst polled p95 of each;
- memory: per process, the max RSS of the first window after warm-up vs the max of the last
  window of the replay (windows of `--window-s` 60 s after `--warmup-s` 30 s, shrunk to a third
  of the replay each for short recordings); and the map node's RSS growth per new map voxel
  from the end of the warm-up to the end of the replay.

The bars are constants of bench/bars.py, fixed before the run (none is derived from what the run
measured): geometry-only scans' latency p95 <= GEOMETRY_LATENCY_P95_S (2 s), labelled keyframes'
<= LABELLED_LATENCY_P95_S (3 s), at least MIN_KEYFRAMES_PER_S (0.5) labelled keyframes per second
of replay, map-node RSS growth <= 400 B per new map voxel and every other process's RSS ratio
<= 1.2. The per-voxel figure needs new ground: on a looped recording (`--loop-to`) it is not
taken (the map stops growing after the first pass), so memory flatness is graded on a recording
that does not repeat.

Writes `--out/live.json` (config, summary and every poll) and `--out/live.png` (RSS and latency
over time, one column per segmenter).

Run (bundles from `explorer model export --random-init [--int8]`, docs/models.md):

    PYTHONPATH=. python bench/live.py --recording runs/rec300 --segmenters oracle,fp32,int8 \\
        --fp32-model runs/clipseg-random --int8-model runs/clipseg-random-int8 --out runs/live300

or `--duration 30` instead of `--recording` to simulate one (procedural world, `--seed`);
`--loop-to 300` replays the recording looped up to 300 s (see loop_recording: when simulating a
long drive is too slow).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench import bars, results  # noqa: E402
from explorer.mainjob import _bag_scans, free_port  # noqa: E402
from explorer.mission import Mission, commands_text  # noqa: E402
from explorer.node_stats import query_status  # noqa: E402
from explorer.status import read_status_file  # noqa: E402
from explorer.supervisor import Supervisor, wait_for_router  # noqa: E402

INSPECTOR_ID = "inspector-1"
NODES = ("perceive", "map", "handover")


def _recording_seconds(bag: Path) -> float:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        return reader.duration * 1e-9


def loop_recording(source: Path, target: Path, duration_s: float) -> Path:
    """A longer recording made of `source` played again and again (forward) until `duration_s`:
    every message of loop k is re-stamped by k * (source span + one 0.1 s period), both the bag
    timestamp and the header stamp inside the CDR (the first field of every stamped message, at
    bytes 4-12 after the little-endian encapsulation header); `/tf_static` is written once. The
    robot jumps back to its start pose between loops (one long motion between two scans, which
    the keyframe policy sees as a keyframe); the world, the ground truth and the sensors' rates
    are those of `source`. Used when simulating a long mine drive is too slow on a loaded
    machine: the map re-observes the same area, so the map node's memory grows less than on a
    drive of new ground of the same length."""
    import shutil
    import struct

    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from explorer.inputs import resolve_input

    bag, truth = resolve_input(source)
    if (target / "bag" / "metadata.yaml").exists():
        return target
    shutil.rmtree(target, ignore_errors=True)
    target.mkdir(parents=True)
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([bag]) as reader:
        span_ns = reader.end_time - reader.start_time
        shift_ns = span_ns + 100_000_000
        loops = max(1, int(-(-duration_s * 1e9 // shift_ns)))
        # Uncompressed: compressing gigabytes again is minutes of CPU on a shared machine.
        writer = Writer(target / "bag", version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=typestore) for c in reader.connections}
        messages = [(conn, stamp_ns, bytes(raw)) for conn, stamp_ns, raw in reader.messages()]
        for k in range(loops):
            for conn, stamp_ns, raw in messages:
                if conn.msgtype == "tf2_msgs/msg/TFMessage":
                    if k == 0:
                        writer.write(conns[conn.id], stamp_ns, raw)
                    continue
                if raw[:2] != b"\x00\x01":
                    raise ValueError(f"{conn.topic}: not little-endian CDR, cannot re-stamp")
                data = bytearray(raw)
                sec, nanosec = struct.unpack_from("<iI", data, 4)
                t = sec * 1_000_000_000 + nanosec + k * shift_ns
                struct.pack_into("<iI", data, 4, t // 1_000_000_000, t % 1_000_000_000)
                writer.write(conns[conn.id], stamp_ns + k * shift_ns, bytes(data))
        writer.close()
    if truth is not None:
        shutil.copy(truth, target / Path(truth).name)
    (target / "LOOPED.txt").write_text(
        f"{source} played {loops} times forward, re-stamped by {shift_ns} ns per loop (bench/live.py loop_recording)\n"
    )
    return target


def _process_usage(serve_pid: int, inspector_pid: int) -> tuple[dict[str, float], dict[str, float]]:
    """(MiB resident, CPU seconds user+system) per process: serve's `node <name>` children by
    name, serve itself and the Inspector."""
    import psutil

    rss: dict[str, float] = {}
    cpu: dict[str, float] = {}

    def add(name: str, proc) -> None:
        with proc.oneshot():
            rss[name] = rss.get(name, 0.0) + proc.memory_info().rss / 2**20
            times = proc.cpu_times()
            cpu[name] = cpu.get(name, 0.0) + times.user + times.system

    try:
        serve = psutil.Process(serve_pid)
        add("serve", serve)
        for child in serve.children(recursive=True):
            try:
                cmd = child.cmdline()
                add(cmd[cmd.index("node") + 1] if "node" in cmd else f"pid{child.pid}", child)
            except (psutil.Error, IndexError):
                continue
    except psutil.Error:
        pass
    try:
        add("inspector", psutil.Process(inspector_pid))
    except psutil.Error:
        pass
    return {k: round(v, 1) for k, v in rss.items()}, {k: round(v, 2) for k, v in cpu.items()}


def segmenter_overrides(name: str, models: dict[str, Path]) -> list[str]:
    if name == "oracle":
        return ["see.segmenter=oracle"]
    if name not in models or models[name] is None:
        raise SystemExit(
            f"segmenter {name!r} needs --{name}-model DIR (explorer model export --random-init{' --int8' if name == 'int8' else ''})"
        )
    return ["see.segmenter=clipseg", f"see.model_dir={json.dumps(str(Path(models[name]).resolve()))}"]


def run_one(
    name: str, recording: Path, out: Path, overrides: list[str], poll_s: float, timeout_s: float
) -> dict[str, Any]:
    """One replay at rate 1 through serve + an Inspector; returns every poll and the final stats."""
    from explorer.channels import Keys
    from explorer.config import MissionConfig
    from explorer.transport import connect_retry, open_session

    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mission = f"live-{name}"
    state, inspector_out, logs = out / "state", out / "inspector", out / "logs"
    logs.mkdir(exist_ok=True)
    spec = Mission(
        mission,
        endpoint,
        state,
        overrides=tuple(overrides),
        logs=logs,
        env={"PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")},
        cwd=REPO,
    )
    listen = spec.inspector(inspector_out, INSPECTOR_ID)
    explorer = replace(
        spec.serve(recording, 1, exit_when_acked=INSPECTOR_ID, timeout_s=timeout_s), log=logs / "explorer.log"
    )
    (logs / "commands.txt").write_text(commands_text([listen, explorer]))
    keys, robot = Keys(mission), MissionConfig().robot_id
    polls: list[dict[str, Any]] = []
    t0 = time.monotonic()
    with Supervisor(stop_timeout_s=30.0) as procs:  # stops serve (its nodes with it), then the Inspector
        inspector = listen.start(procs)
        serve = explorer.start(procs)
        wait_for_router(endpoint, serve, 120.0, what="explorer serve")
        with open_session(mode="client", connect=[endpoint], extra_json5=connect_retry()) as session:
            next_poll = time.monotonic()
            while serve.poll() is None:
                if time.monotonic() - t0 > timeout_s + 120:
                    print(f"  [{name}] serve not done after {timeout_s + 120:.0f} s: stopping it", flush=True)
                    break
                next_poll += poll_s
                time.sleep(max(0.0, next_poll - time.monotonic()))
                row: dict[str, Any] = {
                    "t_s": round(time.monotonic() - t0, 2),
                    "load1": round(os.getloadavg()[0], 2),
                }
                row["rss_mib"], row["cpu_s"] = _process_usage(serve.pid, inspector.pid)
                for node in NODES:
                    try:
                        status = query_status(session, keys, robot, node, timeout_s=1.0)
                        row[node] = status.model_dump() if status is not None else None  # NaN kept (as_wire: JSON null)
                    except Exception:  # a node between restarts answers nothing; the next poll sees it again
                        row[node] = None
                polls.append(row)
                p, m = row["perceive"] or {}, row["map"] or {}
                print(
                    f"  [{name}] t={row['t_s']:6.0f}s load {row['load1']:4.1f}  sent {p.get('segmented', 0) + p.get('geometry_only', 0):5d} "
                    f"(seg {p.get('segmented', 0):4d})  mapped {m.get('frames', 0):5d}  map p95 {(m.get('latency') or {}).get('p95_s', float('nan')):6.2f}s  "
                    f"rss {sum(row['rss_mib'].values()):6.0f} MiB",
                    flush=True,
                )
        t_done = time.monotonic() - t0
        if (
            serve.poll() is not None and serve.returncode != 0
        ):  # e.g. its --timeout: the nodes' last counters are still written, report them
            print(f"  [{name}] explorer serve exited with {serve.returncode}; see {logs / 'explorer.log'}", flush=True)
    final = {}
    for node in NODES:
        path = state / "stats" / f"{node}.json"
        status = read_status_file(path)  # typed: a node's file that is not its status is None
        final[node] = status.model_dump() if status is not None else None
    return {
        "name": name,
        "overrides": overrides,
        "seconds": round(t_done, 1),
        "serve_rc": serve.returncode,
        "polls": polls,
        "final": final,
    }


def _windows(replay_polls: list[dict], warmup_s: float, window_s: float) -> tuple[list[dict], list[dict], float, float]:
    """(first window after warm-up, last window) of the replay's polls, with the window length
    and warm-up used (shrunk for short replays: each a third of the replay)."""
    if not replay_polls:
        return [], [], 0.0, 0.0
    start, end = replay_polls[0]["t_s"], replay_polls[-1]["t_s"]
    span = end - start
    if warmup_s + 2 * window_s > span:
        warmup_s = window_s = span / 3
    first = [r for r in replay_polls if start + warmup_s <= r["t_s"] <= start + warmup_s + window_s]
    last = [r for r in replay_polls if r["t_s"] >= end - window_s]
    return first, last, window_s, warmup_s


def _worst_p95(run: dict[str, Any], final: dict, field: str) -> float:
    """The worst p95 of the map's `field` latency window over the polls and the final stats (each
    window is the last 1,000 scans, so the polls cover the whole replay); NaN when none came."""
    polled = [
        r["map"][field]["p95_s"]
        for r in run["polls"]
        if r.get("map") and (r["map"].get(field) or {}).get("n") and r["map"][field].get("p95_s") is not None
    ]
    end = (final.get(field) or {}).get("p95_s")
    values = [v for v in polled + ([end] if (final.get(field) or {}).get("n") else []) if v == v]
    return max(values, default=float("nan"))


def summarise(
    run: dict[str, Any],
    bag_scans: int,
    duration_s: float,
    warmup_s: float,
    window_s: float,
    flat_ratio: float,
    looped: bool = False,
) -> dict[str, Any]:
    # A node stopped by serve's --timeout may leave no `<state>/stats/<node>.json`: its last poll then.
    last_poll = lambda node: next((r[node] for r in reversed(run["polls"]) if r.get(node)), None) or {}  # noqa: E731
    perceive, mapper = run["final"]["perceive"] or last_poll("perceive"), run["final"]["map"] or last_poll("map")
    sent = perceive.get("segmented", 0) + perceive.get("geometry_only", 0)
    segmented = perceive.get("segmented", 0)
    keyframes_per_s = segmented / duration_s if duration_s > 0 else float("nan")
    period_s = 1.0 / keyframes_per_s if keyframes_per_s > 0 else float("inf")
    latency = mapper.get("latency") or {}
    polled_p95 = [
        r["map"]["latency"]["p95_s"] for r in run["polls"] if r.get("map") and (r["map"].get("latency") or {}).get("n")
    ]
    worst_p95 = max(polled_p95 + [latency.get("p95_s", float("nan"))])
    # The replay: the polls while perceive answered (it exits when its replay is over).
    alive = [i for i, r in enumerate(run["polls"]) if r.get("perceive")]
    replay = run["polls"][alive[0] : alive[-1] + 1] if alive else []
    first, last, window_used, warmup_used = _windows(replay, warmup_s, window_s)
    memory = {}
    for proc in sorted({k for r in replay for k in r["rss_mib"]}):
        a = max((r["rss_mib"].get(proc, 0.0) for r in first), default=float("nan"))
        b = max((r["rss_mib"].get(proc, 0.0) for r in last), default=float("nan"))
        memory[proc] = {
            "first_max_mib": a,
            "last_max_mib": b,
            "ratio": round(b / a, 3) if a and a == a else float("nan"),
        }
    flat = all(m["ratio"] <= flat_ratio for m in memory.values()) if memory else False
    # The map node's growth per new map voxel, from the first poll after the warm-up; on a looped
    # recording the map stops growing after the first pass, so no figure is taken there.
    per_voxel = bars.memory_per_new_voxel(
        [(r["t_s"], r["rss_mib"].get("map", float("nan")), (r.get("map") or {}).get("map_points")) for r in replay],
        (replay[0]["t_s"] + warmup_used) if replay else 0.0,
    )
    others = [m["ratio"] for proc, m in memory.items() if proc != "map"]
    measured = {
        "geometry_latency_p95_s": _worst_p95(run, mapper, "latency_geometry"),
        "labelled_latency_p95_s": _worst_p95(run, mapper, "latency_labelled"),
        "min_keyframes_per_s": keyframes_per_s,
        "map_rss_bytes_per_new_voxel": float("nan") if looped else per_voxel["bytes_per_new_voxel"],
        "other_rss_ratio": max(others, default=float("nan")),
    }
    graded = bars.grade(measured, bars.LIVE_BARS)
    loads = [r["load1"] for r in run["polls"]]
    # CPU per frame sent: what each process needs of a core at the sensor rate, whatever the load.
    cpu_end = {}
    for r in run["polls"]:
        for proc, seconds in (r.get("cpu_s") or {}).items():
            cpu_end[proc] = max(cpu_end.get(proc, 0.0), seconds)
    # perceive handles every frame sent; map and handover only the scans that reached the map.
    frames_of = lambda proc: mapper.get("frames", 0) if proc in ("map", "handover") else sent  # noqa: E731
    cpu_ms_per_frame = {
        proc: round(1e3 * seconds / frames_of(proc), 1) for proc, seconds in cpu_end.items() if frames_of(proc)
    }
    return {
        "segmenter": run["name"],
        "wall_s": run["seconds"],
        "serve_rc": run.get("serve_rc"),
        "scans_in_bag": bag_scans,
        "frames_sent": sent,
        "segmented": segmented,
        "geometry_only": perceive.get("geometry_only", 0),
        "scans_mapped": mapper.get("frames", 0),
        "every_scan_mapped": mapper.get("frames", -1) == sent,
        "not_segmented": perceive.get("not_segmented", {}),
        "dropped": perceive.get("dropped", {}),
        "errors": perceive.get("errors", {}),
        "map_errors": mapper.get("errors", {}),
        "keyframes_per_s": round(keyframes_per_s, 3),
        "keyframe_period_s": round(period_s, 3),
        "segment_s": perceive.get("segment_s", {}),
        "latency_to_map": latency,
        "latency_to_put": perceive.get("latency_to_put", {}),
        "worst_polled_p95_s": worst_p95,
        "latency_labelled": mapper.get("latency_labelled", {}),
        "latency_geometry": mapper.get("latency_geometry", {}),
        "bars": graded,
        "looped_recording": looped,
        "memory_per_new_voxel": per_voxel,
        "memory": memory,
        "memory_flat": flat,
        "memory_windows": {
            "warmup_s": round(warmup_used, 1),
            "window_s": round(window_used, 1),
            "flat_ratio": flat_ratio,
        },
        "map_points_end": mapper.get("map_points"),
        "cpu_s": cpu_end,
        "cpu_ms_per_frame": cpu_ms_per_frame,
        "load1_mean": round(sum(loads) / len(loads), 2) if loads else float("nan"),
        "load1_max": max(loads, default=float("nan")),
    }


def _bar_cell(name: str):
    def cell(s: dict[str, Any]) -> str:
        g = (s.get("bars") or {}).get(name)
        if g is None:
            return "-"
        if g["value"] is None:
            return "not measured" + (" (looped recording)" if s.get("looped_recording") else "")
        return f"{g['value']:.3g} {'met' if g['met'] else 'MISSED'}"

    return cell


def table(summaries: list[dict[str, Any]]) -> str:
    f = lambda v, d=2: f"{v:.{d}f}" if isinstance(v, float) else str(v)  # noqa: E731
    rows = [
        ("scans in the bag", lambda s: s["scans_in_bag"]),
        (
            "frames sent (segmented + geometry only)",
            lambda s: f"{s['frames_sent']} ({s['segmented']} + {s['geometry_only']})",
        ),
        ("scans mapped (= sent?)", lambda s: f"{s['scans_mapped']} ({'yes' if s['every_scan_mapped'] else 'NO'})"),
        ("dropped: overflow", lambda s: s["dropped"].get("overflow", 0)),
        (
            "not segmented: not_keyframe / segmenter_busy / late",
            lambda s: " / ".join(
                str(s["not_segmented"].get(k, 0)) for k in ("not_keyframe", "segmenter_busy", "segmentation_late")
            ),
        ),
        ("map inbox full (clouds dropped there)", lambda s: s.get("map_errors", {}).get("inbox_full", 0)),
        ("keyframes segmented per s", lambda s: f(s["keyframes_per_s"], 3)),
        ("keyframe period s", lambda s: f(s["keyframe_period_s"])),
        (
            "one segmentation s (p50 / p95)",
            lambda s: (
                f"{f(s['segment_s'].get('p50_s', float('nan')), 3)} / {f(s['segment_s'].get('p95_s', float('nan')), 3)}"
            ),
        ),
        (
            "latency to map s, end: p50 / p95 / max",
            lambda s: " / ".join(f(s["latency_to_map"].get(k, float("nan"))) for k in ("p50_s", "p95_s", "max_s")),
        ),
        ("latency to map p95 s, worst poll", lambda s: f(s["worst_polled_p95_s"])),
    ]
    for name, label in (
        ("geometry_latency_p95_s", "geometry-only scans: latency p95 s, worst poll"),
        ("labelled_latency_p95_s", "labelled keyframes: latency p95 s, worst poll"),
        ("min_keyframes_per_s", "labelled keyframes per s (at least)"),
        ("map_rss_bytes_per_new_voxel", "map RSS growth per new map voxel, B"),
        ("other_rss_ratio", "other processes' RSS, last / first window (worst)"),
    ):
        rows.append((f"bar: {label} <= {bars.LIVE_BARS[name]:g}".replace("(at least) <=", ">="), _bar_cell(name)))
    procs = sorted({p for s in summaries for p in s["memory"]})
    for proc in procs:
        rows.append(
            (
                f"RSS {proc} MiB first -> last (ratio)",
                lambda s, p=proc: (
                    f"{s['memory'][p]['first_max_mib']:.0f} -> {s['memory'][p]['last_max_mib']:.0f} ({s['memory'][p]['ratio']:.2f})"
                    if p in s["memory"]
                    else "-"
                ),
            )
        )
    for proc in ("perceive", "map", "handover", "inspector"):
        rows.append(
            (
                f"CPU ms per frame: {proc}"
                + (" (per scan mapped)" if proc in ("map", "handover") else " (per frame sent)"),
                lambda s, p=proc: s["cpu_ms_per_frame"].get(p, "-"),
            )
        )
    rows += [
        ("memory flat", lambda s: "PASS" if s["memory_flat"] else "FAIL"),
        ("map points at the end", lambda s: s["map_points_end"]),
        ("load average 1 min mean / max", lambda s: f"{f(s['load1_mean'], 1)} / {f(s['load1_max'], 1)}"),
        ("wall s (start to stop), serve exit code", lambda s: f"{f(s['wall_s'], 0)}, {s['serve_rc']}"),
    ]
    cells = [[label] + [str(fn(s)) for s in summaries] for label, fn in rows]
    head = [""] + [s["segmenter"] for s in summaries]
    widths = [max(len(r[i]) for r in cells + [head]) for i in range(len(head))]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True))  # noqa: E731
    return "\n".join([line(head), line(["-" * w for w in widths])] + [line(r) for r in cells])


def plot(runs: list[dict[str, Any]], summaries: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(runs), figsize=(5.5 * len(runs), 7), squeeze=False, sharex="col")
    for col, (run, s) in enumerate(zip(runs, summaries, strict=True)):
        polls = run["polls"]
        t = [r["t_s"] for r in polls]
        ax = axes[0][col]
        for proc in sorted({k for r in polls for k in r["rss_mib"]}):
            ax.plot(t, [r["rss_mib"].get(proc, float("nan")) for r in polls], label=proc)
        ax.set_title(f"{s['segmenter']}: RSS per process")
        ax.set_ylabel("MiB")
        ax.legend(fontsize=7)
        ax = axes[1][col]
        lat = lambda r, k: ((r.get("map") or {}).get("latency") or {}).get(k, float("nan"))  # noqa: E731
        ax.plot(t, [lat(r, "p50_s") for r in polls], label="map latency p50")
        ax.plot(t, [lat(r, "p95_s") for r in polls], label="map latency p95")
        for field, budget, colour in (
            ("latency_geometry", bars.GEOMETRY_LATENCY_P95_S, "tab:green"),
            ("latency_labelled", bars.LABELLED_LATENCY_P95_S, "tab:red"),
        ):
            kind = field.split("_")[1]
            p95 = [((r.get("map") or {}).get(field) or {}).get("p95_s", float("nan")) for r in polls]
            ax.plot(t, p95, color=colour, linewidth=0.8, label=f"{kind} p95")
            ax.axhline(budget, color=colour, linestyle="--", label=f"{kind} budget {budget:g} s")
        ax.set_xlabel("s since start")
        ax.set_ylabel("s (last 1,000 scans)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recording", type=Path, help="simulator output or rosbag2 folder")
    ap.add_argument(
        "--from-json", type=Path, help="no run: summarise, print and plot the runs of a live.json written before"
    )
    ap.add_argument(
        "--duration", type=float, help="simulate a recording of this many seconds instead (procedural world)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--loop-to",
        type=float,
        help="replay the recording looped (re-stamped) up to this many seconds (loop_recording)",
    )
    ap.add_argument("--segmenters", default="oracle,fp32,int8")
    ap.add_argument("--fp32-model", type=Path, help="bundle of explorer model export --random-init")
    ap.add_argument("--int8-model", type=Path, help="bundle of explorer model export --random-init --int8")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--poll-s", type=float, default=5.0)
    ap.add_argument("--warmup-s", type=float, default=30.0)
    ap.add_argument("--window-s", type=float, default=60.0)
    ap.add_argument("--timeout-s", type=float, help="serve --timeout per segmenter (default 3 x the recording + 600 s)")
    ap.add_argument("--flat-ratio", type=float, default=bars.LIVE_OTHER_RSS_RATIO)
    ap.add_argument(
        "--set", dest="overrides", action="append", default=[], help="extra section.field=value for serve (repeatable)"
    )
    ap.add_argument("--variant", help="name of the saved result's configuration: docs/results/live-<variant>.json")
    results.add_arguments(ap)
    args = ap.parse_args()
    saved_run = results.start("live", variant=args.variant)

    args.out.mkdir(parents=True, exist_ok=True)
    if args.from_json:
        saved = json.loads(args.from_json.read_text())
        summaries = [
            summarise(
                run,
                saved["scans_in_bag"],
                saved["duration_s"],
                args.warmup_s,
                args.window_s,
                args.flat_ratio,
                looped=bool(saved.get("looped")),
            )
            for run in saved["runs"]
        ]
        report(saved["runs"], summaries, saved["host"], saved["recording"], saved["duration_s"], args.out)
        return
    if args.recording is None:
        if args.duration is None:
            raise SystemExit("give --recording DIR or --duration SECONDS")
        from explorer.mainjob import default_sim_config, ensure_recording

        args.recording, _ = ensure_recording(default_sim_config(args.seed, args.duration), REPO / "runs" / "cache")
    recording = args.recording.resolve()
    if args.loop_to:
        recording = loop_recording(
            recording, args.out / f"recording-{recording.name}-loop{args.loop_to:g}s", args.loop_to
        ).resolve()
    from explorer.inputs import resolve_input

    bag, _ = resolve_input(recording)
    bag_scans, duration_s = _bag_scans(bag), _recording_seconds(bag)
    import onnxruntime as ort

    cpu = next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        ),
        platform.processor(),
    )
    host = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "onnxruntime": ort.__version__,
        "providers": ort.get_available_providers(),
        "load_at_start": os.getloadavg(),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    print(
        f"recording {recording}: {bag_scans} scans over {duration_s:.1f} s; {host['cores']} cores ({cpu}), "
        f"load {host['load_at_start'][0]:.1f}, onnxruntime providers {host['providers']}",
        flush=True,
    )
    models = {"fp32": args.fp32_model, "int8": args.int8_model}
    runs, summaries = [], []
    for name in [s.strip() for s in args.segmenters.split(",") if s.strip()]:
        overrides = segmenter_overrides(name, models) + args.overrides
        print(f"{name}: serve --rate 1 {' '.join('--set ' + o for o in overrides)}", flush=True)
        run = run_one(
            name, recording, args.out / name, overrides, args.poll_s, timeout_s=args.timeout_s or duration_s * 3 + 600
        )
        runs.append(run)
        summaries.append(
            summarise(
                run, bag_scans, duration_s, args.warmup_s, args.window_s, args.flat_ratio, looped=bool(args.loop_to)
            )
        )
        (args.out / "live.json").write_text(
            json.dumps(
                {
                    "recording": str(recording),
                    "scans_in_bag": bag_scans,
                    "duration_s": duration_s,
                    "looped": bool(args.loop_to),
                    "host": host,
                    "summaries": summaries,
                    "runs": runs,
                },
                indent=1,
            )
        )
    report(runs, summaries, host, str(recording), duration_s, args.out)
    figures = {
        "recording": str(recording),
        "scans_in_bag": bag_scans,
        "duration_s": duration_s,
        "looped": bool(args.loop_to),
        "bars": bars.LIVE_BARS,
        "overrides": args.overrides,
        "host": host,
        "summaries": summaries,  # every poll stays in --out/live.json
    }
    print(f"saved {saved_run.save(figures, directory=args.results)}")


def report(runs: list[dict], summaries: list[dict], host: dict, recording: str, duration_s: float, out: Path) -> None:
    text = table(summaries)
    print(
        f"\nrecording {Path(recording).name}: {duration_s:.0f} s at rate 1; {host['cores']} cores ({host['cpu']}), "
        f"load at start {host['load_at_start'][0]:.1f}\n{text}"
    )
    mw = summaries[0]["memory_windows"] if summaries else {}
    print(
        f"memory flat: per process, max RSS of the last {mw.get('window_s')} s of the replay <= {mw.get('flat_ratio')}x the max of the "
        f"{mw.get('window_s')} s after a {mw.get('warmup_s')} s warm-up"
    )
    (out / "table.txt").write_text(text + "\n")
    plot(runs, summaries, out / "live.png")
    print(f"wrote {out / 'live.json'}, {out / 'live.png'}, {out / 'table.txt'}")


if __name__ == "__main__":
    main()
