"""`explorer serve`: the Explorer's three processes on one machine, each its own OS process and
Zenoh session, started in dependency order (the handover node is the router the others connect
to), supervised, and stopped together."""

from __future__ import annotations

import logging
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from explorer.config import MissionConfig
from explorer.nodes.common import session_kwargs
from explorer.status import HandoverStatus, MapStatus, query_status
from explorer.transport import Keys, open_session

log = logging.getLogger(__name__)

ROUTER_START_S = 60.0  # how long the handover node's router may take to come up before serve fails


def _die_with_parent() -> None:
    """In the child before exec: get SIGTERM when serve dies, even by SIGKILL (Linux prctl), so
    no node outlives its supervisor."""
    import ctypes

    PR_SET_PDEATHSIG = 1
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _spawn(cmd: list[str]) -> subprocess.Popen:
    return subprocess.Popen(cmd, preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)


class ServeError(ConnectionError):
    """The Explorer's processes cannot run here (endpoint taken, router never came up). The
    message says what to do."""

    hint = ""


def _host_port(endpoint: str) -> tuple[str, str, int]:
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    return proto, host.strip("[]"), int(port)


def check_endpoint_free(endpoint: str) -> None:
    """Raise ServeError if something already listens on the router's endpoint (another serve,
    another program): the handover node's router would fail and its clients wait forever."""
    proto, host, port = _host_port(endpoint)
    kind = socket.SOCK_DGRAM if proto in ("udp", "quic") else socket.SOCK_STREAM
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, kind) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a TIME_WAIT remnant is not "taken"
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise ServeError(f"cannot listen on {endpoint}: {exc.strerror or exc} (another `explorer serve`, or another "
                             "program, holds the port): stop it or choose another --endpoint") from exc


def wait_for_router(endpoint: str, router: subprocess.Popen, timeout_s: float, what: str = "the handover node",
                    stopping: Callable[[], bool] = lambda: False, poll_s: float = 0.2) -> bool:
    """Until the router accepts TCP on `endpoint` (tcp/ and tls/; other protocols are not
    probed). Raises ServeError when `router` exits first or after `timeout_s`; returns False if
    `stopping()` turned true meanwhile (Ctrl-C), True once it is up."""
    proto, host, port = _host_port(endpoint)
    if host in ("0.0.0.0", "::"):
        host = "127.0.0.1" if host == "0.0.0.0" else "::1"
    deadline = time.monotonic() + timeout_s
    while not stopping():
        if router.poll() is not None:
            raise ServeError(f"{what} exited with {router.returncode} before its router on {endpoint} came up (see its log above)")
        if proto not in ("tcp", "tls"):
            return True
        try:
            with socket.create_connection((host, port), timeout=1.0):
                return True
        except OSError:
            if time.monotonic() > deadline:
                raise ServeError(f"no router on {endpoint} after {timeout_s:.0f} s: {what} is still starting or stuck") from None
            time.sleep(poll_s)
    return False


def _node_cmd(node: str, config_file: Path | None, overrides: list[str], cfg: MissionConfig, *extra: str) -> list[str]:
    cmd = [sys.executable, "-m", "explorer", "node", node, "--endpoint", cfg.nodes.endpoint, "--state", str(cfg.nodes.state_dir), "--mission", cfg.mission_id]
    if config_file:
        cmd += ["--config", str(config_file)]
    for item in overrides:
        cmd += ["--set", item]
    return cmd + list(extra)


EVERY_LIVE = "all"  # `--exit-when-acked all`: every Inspector the handover node counts as live


def handover_holders(handover: HandoverStatus, exit_when_acked: str) -> list[str]:
    """The Inspector ids `exit_when_acked` names: `all` = the handover node's live Inspectors
    (its stats' `inspectors.live`), else a comma-separated list of ids."""
    if exit_when_acked == EVERY_LIVE:
        return list(handover.inspectors.live)
    return [i for i in exit_when_acked.split(",") if i]


def acked_by_all(handover: HandoverStatus | None, exit_when_acked: str) -> list[str] | None:
    """Those of the named Inspectors that do not yet hold the handover node's last bundle
    version ([] = all do); None while there is nothing to wait on yet (no stats, no bundle,
    or `all` and no Inspector live). An Inspector gone but not yet for
    handover.reassign_after_s is still live: serve waits for the version that moves its areas."""
    if handover is None or handover.bundle_version <= 0:
        return None
    ids = handover_holders(handover, exit_when_acked)
    if not ids:
        return None
    return [i for i in ids if handover.acked.get(i) != handover.bundle_version]


def serve_all(cfg: MissionConfig, bag: Path, rate: float, config_file: Path | None, overrides: list[str],
              exit_when_acked: str | None = None, timeout_s: float = 3600.0, max_restarts: int = 3) -> int:
    """Run handover, map and perceive; after the replay, wait until the last graph is in a
    bundle, then until `exit_when_acked` acknowledged it (if given; `acked_by_all`) or Ctrl-C. A node that dies
    is started again on its state (up to `max_restarts` times each; docs/reliability.md: the map
    node resumes from its checkpoint and perceive's scan cache, the handover node from its
    store). Returns an exit code."""
    procs: dict[str, subprocess.Popen] = {}
    cmds: dict[str, list[str]] = {}
    restarts = dict.fromkeys(("handover", "map", "perceive"), 0)
    stopping = {"now": False}
    signal.signal(signal.SIGINT, lambda *_: stopping.update(now=True))
    signal.signal(signal.SIGTERM, lambda *_: stopping.update(now=True))
    keys, robot = Keys(cfg.mission_id), cfg.robot_id
    code = 0
    try:
        cmds["handover"] = _node_cmd("handover", config_file, overrides, cfg)
        cmds["map"] = _node_cmd("map", config_file, overrides, cfg)
        cmds["perceive"] = _node_cmd("perceive", config_file, overrides, cfg, "--input", str(bag), "--rate", str(rate))
        check_endpoint_free(cfg.nodes.endpoint)
        procs["handover"] = _spawn(cmds["handover"])
        if not wait_for_router(cfg.nodes.endpoint, procs["handover"], ROUTER_START_S, stopping=lambda: stopping["now"]):
            return 130
        # Bounded: a router that vanishes right now fails serve instead of hanging it (SIGINT
        # cannot interrupt a session that blocks in Zenoh's open).
        with open_session(mode="client", **session_kwargs(cfg, "client"),
                          extra_json5={"connect/exit_on_failure": True, "connect/timeout_ms": int(ROUTER_START_S * 1000)}) as session:
            procs["map"] = _spawn(cmds["map"])
            procs["perceive"] = _spawn(cmds["perceive"])
            deadline = time.monotonic() + timeout_s
            done = False
            mapper = handover = None
            while not stopping["now"] and time.monotonic() < deadline:
                time.sleep(0.5)
                dead = [n for n, p in procs.items() if p.poll() not in (None, 0) or (n != "perceive" and p.poll() is not None)]
                if any(restarts[n] >= max_restarts for n in dead):
                    log.error("node(s) %s exited unexpectedly, restarted %s times already", dead, {n: restarts[n] for n in dead})
                    code = 1
                    break
                for name in dead:
                    restarts[name] += 1
                    log.warning("%s exited with %s: starting it again on its state (restart %d of %d)", name, procs[name].returncode, restarts[name], max_restarts)
                    procs[name] = _spawn(cmds[name])
                    done = False  # whatever it adds must reach a bundle again
                if procs["perceive"].poll() is None:
                    continue
                if not done:
                    mapper, handover = query_status(session, keys, robot, "map"), query_status(session, keys, robot, "handover")
                    done = (isinstance(mapper, MapStatus) and isinstance(handover, HandoverStatus)
                            and mapper.all_published() and handover.bundle_for(mapper))
                    if done:
                        log.info("replay done: %d scans, bundle v%d out", mapper.frames, handover.bundle_version)
                        if exit_when_acked is None:
                            log.info("serving until Ctrl-C")
                    continue
                if exit_when_acked is not None:
                    handover = query_status(session, keys, robot, "handover")
                    waiting = acked_by_all(handover if isinstance(handover, HandoverStatus) else None, exit_when_acked)
                    if waiting == []:
                        log.info("%s hold bundle v%d: stopping", handover_holders(handover, exit_when_acked), handover.bundle_version)
                        break
            else:
                if not stopping["now"]:
                    alive = [n for n, p in procs.items() if p.poll() is None]
                    log.error("timed out after %.0f s: done=%s, running %s, map %s, handover %s", timeout_s, done, alive, mapper, handover)
                    code = 1
    finally:
        for name in ("perceive", "map", "handover"):
            proc = procs.get(name)
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
    return code
