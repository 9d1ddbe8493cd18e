"""Long missions: every per-scan and per-version cost bounded by what changed (issues 12, 25).

Two runs over one long recording (see docs/scale.md for the commands that simulate it; nothing
here assumes a sensor configuration), each reported per minute of mission time:

1. **offline**: the map node's and the handover node's cores in this process, without Zenoh.
   Each scan is encoded as perceive sends it (untimed) and then costs what the map node spends
   on it: decoding the cloud and odometry, `MapCore.integrate`, and its share of the checkpoint
   (`MapCore.save` every `track.checkpoint_every_frames`, its CPU spread over the scans since the
   previous save). Every `nodes.publish_every_frames` scans a version: `MapCore.publish` +
   `HandoverCore.make_version`, each message through the codec as on the wire. At the end of
   every 5th minute (`--probe-every-min`) the robot stands still for a few scans (the last real scan's points and pose
   again, later stamps: scans that re-observe mapped ground and change no tile; what they changed
   is counted), a version is cut after them, and a *full* encode of the whole map (what every
   version cost before issue 12) is timed beside it.
2. **processes**: `explorer serve --rate R` + `inspector listen` as separate processes over
   loopback Zenoh; every 5 s the nodes' stats, the RSS and CPU seconds of every process. At
   `--rate 1` the replay is paced by the recording's stamps, and the newest scan stamp the map
   integrated is compared with wall time (the replay's lag).

The bars are constants of bench/bars.py, fixed before the run (issue 25): map CPU per scan,
last 5 minutes over first 5, median <= 1.3 and p95 <= 2.0 (per-scan values pooled per window);
CPU per version, median, last 5 over first 5, <= 1.3; checkpoint bytes per scan, last 5 over
first 5, <= 1.3; a version after scans that changed no tile <= 5 % of a full encode; map-node
resident growth per map voxel <= 400 B; through the processes at rate 1 the replay lag <= 5 s at
every poll and no frame dropped (at rate 0: wall time below the mission's).

    PYTHONPATH=. python bench/scale.py --recording runs/mine1200 [--out runs/scale] [--only offline|processes]
    [--rate 1] [--set locate.sync_slop_s=0.25 ...] [--variant NAME]
    PYTHONPATH=. python bench/scale.py --from-json runs/scale/scale.json   # grade and print a run again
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

from bench import bars, results  # noqa: E402


def _rss_mb(pid: int | None = None) -> float:
    import psutil

    return psutil.Process(pid or os.getpid()).memory_info().rss / 2**20


def _minute(stamp_ns: int, t0_ns: int) -> int:
    return int((stamp_ns - t0_ns) // 60_000_000_000)


def offline_cores(recording: Path, overrides: list[str], work: Path):
    """The mission config (state under `work`, numpy RANSAC, `overrides`), the recording's bag, and
    the Explorer's cores on it: (config, bag, Perception, MapCore, HandoverCore), as the processes
    would run them in one process without Zenoh."""
    from explorer.config import load_config
    from explorer.inputs import make_segmenter, resolve_input
    from explorer.nodes.handover_core import HandoverCore
    from explorer.nodes.map_core import MapCore
    from explorer.pipeline import Perception

    config = load_config(
        None, [f"nodes.state_dir={json.dumps(str(work / 'state'))}", "model.ransac_backend=numpy", *overrides]
    )
    bag, truth = resolve_input(recording)
    return config, bag, Perception(config, make_segmenter(config, truth)), MapCore(config), HandoverCore(config)


def perceived_scans(bag: Path, config, perception):
    """(frame index, AugmentedCloud, Odometry) of every frame of `bag` perception placed, as the
    perceive node sends them (frames it refuses are left out, as the node counts and drops them)."""
    from explorer.datasets.rosbag import open_recording
    from explorer.nodes.perceive_core import scan_messages
    from explorer.pipeline import PipelineError

    with open_recording(bag, config) as dataset:
        for index, frame in enumerate(dataset.frames()):
            try:
                scan = perception.perceive(frame, index)
            except PipelineError:
                continue
            yield (index, *scan_messages(scan, perception.prompts, perception.segmenter_description))


def offline(recording: Path, overrides: list[str], work: Path, probe_every_min: int = 5) -> dict:
    """Per minute of mission: scans, CPU per scan (median, p95), checkpoint bytes, versions with
    their CPU, tiles encoded and new chunk bytes, RSS; plus full-encode vs no-change versions."""
    from explorer.handover.bundle import store_map_tiles
    from explorer.handover.chunk_store import ChunkStore
    from schema import codec
    from schema.messages import AugmentedCloud, MapTiles, Odometry, SceneGraph

    config, bag, perception, mapper, handover = offline_cores(recording, overrides, work)
    every_save, every_publish = config.track.checkpoint_every_frames, config.nodes.publish_every_frames
    rows: dict[int, dict] = defaultdict(lambda: {"scan_cpu_s": [], "checkpoint_bytes": 0, "versions": [], "scans": 0})
    probes: list[dict] = []
    t0_ns = None
    wall0 = time.monotonic()
    held: set[str] = set()

    def version(minute: int) -> dict:
        """Publish, deliver and cut a version; CPU of each side, tiles encoded, new chunk bytes."""
        sent, fits = mapper.tiles_sent, mapper.mapping.model_fits
        c0 = time.process_time()
        blobs = {
            out.channel: codec.encode(
                out.message, mission_id=config.mission_id, sender=config.robot_id, seq=out.seq, stamp_ns=time.time_ns()
            )
            for out in mapper.publish()
        }
        c1 = time.process_time()
        encoded, points = handover.tiles.tiles_encoded, handover.tiles.points_encoded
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
            # a changed tile is encoded whole: its cost follows the tile's points, not the new ones
            "points_encoded": handover.tiles.points_encoded - points,
            "model_fits": mapper.mapping.model_fits - fits,  # deposits Model refitted (they changed)
            "tiles": len(handover.latest.tiles) if handover.latest else 0,
            "new_chunk_bytes": sum(t.n_bytes for t in new),
            "delta_bytes": len(blobs.get("map", b"")),
            "delta_tiles": mapper.tiles_sent - sent,
        }

    scan_minute: list[int] = []
    scan_cpu: list[float] = []  # decode + integrate, per scan
    saves: list[tuple[int, float]] = []  # (index into scan_cpu of the scan before the save, CPU s)
    versions: list[dict] = []
    last_real: tuple[AugmentedCloud, Odometry] | None = None

    def standing_still(minute: int, scans: int) -> dict:
        """The robot stops: `scans` real scans that re-observe mapped ground (the last scan's
        points and pose again, at later stamps), integrated as the map node does, then a version.
        Counts what they changed (tiles, boxes) beside the version's CPU."""
        cloud, odom = last_real
        revisions = dict(mapper.mapping.world_map.revisions)
        boxes = dict(mapper.mapping.box_revisions)
        taken = 0
        for k in range(1, scans + 1):
            stamp = cloud.stamp_ns + k * 1_000_000  # 1 ms apart: later than the last scan, before the next
            taken += mapper.integrate(
                10**9 + len(scan_cpu) + k,
                cloud.model_copy(update={"stamp_ns": stamp}),
                odom.model_copy(update={"stamp_ns": stamp}),
            )
        changed_tiles = mapper.mapping.world_map.changed_since(revisions)
        changed_boxes = sum(1 for b, r in mapper.mapping.box_revisions.items() if boxes.get(b) != r)
        same = version(minute)
        return {**same, "scans": taken, "tiles_changed_by_scans": len(changed_tiles), "boxes_changed": changed_boxes}

    for index, cloud, odom in perceived_scans(bag, config, perception):
        # perceive's side: encoded as on the wire (untimed); the map node's side: decoded (timed)
        blobs = [
            codec.encode(m, mission_id=config.mission_id, sender=config.robot_id, seq=index, stamp_ns=time.time_ns())
            for m in (odom, cloud)
        ]
        t0_ns = cloud.stamp_ns if t0_ns is None else t0_ns
        minute = _minute(cloud.stamp_ns, t0_ns)
        row = rows[minute]
        c0 = time.process_time()
        odom_in, cloud_in = codec.decode_as(blobs[0], Odometry), codec.decode_as(blobs[1], AugmentedCloud)
        mapper.integrate(index, cloud_in, odom_in)
        scan_cpu.append(time.process_time() - c0)
        scan_minute.append(minute)
        last_real = (cloud_in, odom_in)
        row["scans"] += 1
        frames = mapper.mapping.frames_done
        if frames % every_save == 0:
            before = mapper.checkpoint_bytes
            c0 = time.process_time()
            mapper.save()
            saves.append((len(scan_cpu) - 1, time.process_time() - c0))
            row["checkpoint_bytes"] += mapper.checkpoint_bytes - before
            for part in ("tile_bytes", "box_bytes", "core_bytes"):
                row[part] = row.get(part, 0) + getattr(mapper.last_checkpoint, part)
        if frames % every_publish == 0:
            versions.append(version(minute))
            row["versions"].append(versions[-1])
            if minute % probe_every_min == probe_every_min - 1 and not any(p["minute"] == minute for p in probes):
                # After real scans that changed no tile (the robot standing still), beside a
                # full encode of the whole map.
                still = standing_still(minute, min(every_publish, 10))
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
                        "no_change_cpu_s": still["publish_cpu_s"] + still["version_cpu_s"],
                        "no_change_tiles_encoded": still["tiles_encoded"],
                        "no_change_scans": still["scans"],
                        "no_change_tiles_changed": still["tiles_changed_by_scans"],
                        "no_change_delta_tiles": still["delta_tiles"],
                        "no_change_boxes_changed": still["boxes_changed"],
                    }
                )
                print(f"  minute {minute}: {probes[-1]}", flush=True)
        row["rss_mb"] = _rss_mb()
        row["voxels"] = len(mapper.mapping.world_map)
        row["boxes"] = len(mapper.mapping.deposit_map)
        row["wall_s"] = time.monotonic() - wall0
    mapper.save()
    # What the map node spends per scan: the decode and integration, plus the checkpoint saves'
    # CPU spread over the scans each covers (a save every `track.checkpoint_every_frames`).
    per_scan = bars.amortise(scan_cpu, saves)
    minutes_of = np.asarray(scan_minute)
    table = []
    for minute in sorted(rows):
        r = rows[minute]
        cpu = per_scan[minutes_of == minute]
        bare = np.asarray(scan_cpu)[minutes_of == minute]
        v = r["versions"]
        table.append(
            {
                "minute": minute,
                "scans": r["scans"],
                "scan_ms_median": 1e3 * float(np.median(cpu)),
                "scan_ms_p95": 1e3 * float(np.percentile(cpu, 95)),
                "integrate_ms_median": 1e3 * float(np.median(bare)),
                "checkpoint_cpu_s": float(sum(s for i, s in saves if scan_minute[i] == minute)),
                "checkpoint_bytes": r["checkpoint_bytes"],
                "checkpoint_bytes_per_scan": r["checkpoint_bytes"] / max(r["scans"], 1),
                **{f"checkpoint_{part}": r.get(part, 0) for part in ("tile_bytes", "box_bytes", "core_bytes")},
                "versions": len(v),
                "version_cpu_s": sum(x["publish_cpu_s"] + x["version_cpu_s"] for x in v),
                "model_plan_cpu_s": sum(x["publish_cpu_s"] for x in v),
                "tiles_encoded": sum(x["tiles_encoded"] for x in v),
                "points_encoded": sum(x["points_encoded"] for x in v),
                "model_fits": sum(x["model_fits"] for x in v),
                "delta_tiles": sum(x["delta_tiles"] for x in v),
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
        # every scan's minute and CPU (ms, checkpoints amortised) and every version: the bars pool these
        "scans": {"minute": scan_minute, "cpu_ms": np.round(1e3 * per_scan, 4).tolist()},
        "versions": [
            {
                "minute": x["minute"],
                "cpu_s": x["publish_cpu_s"] + x["version_cpu_s"],
                "model_plan_cpu_s": x["publish_cpu_s"],
                "delta_tiles": x["delta_tiles"],
                "points_encoded": x["points_encoded"],
                "model_fits": x["model_fits"],
            }
            for x in versions
        ],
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


def recording_facts(recording: Path) -> dict:
    """What the recording holds: bytes on disk, and the simulator's sensor settings when it is a
    simulator output (its sim_config.yaml): camera size and rate, LiDAR beams, columns and rate."""
    import yaml

    facts: dict = {"bytes_on_disk": _du(recording)}
    config = recording / "sim_config.yaml"
    if config.exists():
        tree = yaml.safe_load(config.read_text()) or {}
        keys = ("duration_s", "total_length_m", "camera_width", "camera_height", "camera_rate_hz")
        keys += ("lidar_beams", "lidar_columns", "lidar_rate_hz", "odom_rate_hz", "seed", "world")
        facts["sim"] = {k: tree[k] for k in keys if k in tree}
    return facts


def _du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.exists() else 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def processes(recording: Path, overrides: list[str], work: Path, rate: float = 0.0, poll_s: float = 5.0) -> dict:
    """serve (handover, map, perceive) + inspector listen at `rate` (0: as fast as possible, 1:
    real time); per poll the nodes' stats, every process's RSS and CPU seconds (user + system)."""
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
    serve_process = spec.serve(recording, rate, exit_when_acked="inspector-1", timeout_s=7200)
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
                cpu = {}
                try:
                    for child in psutil.Process(serve.pid).children():
                        cmd = child.cmdline()
                        if "node" in cmd:
                            name = cmd[cmd.index("node") + 1]
                            rss[name] = child.memory_info().rss / 2**20
                            times = child.cpu_times()
                            cpu[name] = times.user + times.system
                except psutil.Error:  # serve ending between two calls
                    pass
                row["rss_mb"], row["cpu_s"] = rss, cpu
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
        "rate": rate,
        "wall_s": wall,
        "serve_rc": serve.returncode,
        "samples": samples,
        "final": final,
        "inspector": inspector.as_wire() if inspector is not None else None,
    }


def processes_per_minute(samples: list[dict]) -> list[dict]:
    """Per wall minute of a processes run: scans the map integrated by its end, the replay lag
    at its last poll (bench.bars.replay_lag; NaN once the replay is over), the map process's CPU
    per scan integrated in it, voxels and map-node RSS at its end."""
    polled = [s for s in samples if s.get("map")]
    lag = bars.replay_lag([(s["t_s"], s["map"].get("last_stamp_ns", -1)) for s in polled])
    lag_at = {}
    seen = [s for s in polled if s["map"].get("last_stamp_ns", -1) >= 0]
    for s, value in zip(seen, lag, strict=False):
        lag_at[id(s)] = value
    out, previous = [], None
    for minute in sorted({int(s["t_s"] // 60) for s in polled}):
        inside = [s for s in polled if int(s["t_s"] // 60) == minute]
        end = inside[-1]
        during = [s for s in inside if id(s) in lag_at]  # the lag of the minute's last poll during the replay
        cpu, frames = (end.get("cpu_s") or {}).get("map", np.nan), end["map"].get("frames", 0)
        before = previous or {"cpu": np.nan, "frames": 0}
        if previous is None:  # the first minute: from the process's start
            before = {"cpu": 0.0, "frames": 0}
        out.append(
            {
                "minute": minute,
                "scans": frames,
                "lag_s": lag_at[id(during[-1])] if during else float("nan"),
                "map_cpu_ms_per_scan": 1e3 * (cpu - before["cpu"]) / (frames - before["frames"])
                if frames > before["frames"]
                else float("nan"),
                "voxels": end["map"].get("map_points", 0),
                "map_rss_mb": (end.get("rss_mb") or {}).get("map", float("nan")),
            }
        )
        previous = {"cpu": cpu, "frames": frames}
    return out


def report(result: dict, out: Path) -> dict:
    off = result.get("offline")
    if off:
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
        total = peak.get("map", np.nan) * 2**20 / max(voxels, 1)
        print(
            f"\nprocesses at rate {proc.get('rate', 0):g}: serve exit {proc['serve_rc']}, {proc['wall_s']:.0f} s wall for a "
            f"{result.get('mission_s', 0):.0f} s mission; {final.get('frames')} scans, {voxels} voxels; peak RSS MB "
            f"{json.dumps({k: round(v) for k, v in peak.items()})} (map: {total:.0f} B per voxel, process included)"
        )
        proc["per_minute"] = processes_per_minute(proc["samples"])
        print(f"{'wall min':>8} {'scans':>6} {'lag s':>6} {'map cpu ms/scan':>15} {'voxels':>9} {'map rss MB':>10}")
        for r in proc["per_minute"]:
            print(
                f"{r['minute']:>8} {r['scans']:>6} {r['lag_s']:>6.1f} {r['map_cpu_ms_per_scan']:>15.1f} "
                f"{r['voxels']:>9} {r['map_rss_mb']:>10.0f}"
            )
        hand = proc["final"].get("handover", {})
        print(
            f"  handover: bundle v{hand.get('bundle_version')}, tiles encoded {hand.get('tiles_encoded')}, reused {hand.get('tiles_reused')}; "
            f"inspector fetched {(proc['inspector'] or {}).get('fetched')} chunks, {(proc['inspector'] or {}).get('bytes_in')} bytes in"
        )
        print(
            f"  map: scan s {final.get('scan_seconds')}, checkpoint bytes {final.get('checkpoint_bytes')} in {final.get('checkpoint_saves')} saves"
        )
    measured = bars.scale_measured(off, proc, result.get("mission_s"))
    limits = dict(bars.SCALE_BARS)
    if proc and not proc.get("rate"):
        limits["replay_wall_over_mission"] = bars.REPLAY_WALL_OVER_MISSION_RATE0
    graded = bars.grade({k: v["value"] for k, v in measured.items()}, limits)
    print("\nbars (constants of bench/bars.py, fixed before the run):")
    for name, figure in measured.items():
        g = graded.get(name)
        value = figure["value"]
        shown = "n/a" if value is None or value != value else f"{value:.4g}"
        windows = (
            f" [minutes {figure['first_minutes']} vs {figure['last_minutes']}]" if "first_minutes" in figure else ""
        )
        verdict = f"  (bar {g['bar']:g}) {'met' if g['met'] else 'MISSED'}" if g else ""
        print(f"  {name:>34}: {shown}{windows}{verdict}")
    result["bars"] = {k: v["value"] for k, v in measured.items()}
    result["measured"], result["graded"] = measured, graded
    (out / "scale.json").write_text(json.dumps(result, indent=1, default=float))
    _plot(result, out / "scale.png")
    return graded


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
    ap.add_argument("--recording", type=Path, help="simulator output folder (bag/ + ground_truth.json)")
    ap.add_argument("--out", type=Path, default=Path("runs/scale"))
    ap.add_argument("--only", choices=["offline", "processes"])
    ap.add_argument(
        "--rate", type=float, default=0.0, help="the processes run's replay rate (0: as fast as possible, 1: real time)"
    )
    ap.add_argument(
        "--set", dest="overrides", action="append", default=[], help="config override for both runs (repeatable)"
    )
    ap.add_argument("--variant", help="name of the saved result's configuration: docs/results/scale-<variant>.json")
    results.add_arguments(ap)
    ap.add_argument(
        "--probe-every-min", type=int, default=5, help="the offline run's standing-still probe every this many minutes"
    )
    ap.add_argument("--from-json", type=Path, help="no run: grade and print the scale.json of an earlier run")
    args = ap.parse_args()
    if args.from_json:
        args.out.mkdir(parents=True, exist_ok=True)
        report(json.loads(args.from_json.read_text()), args.out)
        return
    run = results.start("scale", variant=args.variant)
    if args.recording is None:
        ap.error("--recording is required (or --from-json)")
    args.out.mkdir(parents=True, exist_ok=True)
    result: dict = {
        "recording": str(args.recording),
        "overrides": args.overrides,
        "load_before": os.getloadavg(),
        "mission_s": recording_seconds(args.recording),
        "recording_facts": recording_facts(args.recording),
    }
    if args.only != "processes":
        print("offline run ...", flush=True)
        result["offline"] = offline(
            args.recording.resolve(),
            args.overrides,
            Path(tempfile.mkdtemp(prefix="offline-", dir=args.out)),
            probe_every_min=args.probe_every_min,
        )
    if args.only != "offline":
        print("processes run ...", flush=True)
        result["processes"] = processes(
            args.recording.resolve(),
            args.overrides,
            Path(tempfile.mkdtemp(prefix="processes-", dir=args.out)),
            rate=args.rate,
        )
    result["load_after"] = os.getloadavg()
    report(result, args.out)
    print(f"saved {run.save(result, directory=args.results)}")


if __name__ == "__main__":
    main()
