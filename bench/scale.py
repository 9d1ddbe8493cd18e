"""Long missions: every per-scan and per-version cost bounded by what changed (issue 12).

Two runs over one long recording (a 30-minute, >= 1 km procedural mine; see docs/scale.md for
the command that simulates it), each reported per minute of mission time:

1. **offline**: the map node's and the handover node's cores in this process, without Zenoh
   (`MapCore.integrate` per scan, `MapCore.save` every `track.checkpoint_every_frames`,
   `MapCore.publish` + `HandoverCore.make_version` every `nodes.publish_every_frames`, each
   message through the codec as on the wire), so
   CPU time per scan, per checkpoint and per version is the code's own; at the end of every
   5 minutes a *full* encode of the whole map (what every version cost before) and a version in
   which no tile changed, side by side.
2. **processes**: `explorer serve --rate 0` + `inspector listen` as separate processes over
   loopback Zenoh, their stats polled every few seconds and the RSS of every process.

Bars (ratios within one run): map per-scan CPU, last 5 minutes over first 5, <= 1.3; a version
in which no tile changed <= 5% of a full encode; checkpoint bytes written per scan, last 5 over
first 5, <= 1.3; map-node resident growth per map voxel at most RSS_BYTES_PER_VOXEL; the mission replays
faster than real time through the processes.

    PYTHONPATH=. python bench/scale.py --recording runs/mine1200 [--out runs/scale] [--only offline|processes]
    [--set locate.sync_slop_s=0.25 ...]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script: bench.results

from bench import results  # noqa: E402

RSS_BYTES_PER_VOXEL = 400  # the map node's resident growth per voxel of the map, at most (bar)
BARS = {"scan_cost_last_over_first": 1.3, "no_change_over_full": 0.05, "checkpoint_bytes_last_over_first": 1.3}


def _rss_mb(pid: int | None = None) -> float:
    import psutil

    return psutil.Process(pid or os.getpid()).memory_info().rss / 2**20


def _minute(stamp_ns: int, t0_ns: int) -> int:
    return int((stamp_ns - t0_ns) // 60_000_000_000)


def offline(recording: Path, overrides: list[str], work: Path) -> dict:
    """Per minute of mission: scans, CPU per scan (median, p95), checkpoint bytes, versions with
    their CPU, tiles encoded and new chunk bytes, RSS; plus full-encode vs no-change versions."""
    from explorer.config import load_config
    from explorer.datasets.rosbag import open_recording
    from explorer.handover.bundle import store_map_tiles
    from explorer.handover.chunk_store import ChunkStore
    from explorer.inputs import make_segmenter, resolve_input
    from explorer.nodes.handover_core import HandoverCore
    from explorer.nodes.map_core import MapCore
    from explorer.nodes.perceive_core import scan_messages
    from explorer.pipeline import Perception, PipelineError
    from schema import codec
    from schema.messages import MapTiles, SceneGraph

    config = load_config(
        None, [f"nodes.state_dir={json.dumps(str(work / 'state'))}", "model.ransac_backend=numpy", *overrides]
    )
    bag, truth = resolve_input(recording)
    perception = Perception(config, make_segmenter(config, truth))
    mapper, handover = MapCore(config), HandoverCore(config)
    every_save, every_publish = config.track.checkpoint_every_frames, config.nodes.publish_every_frames
    rows: dict[int, dict] = defaultdict(lambda: {"scan_cpu_s": [], "checkpoint_bytes": 0, "versions": [], "scans": 0})
    probes: list[dict] = []
    t0_ns = None
    wall0 = time.monotonic()
    held: set[str] = set()

    def version(minute: int) -> dict:
        """Publish, deliver and cut a version; CPU of each side, tiles encoded, new chunk bytes."""
        c0 = time.process_time()
        blobs = {
            out.channel: codec.encode(
                out.message, mission_id=config.mission_id, sender=config.robot_id, seq=out.seq, stamp_ns=time.time_ns()
            )
            for out in mapper.publish()
        }
        c1 = time.process_time()
        encoded = handover.tiles.tiles_encoded
        if blobs:  # none when Model or Plan refused this map (counted by the core)
            handover.take_tiles(codec.decode_as(blobs["map"], MapTiles), codec.decode(blobs["map"]).envelope.seq)
            handover.take_graph(
                codec.decode_as(blobs["scene_graph"], SceneGraph), codec.decode(blobs["scene_graph"]).envelope.seq
            )
        bundle, _ = handover.make_version()
        c2 = time.process_time()
        new = [t for t in (bundle.tiles if bundle else []) if t.content_hash not in held]
        held.update(t.content_hash for t in new)
        return {
            "minute": minute,
            "publish_cpu_s": c1 - c0,
            "version_cpu_s": c2 - c1,
            "tiles_encoded": handover.tiles.tiles_encoded - encoded,
            "tiles": len(handover.latest.tiles) if handover.latest else 0,
            "new_chunk_bytes": sum(t.n_bytes for t in new),
            "delta_bytes": len(blobs.get("map", b"")),
        }

    with open_recording(bag, config) as dataset:
        for index, frame in enumerate(dataset.frames()):
            try:
                scan = perception.perceive(frame, index)
            except PipelineError:
                continue
            cloud, odom = scan_messages(scan, perception.prompts, perception.segmenter_description)
            t0_ns = scan.stamp_ns if t0_ns is None else t0_ns
            minute = _minute(scan.stamp_ns, t0_ns)
            row = rows[minute]
            c0 = time.process_time()
            mapper.integrate(index, cloud, odom)
            row["scan_cpu_s"].append(time.process_time() - c0)
            row["scans"] += 1
            frames = mapper.mapping.frames_done
            if frames % every_save == 0:
                before = mapper.checkpoint_bytes
                mapper.save()
                row["checkpoint_bytes"] += mapper.checkpoint_bytes - before
                for part in ("tile_bytes", "box_bytes", "core_bytes"):
                    row[part] = row.get(part, 0) + getattr(mapper.last_checkpoint, part)
            if frames % every_publish == 0:
                row["versions"].append(version(minute))
                if minute % 5 == 4 and not any(p["minute"] == minute for p in probes):
                    # The same map again, nothing changed, beside a full encode of the whole map.
                    same = version(minute)
                    c0 = time.process_time()
                    with tempfile.TemporaryDirectory(dir=work) as scratch:
                        store_map_tiles(mapper.mapping.world_map.points(), config.handover, ChunkStore(Path(scratch)))
                    full = time.process_time() - c0
                    probes.append(
                        {
                            "minute": minute,
                            "voxels": len(mapper.mapping.world_map),
                            "tiles": mapper.mapping.world_map.n_tiles,
                            "full_encode_cpu_s": full,
                            "no_change_cpu_s": same["publish_cpu_s"] + same["version_cpu_s"],
                            "no_change_tiles_encoded": same["tiles_encoded"],
                        }
                    )
                    print(f"  minute {minute}: {probes[-1]}", flush=True)
            row["rss_mb"] = _rss_mb()
            row["voxels"] = len(mapper.mapping.world_map)
            row["boxes"] = len(mapper.mapping.deposit_map)
            row["wall_s"] = time.monotonic() - wall0
    mapper.save()
    table = []
    for minute in sorted(rows):
        r = rows[minute]
        cpu = np.asarray(r["scan_cpu_s"])
        v = r["versions"]
        table.append(
            {
                "minute": minute,
                "scans": r["scans"],
                "scan_ms_median": 1e3 * float(np.median(cpu)),
                "scan_ms_p95": 1e3 * float(np.percentile(cpu, 95)),
                "checkpoint_bytes": r["checkpoint_bytes"],
                "checkpoint_bytes_per_scan": r["checkpoint_bytes"] / max(r["scans"], 1),
                **{f"checkpoint_{part}": r.get(part, 0) for part in ("tile_bytes", "box_bytes", "core_bytes")},
                "versions": len(v),
                "version_cpu_s": sum(x["publish_cpu_s"] + x["version_cpu_s"] for x in v),
                "model_plan_cpu_s": sum(x["publish_cpu_s"] for x in v),
                "tiles_encoded": sum(x["tiles_encoded"] for x in v),
                "new_chunk_bytes": sum(x["new_chunk_bytes"] for x in v),
                "delta_bytes": sum(x["delta_bytes"] for x in v),
                "rss_mb": r["rss_mb"],
                "voxels": r["voxels"],
                "boxes": r["boxes"],
                "wall_s": r["wall_s"],
            }
        )
    counts, times = mapper.mapping.relocalisation, mapper.mapping.stage_seconds["relocalise"]
    relocalise = {
        "revisit_scans": counts.revisit_scans,
        "accepted": counts.accepted,
        "rejected": counts.rejected,
        # wall time of the step on every scan; a registration is the top of it
        "relocalise_ms_max": 1e3 * times.max_s,
        "relocalise_total_s": times.total_s,
    }
    return {
        "per_minute": table,
        "probes": probes,
        "checkpoint_bytes_on_disk": _du(work / "state" / "map"),
        "relocalise": relocalise,
    }


def recording_seconds(recording: Path) -> float:
    """Duration of the recording's bag (first to last message), seconds."""
    from rosbags.highlevel import AnyReader

    from explorer.inputs import resolve_input

    bag, _ = resolve_input(recording)
    with AnyReader([bag]) as reader:
        return reader.duration * 1e-9


def _du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.exists() else 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def processes(recording: Path, overrides: list[str], work: Path, poll_s: float = 5.0) -> dict:
    """serve (handover, map, perceive) + inspector listen at rate 0; stats and RSS per poll."""
    import psutil

    from explorer.channels import Keys
    from explorer.mission import Mission
    from explorer.node_stats import query_status
    from explorer.status import read_status_file
    from explorer.supervisor import Supervisor, wait_for_router
    from explorer.transport import connect_retry, open_session

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    mission = "scale"
    logs = work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    spec = Mission(
        mission, endpoint, work / "state", overrides=("model.ransac_backend=numpy", *overrides), logs=logs, cwd=ROOT
    )
    listen = spec.inspector(work / "inspector")
    serve_process = spec.serve(recording, 0, exit_when_acked="inspector-1", timeout_s=7200)
    samples = []
    keys = Keys(mission)
    # SIGINT, then SIGKILL after 120 s: the nodes' final stats are written on a clean stop
    with Supervisor(stop_timeout_s=120.0) as procs:
        inspector = listen.start(procs)
        t0 = time.monotonic()
        serve = serve_process.start(procs)
        wait_for_router(endpoint, serve, 120.0, what="explorer serve")
        with open_session(mode="client", connect=[endpoint], extra_json5=connect_retry()) as session:
            while serve.poll() is None:
                time.sleep(poll_s)
                row = {"t_s": time.monotonic() - t0}
                for robot, node in (
                    ("explorer-1", "map"),
                    ("explorer-1", "handover"),
                    ("explorer-1", "perceive"),
                    ("inspector-1", "inspector"),
                ):
                    status = query_status(session, keys, robot, node, timeout_s=3.0)  # None: a node between restarts
                    row[node] = status.as_wire() if status is not None else None
                rss = {"inspector": _rss_mb(inspector.pid), "serve": _rss_mb(serve.pid)}
                for child in psutil.Process(serve.pid).children():
                    cmd = child.cmdline()
                    if "node" in cmd:
                        rss[cmd[cmd.index("node") + 1]] = child.memory_info().rss / 2**20
                row["rss_mb"] = rss
                samples.append(row)
                m = row.get("map") or {}
                print(
                    f"  t {row['t_s']:6.0f} s: map {m.get('frames', '?')} scans, {m.get('map_points', '?')} voxels, "
                    f"rss {json.dumps({k: round(v) for k, v in rss.items()})}",
                    flush=True,
                )
    wall = time.monotonic() - t0
    final = {
        n: status.model_dump()
        for n in ("map", "handover", "perceive")
        if (status := read_status_file(work / "state" / "stats" / f"{n}.json")) is not None
    }
    inspector = read_status_file(work / "inspector" / "inspector_stats.json")
    return {
        "wall_s": wall,
        "serve_rc": serve.returncode,
        "samples": samples,
        "final": final,
        "inspector": inspector.as_wire() if inspector is not None else None,
    }


def _ratio(rows: list[dict], key: str, minutes: int = 5) -> float:
    first = [r[key] for r in rows[:minutes]]
    last = [r[key] for r in rows[-minutes:]]
    return float(np.median(last) / np.median(first)) if first and last and np.median(first) > 0 else float("nan")


def report(result: dict, out: Path) -> dict:
    bars = {}
    off = result.get("offline")
    if off:
        rows = off["per_minute"][1:] if len(off["per_minute"]) > 10 else off["per_minute"]  # minute 0: warm-up
        print("\noffline (this process, CPU time), per minute of mission:")
        print(
            f"{'min':>4} {'scans':>5} {'scan ms':>8} {'p95':>7} {'ckpt B/scan':>11} {'tiles':>7} {'boxes':>7} "
            f"{'vers':>4} {'vers cpu s':>10} {'tiles enc':>9} {'new chunk B':>11} {'voxels':>9} {'boxes':>6} {'rss MB':>7}"
        )
        print(
            "     (ckpt B/scan: checkpoint bytes written per scan, of which tiles: world-map tile files, boxes: deposit box shards)"
        )
        for r in off["per_minute"]:
            print(
                f"{r['minute']:>4} {r['scans']:>5} {r['scan_ms_median']:>8.1f} {r['scan_ms_p95']:>7.1f} {r['checkpoint_bytes_per_scan']:>11.0f}"
                f" {r.get('checkpoint_tile_bytes', 0) / max(r['scans'], 1):>7.0f} "
                f"{r.get('checkpoint_box_bytes', 0) / max(r['scans'], 1):>7.0f} {r['versions']:>4}"
                f" {r['version_cpu_s']:>10.2f} {r['tiles_encoded']:>9} {r['new_chunk_bytes']:>11} {r['voxels']:>9} {r['boxes']:>6} {r['rss_mb']:>7.0f}"
            )
        print("\nfull encode of the whole map vs a version in which no tile changed (CPU s):")
        for p in off["probes"]:
            print(
                f"  minute {p['minute']:>3}: {p['voxels']:>9} voxels, {p['tiles']:>4} tiles: full "
                f"{p['full_encode_cpu_s']:.3f} s, no change {p['no_change_cpu_s']:.4f} s "
                f"({p['no_change_cpu_s'] / p['full_encode_cpu_s']:.4f}), {p['no_change_tiles_encoded']} tiles encoded"
            )
        if off.get("relocalise"):
            print(f"\nre-localisation on revisits: {json.dumps(off['relocalise'])}")
        bars["scan_cost_last_over_first"] = _ratio(rows, "scan_ms_median")
        bars["scan_p95_last_over_first"] = _ratio(rows, "scan_ms_p95")
        bars["checkpoint_bytes_last_over_first"] = _ratio(rows, "checkpoint_bytes_per_scan")
        bars["no_change_over_full"] = max(
            (p["no_change_cpu_s"] / p["full_encode_cpu_s"] for p in off["probes"]), default=float("nan")
        )
    proc = result.get("processes")
    if proc:
        final = proc["final"].get("map", {})
        voxels = final.get("map_points", 0)
        peak, first = {}, {}
        for s in proc["samples"]:
            for k, v in s["rss_mb"].items():
                peak[k] = max(peak.get(k, 0.0), v)
                first.setdefault(k, v)
        # What the map costs beyond the process itself (interpreter, numpy, Open3D: ~300 MB at
        # the first sample): resident growth per voxel mapped. The total per voxel beside it.
        bars["map_rss_growth_bytes_per_voxel"] = (
            (peak.get("map", np.nan) - first.get("map", np.nan)) * 2**20 / max(voxels, 1)
        )
        bars["map_rss_total_bytes_per_voxel"] = peak.get("map", np.nan) * 2**20 / max(voxels, 1)
        bars["replay_wall_over_mission"] = proc["wall_s"] / max(result.get("mission_s") or 1, 1)
        print(
            f"\nprocesses: serve exit {proc['serve_rc']}, {proc['wall_s']:.0f} s wall for a {result.get('mission_s', 0):.0f} s mission; "
            f"{final.get('frames')} scans, {voxels} voxels; peak RSS MB {json.dumps({k: round(v) for k, v in peak.items()})}"
        )
        hand = proc["final"].get("handover", {})
        print(
            f"  handover: bundle v{hand.get('bundle_version')}, tiles encoded {hand.get('tiles_encoded')}, reused {hand.get('tiles_reused')}; "
            f"inspector fetched {(proc['inspector'] or {}).get('fetched')} chunks, {(proc['inspector'] or {}).get('bytes_in')} bytes in"
        )
        print(
            f"  map: scan s {final.get('scan_seconds')}, checkpoint bytes {final.get('checkpoint_bytes')} in {final.get('checkpoint_saves')} saves"
        )
    print("\nbars:")
    limits = {**BARS, "map_rss_growth_bytes_per_voxel": RSS_BYTES_PER_VOXEL, "replay_wall_over_mission": 1.0}
    for name, value in bars.items():
        limit = limits.get(name)
        verdict = "" if limit is None else ("met" if value <= limit else "MISSED")
        print(f"  {name:>34}: {value:.4f}" + (f"  (bar <= {limit}) {verdict}" if limit is not None else ""))
    result["bars"] = bars
    (out / "scale.json").write_text(json.dumps(result, indent=1, default=float))
    _plot(result, out / "scale.png")
    return bars


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    off = result.get("offline")
    if off:
        rows = off["per_minute"]
        m = [r["minute"] for r in rows]
        axes[0, 0].plot(m, [r["scan_ms_median"] for r in rows], label="median")
        axes[0, 0].plot(m, [r["scan_ms_p95"] for r in rows], label="p95")
        axes[0, 0].set(title="map node CPU per scan", xlabel="mission minute", ylabel="ms")
        axes[0, 0].legend()
        axes[0, 1].plot(m, [r["checkpoint_bytes_per_scan"] / 1e3 for r in rows])
        axes[0, 1].set(title="checkpoint bytes written per scan", xlabel="mission minute", ylabel="kB")
        axes[1, 0].plot(m, [r["version_cpu_s"] / max(r["versions"], 1) for r in rows], label="Model+Plan+version")
        axes[1, 0].plot(
            [p["minute"] for p in off["probes"]],
            [p["full_encode_cpu_s"] for p in off["probes"]],
            "o-",
            label="full encode (before)",
        )
        axes[1, 0].set(title="CPU per version", xlabel="mission minute", ylabel="s")
        axes[1, 0].legend()
        axes[1, 1].plot(m, [r["rss_mb"] for r in rows], label="offline process")
    proc = result.get("processes")
    if proc and proc["samples"]:
        t = [s["t_s"] / 60 for s in proc["samples"]]
        for name in sorted({k for s in proc["samples"] for k in s["rss_mb"]}):
            axes[1, 1].plot(t, [s["rss_mb"].get(name, np.nan) for s in proc["samples"]], label=f"{name} (wall min)")
    axes[1, 1].set(title="resident memory", xlabel="minute", ylabel="MB")
    axes[1, 1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recording", type=Path, required=True, help="simulator output folder (bag/ + ground_truth.json)")
    ap.add_argument("--out", type=Path, default=Path("runs/scale"))
    ap.add_argument("--only", choices=["offline", "processes"])
    ap.add_argument(
        "--set", dest="overrides", action="append", default=[], help="config override for both runs (repeatable)"
    )
    ap.add_argument("--variant", help="name of the saved result's configuration: docs/results/scale-<variant>.json")
    results.add_arguments(ap)
    args = ap.parse_args()
    run = results.start("scale", variant=args.variant)
    args.out.mkdir(parents=True, exist_ok=True)
    result: dict = {
        "recording": str(args.recording),
        "overrides": args.overrides,
        "load_before": os.getloadavg(),
        "mission_s": recording_seconds(args.recording),
    }
    if args.only != "processes":
        print("offline run ...", flush=True)
        result["offline"] = offline(
            args.recording.resolve(), args.overrides, Path(tempfile.mkdtemp(prefix="offline-", dir=args.out))
        )
    if args.only != "offline":
        print("processes run ...", flush=True)
        result["processes"] = processes(
            args.recording.resolve(), args.overrides, Path(tempfile.mkdtemp(prefix="processes-", dir=args.out))
        )
    result["load_after"] = os.getloadavg()
    report(result, args.out)
    print(f"saved {run.save(result, directory=args.results)}")


if __name__ == "__main__":
    main()
