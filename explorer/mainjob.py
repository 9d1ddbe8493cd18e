"""The main job (`make run` -> `explorer demo`): one whole mission on one machine, run as it runs
on two robots, then scored and drawn.

1. simulate the embedded default mine (procedural, seed 0, 40 s), cached in `runs/cache/` under
   a digest of the simulator config;
2. start `inspector listen` and `explorer serve` (which starts the handover, map and perceive
   nodes) as separate OS processes, each with its own Zenoh session on loopback, as on two
   machines; the recording is replayed, the Inspector fetches and verifies the bundle, plans its
   stand-off poses and acknowledges; `serve --exit-when-acked` then stops the Explorer side and
   the Inspector is stopped with SIGINT. A third, read-only session of this process polls the
   nodes' stats queryables for the progress bar and the link timeline. With `secure`, the link
   is mutual TLS with access control and signed bundles, identities made for the run;
3. scores the bundle *the Inspector received* against the simulator's ground truth
   (`explorer.evaluate`), and writes summary.txt, metrics.json, PNG plots, an HTML report and
   a Rerun recording into `runs/<timestamp>/`.

The segmenter is the configured one: the *oracle* (simulator masks degraded like CLIPSeg)
unless `see.segmenter=clipseg` and `see.model_dir` name a bundle (docs/models.md).
"""

from __future__ import annotations

import hashlib
import json
import logging
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from explorer.config import MissionConfig, dump_config
from explorer.sim.config import SimConfig

log = logging.getLogger(__name__)

INSPECTOR_ID = "inspector-1"
ROOT = Path(__file__).resolve().parents[1]


class MainJobError(RuntimeError):
    """A process of the mission failed or the mission did not finish in time."""


@dataclass
class MainJobResult:
    out: Path
    summary: dict[str, Any]
    table: str
    seconds: dict[str, float] = field(default_factory=dict)


def default_sim_config(seed: int = 0, duration_s: float = 40.0) -> SimConfig:
    return SimConfig(world="procedural", seed=seed, duration_s=duration_s)


def simulator_digest() -> str:
    """Digest of the simulator's own source (explorer/sim/*.py): its ground truth changes with
    the code, not only with the config, and a cached mine must not outlive the code it came from."""
    h = hashlib.sha256()
    for path in sorted((Path(__file__).parent / "sim").glob("*.py")):
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def recording_key(sim: SimConfig) -> str:
    """Cache folder name: readable part + digest of every simulator field, the ground-truth
    format version and the simulator's code, so neither a changed config nor a changed
    simulator reuses a stale mine."""
    from explorer.sim.run import GT_VERSION

    blob = json.dumps({"sim": sim.model_dump(mode="json"), "gt": GT_VERSION, "code": simulator_digest()}, sort_keys=True)
    digest = hashlib.sha256(blob.encode()).hexdigest()[:8]
    world = Path(str(sim.world)).stem if sim.world not in ("procedural", "gm-kum") else sim.world
    return f"{world}-seed{sim.seed}-{sim.duration_s:g}s-{digest}"


def ensure_recording(sim: SimConfig, cache_dir: Path, progress: bool = True) -> tuple[Path, bool]:
    """The simulated recording for `sim`, from the cache or simulated now (into a temporary
    folder renamed at the end, so an interrupted simulation never leaves a half mine).
    Returns (folder with bag/ and ground_truth.json, whether it came from the cache)."""
    import shutil

    from explorer.sim.run import simulate

    target = Path(cache_dir) / recording_key(sim)
    if (target / "ground_truth.json").exists() and (target / "bag" / "metadata.yaml").exists():
        return target, True
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.parent.mkdir(parents=True, exist_ok=True)
    simulate(sim, partial, progress=progress)
    shutil.rmtree(target, ignore_errors=True)
    partial.rename(target)
    return target, False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def secure_config(config: MissionConfig, folder: Path) -> MissionConfig:
    """`config` with the handover secured as on two robots (docs/security.md): a mission CA, the
    Explorer's and the Inspector's certificates and the bundle-signing key made in `folder` by
    deploy/tls/make-certs, then mutual TLS, access control by certificate name and signed
    bundles switched on."""
    folder = Path(folder).resolve()
    robot = config.robot_id
    made = subprocess.run([str(ROOT / "deploy" / "tls" / "make-certs"), str(folder), "--explorer", robot, "--inspector", INSPECTOR_ID],
                          capture_output=True, text=True)
    if made.returncode != 0:
        raise MainJobError(f"deploy/tls/make-certs failed ({made.returncode}):\n{made.stderr[-2000:]}")
    return config.model_copy(update={"nodes": config.nodes.model_copy(update={
        "tls_root_ca": folder / "ca.crt", "tls_certificate": folder / f"{robot}.crt", "tls_private_key": folder / f"{robot}.key",
        "access_control": True, "explorer_identities": [robot], "inspector_identities": [INSPECTOR_ID],
        "signing_key": folder / "bundle-signing.key",
    })})


def _inspector_security_args(config: MissionConfig) -> list[str]:
    """`inspector listen` options for a secured mission (secure_config's files), else none."""
    nodes = config.nodes
    if nodes.tls_root_ca is None:
        return []
    folder = nodes.tls_root_ca.parent
    args = ["--tls-ca", str(nodes.tls_root_ca), "--tls-cert", str(folder / f"{INSPECTOR_ID}.crt"), "--tls-key", str(folder / f"{INSPECTOR_ID}.key")]
    if nodes.signing_key is not None:
        args += ["--explorer-key", str(nodes.signing_key.with_suffix(".pub")), "--explorer-id", config.robot_id]
    return args


def segmenter_description(config: MissionConfig) -> str:
    """One honest line on what produced the confidence maps."""
    see = config.see
    if see.segmenter == "oracle":
        return ("oracle: the simulator's ground-truth masks degraded the way CLIPSeg errs (no learned model ran); "
                "for the real CLIPSeg export a bundle (docs/models.md) and pass --segmenter clipseg --model DIR")
    weights = "?"
    try:
        from explorer.see.bundle import MODEL_JSON

        weights = json.loads((Path(see.model_dir) / MODEL_JSON).read_text()).get("weights", "?")
    except (OSError, ValueError, TypeError):
        pass
    note = " -- RANDOM weights: the scores below say nothing about the real model" if weights == "random" else ""
    return f"clipseg: ONNX bundle {see.model_dir} ({weights} weights){note}"


def _bag_scans(bag: Path) -> int:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        return max((c.msgcount for c in reader.connections if c.msgtype == "sensor_msgs/msg/PointCloud2" and "ground_truth" not in c.topic), default=0)


def _tail(path: Path, n: int = 4000) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


def run_mission(recording: Path, out: Path, config: MissionConfig, config_file: Path, rate: float = 0.0,
                timeout_s: float = 480.0, progress: bool = True) -> dict[str, Any]:
    """Start the Inspector and the Explorer's `serve` as separate processes (on
    `config.nodes.endpoint`: plain TCP, or mutual TLS with secure_config's files), follow them until the Explorer exits (the Inspector acknowledged the last bundle),
    then stop the Inspector. Returns the link timeline and timings; raises MainJobError."""
    from tqdm import tqdm

    from explorer.status import HandoverStatus, MapStatus, query_status
    from explorer.supervisor import Supervisor, SupervisorError, wait_for_router
    from explorer.transport import Keys, TlsFiles, open_session

    endpoint = config.nodes.endpoint
    # The processes run from the repository root: hand them absolute paths.
    recording, out, config_file = Path(recording).resolve(), Path(out).resolve(), Path(config_file).resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    state, inspector_out = out / "explorer_state", out / "inspector"
    n_scans = _bag_scans(recording / "bag")
    listen_cmd = [sys.executable, "-m", "inspector_stub", "listen", "--connect", endpoint, "--mission", config.mission_id,
                  "--out", str(inspector_out), "--id", INSPECTOR_ID, "--eta", repr(config.inspector.eta_m), *_inspector_security_args(config)]
    serve_cmd = [sys.executable, "-m", "explorer", "serve", "--input", str(recording), "--rate", repr(rate), "--endpoint", endpoint,
                 "--state", str(state), "--mission", config.mission_id, "--config", str(config_file),
                 "--exit-when-acked", INSPECTOR_ID, "--timeout", repr(timeout_s)]
    (logs / "commands.txt").write_text(" ".join(listen_cmd) + "\n" + " ".join(serve_cmd) + "\n")
    keys, robot = Keys(config.mission_id), config.robot_id
    timeline: list[dict[str, Any]] = []
    t0 = time.monotonic()
    t_replayed = None
    seen_perceive = False
    with Supervisor() as procs:  # stops serve (its nodes with it), then the Inspector, however this ends
        inspector = procs.start("inspector", listen_cmd, log=logs / "inspector.log", cwd=ROOT)
        serve = procs.start("serve", serve_cmd, log=logs / "explorer.log", cwd=ROOT)
        try:
            wait_for_router(endpoint, serve, 60.0, what="explorer serve")
        except SupervisorError as exc:
            raise MainJobError(f"{exc}:\n{_tail(logs / 'explorer.log')}") from exc
        bar = tqdm(total=n_scans, desc="mission: replay -> map", unit="scan", disable=not progress)
        # The supervisor reads the nodes' stats as one of the Explorer's own clients (its identity when secured).
        with open_session(mode="client", connect=[endpoint], tls=TlsFiles.of(config.nodes),
                          extra_json5={"connect/exit_on_failure": False, "connect/timeout_ms": -1}) as session:
            while serve.poll() is None:
                if inspector.poll() is not None:
                    raise MainJobError(f"inspector exited with {inspector.returncode}:\n{_tail(logs / 'inspector.log')}")
                if time.monotonic() - t0 > timeout_s + 60:
                    raise MainJobError(f"mission not done after {timeout_s + 60:.0f} s:\n{_tail(logs / 'explorer.log')}")
                time.sleep(1.0)
                row: dict[str, Any] = {"t_s": round(time.monotonic() - t0, 2)}
                status = {node: query_status(session, keys, robot, node, timeout_s=1.0) for node in ("perceive", "map", "handover")}
                row.update({node: s.as_wire() if s is not None else None for node, s in status.items()})
                timeline.append(row)
                mapper, handover = status["map"], status["handover"]
                seen_perceive = seen_perceive or status["perceive"] is not None
                if t_replayed is None and seen_perceive and status["perceive"] is None:
                    t_replayed = row["t_s"]  # perceive exits when its replay is over
                if isinstance(mapper, MapStatus):
                    bar.n = min(mapper.frames, n_scans) if n_scans else mapper.frames
                if isinstance(handover, HandoverStatus):
                    bar.set_postfix_str(f"bundle v{handover.bundle_version}, acked {handover.acked.get(INSPECTOR_ID, 0)}")
                bar.refresh()
            bar.n = timeline[-1]["map"]["frames"] if timeline and timeline[-1]["map"] else bar.n
            bar.total = max(bar.n, 1)  # pairs, not scans: a scan without an image in slop is never a frame
            bar.refresh()
        bar.close()
        t_done = time.monotonic() - t0
        if serve.returncode != 0:
            raise MainJobError(f"explorer serve exited with {serve.returncode}:\n{_tail(logs / 'explorer.log')}")
        if procs.stop("inspector") != 0:
            raise MainJobError(f"inspector exited with {inspector.returncode}:\n{_tail(logs / 'inspector.log')}")
    (out / "link_timeline.json").write_text(json.dumps(timeline, indent=0))
    return {"endpoint": endpoint, "scans_in_bag": n_scans, "timeline": timeline,
            "seconds": {"mission": t_done, "replay": t_replayed if t_replayed is not None else float("nan")}}


def restore_mapping(config: MissionConfig, state: Path):
    """The map node's final state (its checkpoint, written on stop): Fig. 5 data, the raw
    semantic cloud size and the deposit points with their confidence."""
    from explorer import map_checkpoint
    from explorer.pipeline import Mapping

    mapping = Mapping(config, config.nodes.map_voxel_m)
    folder = state / "map" / map_checkpoint.CHECKPOINT_DIR
    if map_checkpoint.load(folder, mapping, map_checkpoint.config_digest(config)) is None:
        raise MainJobError(f"the map node left no checkpoint in {state / 'map'}")
    return mapping


def map_confidence(map_xyz: np.ndarray, mapping, radius_m: float) -> np.ndarray:
    """(N,) float32 confidence per map point: that of the nearest deposit point within
    radius_m (deposit points carry c), else 0 (rock or never labelled)."""
    from scipy.spatial import cKDTree

    boxes = list(mapping.deposit_map.iter_boxes())
    out = np.zeros(len(map_xyz), np.float32)
    if not boxes or not len(map_xyz):
        return out
    pts = np.concatenate([b.points for b in boxes])
    conf = np.concatenate([b.confidence for b in boxes]).astype(np.float32)
    dist, idx = cKDTree(pts).query(map_xyz, distance_upper_bound=radius_m)
    hit = np.isfinite(dist)
    out[hit] = conf[idx[hit]]
    return out


def keyframes(recording: Path, config: MissionConfig, n: int) -> list[dict[str, Any]]:
    """n frames spread over the recording, segmented again with the mission's segmenter (same
    frame index, so the oracle draws the same imperfections as the perceive node did)."""
    from explorer.datasets.rosbag import open_recording
    from explorer.inputs import make_segmenter, resolve_input
    from explorer.pipeline import Perception

    if n <= 0:
        return []
    bag, truth = resolve_input(recording)
    perception = Perception(config, make_segmenter(config, truth))
    total = _bag_scans(bag)
    wanted = {int(i) for i in np.linspace(0, max(total - 2, 0), n).round()}
    frames = []
    with open_recording(bag, config) as dataset:
        for index, frame in enumerate(dataset.frames()):
            if index in wanted and frame.T_world_lidar is not None:
                conf = perception.segment(frame, index)
                T_world_camera = np.asarray(frame.T_world_lidar) @ np.linalg.inv(np.asarray(frame.T_camera_lidar))
                frames.append({"index": index, "stamp_ns": frame.image.stamp_ns, "image": frame.image.image, "confidence": conf,
                               "K": frame.image.camera.K, "T_world_camera": T_world_camera})
            if index >= max(wanted):
                break
    return frames


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:,.0f} {unit}" if unit == "B" else f"{n:,.1f} {unit}"
        n /= 1000
    return str(n)


def summarise(out: Path, recording: Path, config: MissionConfig, mission: dict[str, Any], gate_m: float = 1.0) -> tuple[dict[str, Any], Any, Any, Any]:
    """Evaluate the received bundle and gather bytes, link and pose statistics (JSON-ready).
    Returns (summary, bundle, plan, mapping)."""
    from explorer.evaluate import evaluate
    from explorer.handover.bundle import content_digest
    from explorer.report import predicted_deposits, truth_deposits
    from schema import codec
    from schema.messages import HandoverBundle, StandoffPlan

    state, insp = out / "explorer_state", out / "inspector"
    received = HandoverBundle.model_validate_json((insp / "bundle.json").read_text())
    sent = codec.decode_as((state / "handover" / "latest_bundle.msgpack").read_bytes(), HandoverBundle)
    plan = StandoffPlan.model_validate_json((insp / "plan.json").read_text())
    mapping = restore_mapping(config, state)
    metrics = evaluate(predicted_deposits(received), truth_deposits(recording / "ground_truth.json"), gate_m)
    node_stats = {p.stem: json.loads(p.read_text()) for p in sorted((state / "stats").glob("*.json"))}
    inspector_stats = json.loads((insp / "inspector_stats.json").read_text())
    graph_bytes = len(codec.encode(received.model_copy(update={"tiles": []}), mission_id=received.mission_id, sender=received.explorer_id, seq=0, stamp_ns=0))
    bundle_bytes = len(codec.encode(received, mission_id=received.mission_id, sender=received.explorer_id, seq=0, stamp_ns=0))
    tiles_bytes = sum(t.n_bytes for t in received.tiles)
    map_points = sum(t.n_points for t in received.tiles)
    raw = mapping.raw_semantic_bytes
    perceive = node_stats.get("perceive", {})
    summary = {
        "segmenter": segmenter_description(config),
        "recording": str(recording),
        "received_equals_sent": content_digest(received.scene_graph, received.polygons, received.tiles) == content_digest(sent.scene_graph, sent.polygons, sent.tiles)
        and received.bundle_version == sent.bundle_version,
        "bundle_version": received.bundle_version,
        "evaluation": metrics,
        "counts": {"scans_integrated": mapping.frames_done, "deposits": len(received.scene_graph.deposits), "polygons": len(received.polygons),
                   "areas": len(received.scene_graph.areas), "map_points": map_points, "map_tiles": len(received.tiles)},
        "bytes": {
            "raw_semantic_cloud": raw, "perceive_to_map_on_wire": perceive.get("bytes_out"),
            "bundle_graph_and_polygons": graph_bytes, "bundle_with_tile_list": bundle_bytes,
            "map_tiles_compressed": tiles_bytes, "map_raw_float32": 12 * map_points,
            "raw_over_bundle": raw / max(graph_bytes, 1), "raw_over_bundle_and_map": raw / max(graph_bytes + tiles_bytes, 1),
            "map_compression": 12 * map_points / max(tiles_bytes, 1),
        },
        "link": {"endpoint": mission["endpoint"], "nodes": node_stats, "inspector": inspector_stats,
                 "security": ("mutual TLS, access control by certificate name, Ed25519-signed bundles"
                              if config.nodes.access_control and config.nodes.signing_key is not None else "none (plain TCP)")},
        "seconds": mission["seconds"],
        "inspector_poses": [
            {"order": t.order, "deposit": f"{t.deposit_id}.{t.part}", "area": t.area_id, "position": [round(float(v), 3) for v in t.position],
             "heading": [round(float(v), 3) for v in t.heading], "viewpoints": len(t.viewpoints)}
            for t in sorted(plan.targets, key=lambda t: t.order)
        ],
        "areas": [{"area": a.area_id, "priority_rank": a.priority_rank, "deposits": len(a.deposit_ids), "density": a.density, "inspector": a.assigned_inspector}
                  for a in sorted(received.scene_graph.areas, key=lambda a: a.priority_rank)],
    }
    return summary, received, plan, mapping


def format_summary(summary: dict[str, Any]) -> str:
    """The printed table: fidelity, sizes, link, poses."""
    from explorer.evaluate import format_table

    b, c, link = summary["bytes"], summary["counts"], summary["link"]
    lines = [f"segmenter: {summary['segmenter']}", "",
             "== deposits found vs ground truth (received bundle v{}; identical to the one sent: {})".format(summary["bundle_version"], "yes" if summary["received_equals_sent"] else "NO"),
             format_table(summary["evaluation"]), "",
             f"== scene graph: {c['deposits']} deposits, {c['polygons']} polygons, {c['areas']} areas; map {c['map_points']:,} points in {c['map_tiles']} tiles",
             "== bytes",
             f"  raw semantic cloud (all projected points, {c['scans_integrated']} scans) {_fmt_bytes(b['raw_semantic_cloud']):>12}",
             f"  bundle: graph + polygons                   {_fmt_bytes(b['bundle_graph_and_polygons']):>12}   raw/bundle {b['raw_over_bundle']:,.0f}x",
             f"  map tiles (compressed)                     {_fmt_bytes(b['map_tiles_compressed']):>12}   vs float32 {_fmt_bytes(b['map_raw_float32'])} ({b['map_compression']:.1f}x)",
             f"  raw / (bundle + map)                       {b['raw_over_bundle_and_map']:>11,.0f}x",
             "== link (loopback Zenoh, separate processes and sessions: " + link["endpoint"] + ")",
             f"  security: {link['security']}"]
    lines.append(f"  {'process':<10}{'recv':>7}{'sent':>7}{'bytes in':>12}{'bytes out':>12}{'max lag s':>10}  errors")
    rows = [*link["nodes"].values(), link["inspector"]]
    for s in rows:
        lines.append(f"  {s.get('node', '?'):<10}{s.get('received', 0):>7}{s.get('sent', 0):>7}{_fmt_bytes(s.get('bytes_in', 0)):>12}{_fmt_bytes(s.get('bytes_out', 0)):>12}"
                     f"{s.get('max_lag_s', 0.0):>10.2f}  {s.get('errors') or '-'}")
    lines.append(f"  inspector fetched {link['inspector'].get('fetched', 0)} chunks, planned versions {link['inspector'].get('planned_versions')}")
    sec = summary["seconds"]
    lines.append(f"  mission wall time {sec['mission']:.1f} s (replay over after {sec['replay']:.1f} s)")
    lines.append("== Inspector stand-off poses (visit order)")
    lines.append(f"  {'#':>3} {'deposit':>8} {'area':>5}  {'position (m)':<26} {'heading':<22} {'views':>5}")
    for p in summary["inspector_poses"]:
        pos = "({:7.2f} {:7.2f} {:6.2f})".format(*p["position"])
        hd = "({:5.2f} {:5.2f} {:5.2f})".format(*p["heading"])
        lines.append(f"  {p['order']:>3} {p['deposit']:>8} {p['area']:>5}  {pos:<26} {hd:<22} {p['viewpoints']:>5}")
    return "\n".join(lines)


def run_main_job(config: MissionConfig, sim: SimConfig | None = None, out_root: Path = Path("runs"), cache_dir: Path = Path("runs/cache"),
                 out: Path | None = None, rate: float = 0.0, timeout_s: float = 480.0, n_keyframes: int = 4, gate_m: float = 1.0,
                 progress: bool = True, secure: bool = False) -> MainJobResult:
    """The whole main job; see the module docstring. Everything lands in `out` (default
    out_root/<UTC timestamp>). secure: the link with mutual TLS, access control and signed
    bundles, identities made for this run in `out/tls` (secure_config)."""
    from explorer.html_report import write_html_report
    from explorer.plots import plot_fig5, plot_top_view
    from explorer.report import truth_deposits
    from explorer.rerun_log import keyframe_strip, write_rrd

    if config.nodes.tls_root_ca is not None or config.nodes.access_control or config.nodes.signing_key is not None:
        raise MainJobError("the main job makes its own TLS identities and signing key: pass --secure instead of the "
                           "nodes.tls_*/access_control/signing_key settings (or run serve and listen by hand, docs/security.md)")
    sim = sim or default_sim_config()
    out = Path(out) if out is not None else Path(out_root) / time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    t = time.monotonic()
    recording, cached = ensure_recording(sim, cache_dir, progress)
    seconds["simulate" if not cached else "simulate (cached)"] = time.monotonic() - t
    print(f"recording: {recording} ({'cached' if cached else 'simulated now'})", flush=True)
    print(f"segmenter: {segmenter_description(config)}", flush=True)
    config_file = out / "config.yaml"
    # A fresh loopback port per run, so a second job (or a test) beside this one cannot cross it.
    nodes = config.nodes.model_copy(update={"state_dir": out.resolve() / "explorer_state",
                                            "endpoint": f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_port()}"})
    config = config.model_copy(update={"nodes": nodes})
    if secure:
        config = secure_config(config, out / "tls")
        print(f"link: mutual TLS, access control, signed bundles (identities in {out / 'tls'})", flush=True)
    dump_config(config, config_file)

    t = time.monotonic()
    mission = run_mission(recording, out, config, config_file, rate=rate, timeout_s=timeout_s, progress=progress)
    seconds["mission"] = time.monotonic() - t

    t = time.monotonic()
    summary, bundle, plan, mapping = summarise(out, recording, config, mission, gate_m)
    (out / "metrics.json").write_text(json.dumps(summary["evaluation"], indent=1, default=float))
    report = out / "report"
    fig5 = fig5_from_mapping(mapping, bundle, config.see.tau)
    images = [(p.name, c) for p, c in zip(plot_fig5(fig5, report), FIG5_CAPTIONS, strict=True)]
    truth = truth_deposits(recording / "ground_truth.json")
    map_xyz = mapping.world_map.points()
    plot_top_view(map_xyz, bundle, plan, truth, report / "top_view.png")
    images.insert(0, ("top_view.png", "Top view of the mine: the map from above, the received polygons by mineral (ground truth dashed), "
                      "areas with their priority rank, the Inspector's stand-off poses in visit order."))
    seconds["evaluate + plots"] = time.monotonic() - t

    t = time.monotonic()
    frames = keyframes(recording, config, n_keyframes)
    conf = map_confidence(map_xyz, mapping, radius_m=2 * config.nodes.map_voxel_m)
    rrd = write_rrd(out / "mission.rrd", map_xyz, conf, bundle, plan, frames, list(config.see.prompts))
    if keyframe_strip(frames, list(config.see.prompts), report / "keyframes.png") is not None:
        images.insert(1, ("keyframes.png", "Camera keyframes and the segmenter's confidence per prompt as heat maps "
                          f"({summary['segmenter'].split(':')[0]} segmenter; the same frames are in mission.rrd)."))
    seconds["rerun"] = time.monotonic() - t

    summary["seconds"].update({f"step {k}": v for k, v in seconds.items()})
    summary["outputs"] = {"rerun": rrd.name, "report": "report/report.html", "metrics": "metrics.json", "summary": "summary.txt"}
    table = format_summary(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    (out / "summary.txt").write_text(table + "\n")
    write_html_report(report, summary, images, table)
    return MainJobResult(out, summary, table, seconds)


FIG5_CAPTIONS = (
    "(a) Confidence of labelled vs unlabelled projected points (the map node sees no ground truth, so 'mineral' = labelled here).",
    "(b) Condensation: raw mineral points vs persistent deposits vs polygons over the scans.",
    "(c) Polygon area distribution of the received bundle.",
    "(d) RANSAC inlier ratio vs deposit size.",
)


def fig5_from_mapping(mapping, bundle, tau: float):
    from explorer.evaluate import Fig5Data

    polygons = bundle.polygons
    # The map node runs Model only when it publishes; Mapping's trace carries the polygon count
    # of the latest Model run forward between those scans.
    return Fig5Data(
        mapping.confidence_histogram(tau), mapping.trace,
        np.array([p.area_m2 for p in polygons], np.float64),
        np.array([p.n_points / max(p.inlier_ratio, 1e-12) for p in polygons], np.float64),
        np.array([p.inlier_ratio for p in polygons], np.float64),
    )
