"""The main job's mission: `inspector listen` and `explorer serve` as separate OS processes on
loopback (or mutual TLS with `secure_config`), run by the one supervisor (explorer/supervisor.py)
until the Inspector acknowledged the last bundle, with the nodes' typed status polled for the
progress bar and the link timeline."""

from __future__ import annotations

import json
import socket
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from explorer.config import MissionConfig
from explorer.mainjob.common import INSPECTOR_ID, ROOT, MainJobError
from explorer.mission import Mission, Security, commands_text


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def secure_config(config: MissionConfig, folder: Path) -> MissionConfig:
    """`config` with the handover secured as on two robots (docs/security.md): a mission CA, the
    Explorer's and the Inspector's certificates and the bundle-signing key made in `folder` by
    deploy/tls/make-certs, then mutual TLS, access control by certificate name and signed
    bundles switched on."""
    try:
        security = Security.make(folder, config.robot_id, [INSPECTOR_ID])
    except RuntimeError as exc:
        raise MainJobError(str(exc)) from exc
    return config.model_copy(update={"nodes": config.nodes.model_copy(update=security.nodes_settings())})


def _bag_scans(bag: Path) -> int:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        return max(
            (
                c.msgcount
                for c in reader.connections
                if c.msgtype == "sensor_msgs/msg/PointCloud2" and "ground_truth" not in c.topic
            ),
            default=0,
        )


def _tail(path: Path, n: int = 4000) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


def run_mission(
    recording: Path,
    out: Path,
    config: MissionConfig,
    config_file: Path,
    rate: float = 0.0,
    timeout_s: float = 480.0,
    progress: bool = True,
) -> dict[str, Any]:
    """Start the Inspector and the Explorer's `serve` as separate processes (on
    `config.nodes.endpoint`: plain TCP, or mutual TLS with secure_config's files), follow them
    until the Explorer exits (the Inspector acknowledged the last bundle), then stop the Inspector.
    Returns the link timeline and timings; raises MainJobError."""
    from tqdm import tqdm

    from explorer.channels import Keys
    from explorer.node_stats import query_status
    from explorer.status import HandoverStatus, MapStatus
    from explorer.supervisor import Supervisor, SupervisorError, wait_for_router
    from explorer.transport import TlsFiles, connect_retry, open_session

    endpoint = config.nodes.endpoint
    # The processes run from the repository root: hand them absolute paths.
    recording, out, config_file = Path(recording).resolve(), Path(out).resolve(), Path(config_file).resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    state, inspector_out = out / "explorer_state", out / "inspector"
    n_scans = _bag_scans(recording / "bag")
    security = Security.of_nodes(config.nodes, config.robot_id)
    mission = Mission(
        config.mission_id,
        endpoint,
        state,
        config_file=config_file,
        security=security,
        # Secured: every process is started with --secure, so a piece lost on the way is a refusal.
        profile="secure" if security is not None else None,
        logs=logs,
        cwd=ROOT,
    )
    listen = mission.inspector(inspector_out, INSPECTOR_ID, eta_m=config.inspector.eta_m)
    explorer = replace(
        mission.serve(recording, rate, exit_when_acked=INSPECTOR_ID, timeout_s=timeout_s), log=logs / "explorer.log"
    )
    (logs / "commands.txt").write_text(commands_text([listen, explorer]))
    keys, robot = Keys(config.mission_id), config.robot_id
    timeline: list[dict[str, Any]] = []
    t0 = time.monotonic()
    t_replayed = None
    seen_perceive = False
    with Supervisor() as procs:  # stops serve (its nodes with it), then the Inspector, however this ends
        inspector = listen.start(procs)
        serve = explorer.start(procs)
        try:
            wait_for_router(endpoint, serve, 60.0, what="explorer serve")
        except SupervisorError as exc:
            raise MainJobError(f"{exc}:\n{_tail(logs / 'explorer.log')}") from exc
        bar = tqdm(total=n_scans, desc="mission: replay -> map", unit="scan", disable=not progress)
        # The supervisor reads the nodes' stats as one of the Explorer's own clients (its identity when secured).
        with open_session(
            mode="client",
            connect=[endpoint],
            tls=TlsFiles.of(config.nodes),
            extra_json5=connect_retry(),
        ) as session:
            while serve.poll() is None:
                if inspector.poll() is not None:
                    raise MainJobError(
                        f"inspector exited with {inspector.returncode}:\n{_tail(logs / 'inspector.log')}"
                    )
                if time.monotonic() - t0 > timeout_s + 60:
                    raise MainJobError(
                        f"mission not done after {timeout_s + 60:.0f} s:\n{_tail(logs / 'explorer.log')}"
                    )
                time.sleep(1.0)
                row: dict[str, Any] = {"t_s": round(time.monotonic() - t0, 2)}
                status = {
                    node: query_status(session, keys, robot, node, timeout_s=1.0)
                    for node in ("perceive", "map", "handover")
                }
                row.update({node: s.as_wire() if s is not None else None for node, s in status.items()})
                timeline.append(row)
                mapper, handover = status["map"], status["handover"]
                seen_perceive = seen_perceive or status["perceive"] is not None
                if t_replayed is None and seen_perceive and status["perceive"] is None:
                    t_replayed = row["t_s"]  # perceive exits when its replay is over
                if isinstance(mapper, MapStatus):
                    bar.n = min(mapper.frames, n_scans) if n_scans else mapper.frames
                if isinstance(handover, HandoverStatus):
                    bar.set_postfix_str(
                        f"bundle v{handover.bundle_version}, acked {handover.acked.get(INSPECTOR_ID, 0)}"
                    )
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
    return {
        "endpoint": endpoint,
        "scans_in_bag": n_scans,
        "timeline": timeline,
        "seconds": {"mission": t_done, "replay": t_replayed if t_replayed is not None else float("nan")},
    }
