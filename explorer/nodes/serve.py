"""`explorer serve`: the Explorer's three processes on one machine, each its own OS process and
Zenoh session, started in dependency order (the handover node is the router the others connect
to), supervised, and stopped together."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

from explorer import notify
from explorer.channels import Keys, liveliness_get
from explorer.config import MissionConfig
from explorer.mission import Mission
from explorer.node_stats import query_status
from explorer.nodes.common import session_kwargs
from explorer.status import INPUT_DAMAGED, HandoverStatus, MapStatus
from explorer.supervisor import Supervisor, check_endpoint_free, wait_for_router
from explorer.transport import connect_retry, open_session

log = logging.getLogger(__name__)

ROUTER_START_S = 60.0  # how long the handover node's router may take to come up before serve fails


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
    handover.reassign_after_s is still live: serve waits for the version that moves its areas;
    with `all`, also while the last version still assigns areas to an Inspector no longer live
    (the live set already dropped it, the version that moves its areas is being cut)."""
    if handover is None or handover.bundle_version <= 0:
        return None
    ids = handover_holders(handover, exit_when_acked)
    if not ids:
        return None
    if exit_when_acked == EVERY_LIVE and any(areas and i not in ids for i, areas in handover.assignments.items()):
        return None
    return [i for i in ids if handover.acked.get(i) != handover.bundle_version]


def nodes_up(session, keys: Keys, robot: str, nodes: Supervisor) -> bool:
    """Whether every node serve started is up: its presence token visible on the router (perceive
    may instead have finished its replay already). Serve tells systemd READY=1 at that point
    (explorer/notify.py; deploy/systemd/persephone-explorer.service is Type=notify)."""
    for node in nodes.children:
        if node == "perceive" and nodes.returncode(node) == 0:
            continue
        if not list(liveliness_get(session, keys, robot, node, timeout_s=1.0)):
            return False
    return True


def serve_all(
    cfg: MissionConfig,
    bag: Path,
    rate: float,
    config_file: Path | None,
    overrides: list[str],
    exit_when_acked: str | None = None,
    timeout_s: float = 3600.0,
    max_restarts: int = 3,
) -> int:
    """Run handover, map and perceive; after the replay, wait until the last graph is in a
    bundle, then until `exit_when_acked` acknowledged it (if given; `acked_by_all`) or Ctrl-C. A node that dies
    is started again on its state (up to `max_restarts` times each; docs/reliability.md: the map
    node resumes from its checkpoint and perceive's scan cache, the handover node from its
    store). Returns an exit code."""
    keys, robot = Keys(cfg.mission_id), cfg.robot_id
    handover_node, map_node, perceive_node = Mission.of_config(
        cfg, config_file, overrides, profile=cfg.security.profile
    ).nodes(bag, rate, max_restarts)
    check_endpoint_free(cfg.nodes.endpoint)
    code = 0
    last_line = None  # the one line serve ends on when its input let it map nothing or was damaged
    with Supervisor(handle_signals=True) as nodes:  # stops perceive, map, handover (SIGINT) however this ends
        router = handover_node.start(nodes)
        if not wait_for_router(cfg.nodes.endpoint, router, ROUTER_START_S, stopping=lambda: nodes.stopping):
            return 130
        # Bounded: a router that vanishes right now fails serve instead of hanging it (SIGINT
        # cannot interrupt a session that blocks in Zenoh's open).
        with open_session(
            mode="client",
            **session_kwargs(cfg, "client"),
            extra_json5=connect_retry(ROUTER_START_S),
        ) as session:
            map_node.start(nodes)
            perceive_node.start(nodes)
            deadline = time.monotonic() + timeout_s
            done = ready = False
            mapper = handover = None
            while not nodes.stopping and time.monotonic() < deadline:
                time.sleep(0.5)
                if not ready and nodes_up(session, keys, robot, nodes):
                    notify.ready(f"{', '.join(nodes.children)} up on {cfg.nodes.endpoint}")
                    ready = True
                dead = nodes.died(may_finish=("perceive",))  # perceive ends with its replay
                for name in dead:
                    if not nodes.restart(name):
                        log.error(
                            "%s exited with %s, restarted %d times already", name, nodes.returncode(name), max_restarts
                        )
                        return 1
                    done = False  # whatever it adds must reach a bundle again
                if nodes.returncode("perceive") is None:
                    continue
                refused = _replay_sent_nothing(cfg) if not done else None
                if refused is not None:  # nothing can map: say so now, not at the timeout
                    code, last_line = 2, refused
                    break
                if not done:
                    mapper, handover = (
                        query_status(session, keys, robot, "map"),
                        query_status(session, keys, robot, "handover"),
                    )
                    done = (
                        isinstance(mapper, MapStatus)
                        and isinstance(handover, HandoverStatus)
                        and mapper.all_published()
                        and handover.bundle_for(mapper)
                    )
                    if done:
                        log.info("replay done: %d scans, bundle v%d out", mapper.frames, handover.bundle_version)
                        if exit_when_acked is None:
                            log.info("serving until Ctrl-C")
                    continue
                if exit_when_acked is not None:
                    handover = query_status(session, keys, robot, "handover")
                    waiting = acked_by_all(handover if isinstance(handover, HandoverStatus) else None, exit_when_acked)
                    if waiting == []:
                        log.info(
                            "%s hold bundle v%d: stopping",
                            handover_holders(handover, exit_when_acked),
                            handover.bundle_version,
                        )
                        break
            else:
                if not nodes.stopping:
                    alive = [n for n in nodes.children if nodes.returncode(n) is None]
                    log.error(
                        "timed out after %.0f s: done=%s, running %s, map %s, handover %s",
                        timeout_s,
                        done,
                        alive,
                        mapper,
                        handover,
                    )
                    code = 1
            notify.stopping("stopping the nodes")
    if code == 0 and _replay_damaged(cfg):
        code = 2
        last_line = (
            f"input damaged: the replay of {bag} stopped at the damage (perceive's log says where); the bundle "
            "holds the frames before it"
        )
    if last_line is not None:  # after the nodes' own last log lines
        print(f"explorer: error: {last_line}", file=sys.stderr, flush=True)
    return code


def _replay_sent_nothing(cfg: MissionConfig) -> str | None:
    """The one line to end on when perceive's replay is over and it sent no scan at all (every
    frame refused, none paired, damage before the first): the map can never get one."""
    try:
        final = json.loads((cfg.nodes.state_dir / "stats" / "perceive.json").read_text())
    except (OSError, ValueError):
        return None
    if final.get("sent", 0) > 0:
        return None
    errors = final.get("errors", {})
    if errors.get(INPUT_DAMAGED):
        cause = "the input is damaged before its first frame"
    elif errors:
        cause = "every frame was refused (" + ", ".join(f"{n} {reason}" for reason, n in sorted(errors.items())) + ")"
    else:
        cause = "the recording yielded no camera + LiDAR frame"
    return (
        f"nothing mapped: perceive's replay sent no scan: {cause}; its log above says why (`explorer run` on the "
        "same input names the cause and the fix in one line, docs/own-data.md)"
    )


def _replay_damaged(cfg: MissionConfig) -> bool:
    """Whether perceive's replay stopped at damaged input (its final stats, written as it exits)."""
    try:
        final = json.loads((cfg.nodes.state_dir / "stats" / "perceive.json").read_text())
    except (OSError, ValueError):
        return False
    return bool(final.get("errors", {}).get(INPUT_DAMAGED))
