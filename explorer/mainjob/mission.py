"""The main job's mission: `inspector listen` and `explorer serve` as separate OS processes on
loopback (or mutual TLS with `secure_config`), run by the one supervisor (explorer/supervisor.py)
until the Inspector acknowledged the last bundle, with the nodes' typed status polled for the
progress bar and the link timeline."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from explorer.config import MissionConfig
from explorer.mainjob.common import INSPECTOR_ID, ROOT, MainJobError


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
    made = subprocess.run(
        [str(ROOT / "deploy" / "tls" / "make-certs"), str(folder), "--explorer", robot, "--inspector", INSPECTOR_ID],
        capture_output=True,
        text=True,
    )
    if made.returncode != 0:
        raise MainJobError(f"deploy/tls/make-certs failed ({made.returncode}):\n{made.stderr[-2000:]}")
    return config.model_copy(
        update={
            "nodes": config.nodes.model_copy(
                update={
                    "tls_root_ca": folder / "ca.crt",
                    "tls_certificate": folder / f"{robot}.crt",
                    "tls_private_key": folder / f"{robot}.key",
                    "access_control": True,
                    "explorer_identities": [robot],
                    "inspector_identities": [INSPECTOR_ID],
                    "signing_key": folder / "bundle-signing.key",
                }
            )
        }
    )


def _inspector_security_args(config: MissionConfig) -> list[str]:
    """`inspector listen` options for a secured mission (secure_config's files), else none."""
    nodes = config.nodes
    if nodes.tls_root_ca is None:
        return []
    folder = nodes.tls_root_ca.parent
    args = [
        "--tls-ca",
        str(nodes.tls_root_ca),
        "--tls-cert",
        str(folder / f"{INSPECTOR_ID}.crt"),
        "--tls-key",
        str(folder / f"{INSPECTOR_ID}.key"),
    ]
    if nodes.signing_key is not None:
        args += ["--explorer-key", str(nodes.signing_key.with_suffix(".pub")), "--explorer-id", config.robot_id]
    return args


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
    from explorer.status import HandoverStatus, MapStatus, query_status
    from explorer.supervisor import Supervisor, SupervisorError, wait_for_router
    from explorer.transport import TlsFiles, open_session

    endpoint = config.nodes.endpoint
    # The processes run from the repository root: hand them absolute paths.
    recording, out, config_file = Path(recording).resolve(), Path(out).resolve(), Path(config_file).resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    state, inspector_out = out / "explorer_state", out / "inspector"
    n_scans = _bag_scans(recording / "bag")
    listen_cmd = [
        sys.executable,
        "-m",
        "inspector_stub",
        "listen",
        "--connect",
        endpoint,
        "--mission",
        config.mission_id,
        "--out",
        str(inspector_out),
        "--id",
        INSPECTOR_ID,
        "--eta",
        repr(config.inspector.eta_m),
        *_inspector_security_args(config),
    ]
    serve_cmd = [
        sys.executable,
        "-m",
        "explorer",
        "serve",
        "--input",
        str(recording),
        "--rate",
        repr(rate),
        "--endpoint",
        endpoint,
        "--state",
        str(state),
        "--mission",
        config.mission_id,
        "--config",
        str(config_file),
        "--exit-when-acked",
        INSPECTOR_ID,
        "--timeout",
        repr(timeout_s),
    ]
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
        with open_session(
            mode="client",
            connect=[endpoint],
            tls=TlsFiles.of(config.nodes),
            extra_json5={"connect/exit_on_failure": False, "connect/timeout_ms": -1},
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
