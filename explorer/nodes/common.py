"""What every Explorer process shares: its session, its presence token, its stats (logged
every `nodes.stats_log_s` and at exit, and served on `persephone/<mission>/<robot>/stats/<node>`),
the config it runs with (written to `<state>/config/<node>.yaml`); a clean stop on SIGINT/SIGTERM
is `explorer.cli_errors.stop_on_signals`, shared with the Inspector."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from explorer import channels
from explorer.acl import handover_acl, size_filters
from explorer.channels import Keys
from explorer.config import MissionConfig, dump_config
from explorer.files import write_atomic
from explorer.node_stats import NodeStats
from explorer.status import ProcessStatus
from explorer.transport import Mode, TlsFiles, connect_retry, local_endpoint, open_session

log = logging.getLogger(__name__)


def session_kwargs(config: MissionConfig, mode: Mode) -> dict[str, Any]:
    """`open_session` arguments of an Explorer process: the router listens on `nodes.endpoint`
    (with the access control, if on), the others connect to it on this machine; TLS from the
    nodes section (docs/security.md); all start from the `nodes.zenoh_config` file, if given."""
    nodes = config.nodes
    tls = TlsFiles.of(nodes)
    if nodes.access_control and tls.common_name() not in nodes.explorer_identities:
        # Else the router's ACL would silently deny this Explorer's own nodes.
        raise ValueError(
            f"{tls.certificate}: common name {tls.common_name()!r} is not in nodes.explorer_identities {nodes.explorer_identities}"
        )
    if nodes.access_control and tls.common_name() != config.robot_id:
        # The router lets an Explorer's certificate send only under its own name (a fleet, docs/fleet.md).
        raise ValueError(
            f"{tls.certificate}: common name {tls.common_name()!r} differs from robot_id {config.robot_id!r}: under access "
            "control an Explorer publishes only under its certificate's name"
        )
    if mode == "router":
        acl = (
            handover_acl(
                nodes.explorer_identities,
                nodes.inspector_identities,
                {"relay": nodes.relay_identities, "bridge": nodes.bridge_identities},
                ros_keys=list(nodes.ros_keys.values()),
            )
            if nodes.access_control
            else None
        )
        return {
            "listen": [nodes.endpoint],
            "tls": tls,
            "access_control": acl,
            "base": nodes.zenoh_config,
            "extra_json5": {"low_pass_filter": size_filters()},
        }
    return {"connect": [local_endpoint(nodes.endpoint)], "tls": tls, "base": nodes.zenoh_config}


@contextmanager
def node_session(
    config: MissionConfig, node: str, mode: Mode, stats: NodeStats, status: Callable[[], ProcessStatus] | None = None
):
    """Open the node's session (router: listens on the endpoint; client: connects to it),
    declare presence and the stats queryable (it answers `status()`, the node's typed status;
    without one its counters); yields (session, keys)."""
    endpoint = config.nodes.endpoint
    keys = Keys(config.mission_id)
    robot = config.robot_id
    kwargs = session_kwargs(config, mode)
    write_node_config(config, node)
    if mode != "router":
        # A client waits for its router (started later, or restarting after a crash) instead of
        # failing: the nodes may come up in any order.
        kwargs["extra_json5"] = connect_retry()
    status = status or (lambda: stats.status(robot=robot))

    def wire() -> dict[str, Any]:
        # Python values, not as_wire's JSON mode: an empty latency window's NaN stays NaN (json.dumps
        # writes it as readers have always parsed it).
        return {**status().model_dump(), "robot": robot, "node": node}

    with open_session(mode=mode, **kwargs) as session:

        def serve_stats(query) -> None:
            channels.reply(query, channels.channel("stats"), keys.stats(robot, node), json.dumps(wire()))

        queryable = channels.queryable(session, channels.channel("stats"), keys, serve_stats, robot=robot, node=node)
        token = channels.token(session, keys, robot, node)
        log.info("%s up: %s %s, mission %s", node, mode, endpoint, config.mission_id)
        done = threading.Event()
        logger = threading.Thread(
            target=_log_stats_every, args=(node, wire, config.nodes.stats_log_s, done), daemon=True
        )
        if config.nodes.stats_log_s > 0:
            logger.start()
        try:
            yield session, keys
        finally:
            done.set()
            token.undeclare()
            queryable.undeclare()
            final = wire()
            log.info("%s down: %s", node, json.dumps(final))
            _write_final_stats(config, node, final)


def _log_stats_every(node: str, wire: Callable[[], dict[str, Any]], period_s: float, done: threading.Event) -> None:
    """Log the node's status every `period_s` until `done`: a long mission's log shows it
    while it runs, not only at the end."""
    while not done.wait(period_s):
        try:
            log.info("%s stats: %s", node, json.dumps(wire()))
        except Exception as exc:  # a counter read mid-update must not end the logging
            log.warning("%s: stats not logged: %s", node, exc)


def write_node_config(config: MissionConfig, node: str) -> Path:
    """The config this node runs with, at `<state>/config/<node>.yaml` (each node its own file:
    run on their own, the nodes may be given different files or overrides). Reloads with
    `load_config`. Rewritten at every start, so after a restart it is the config in force."""
    path = config.nodes.state_dir / "config" / f"{node}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    dump_config(config, path)
    return path


def _write_final_stats(config: MissionConfig, node: str, final: dict[str, Any]) -> None:
    """The last counters, kept at `<state>/stats/<node>.json`: the stats queryable dies with the
    node, and a supervisor (the main job) reports them after the processes are gone."""
    try:
        folder = config.nodes.state_dir / "stats"
        folder.mkdir(parents=True, exist_ok=True)
        write_atomic(folder / f"{node}.json", json.dumps(final, indent=1).encode())
    except OSError as exc:  # reporting must not turn a clean stop into a crash
        log.warning("%s: could not write final stats: %s", node, exc)


def wait_for_node(session, keys: Keys, robot: str, node: str, timeout_s: float, stop: threading.Event) -> bool:
    """Block until `node`'s liveliness token is visible (or timeout / stop)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop.is_set():
        if list(channels.liveliness_get(session, keys, robot, node, timeout_s=1.0)):
            return True
        time.sleep(0.2)
    return False
