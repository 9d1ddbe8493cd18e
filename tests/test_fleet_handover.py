"""A fleet on one mission (issue 23 part 7, transport): two Explorers' real handover nodes
(`explorer node handover`, each its own router, fed by a stand-in map node: tests/fleet_roles.py)
and two `inspector listen --fleet` processes that connect to both routers, each its own OS
process and Zenoh session over loopback. Every area of both Explorers is planned by exactly one
live Inspector; once inspector-2 is SIGKILLed, both Explorers hand its areas to inspector-1, which
plans every area of both; restarted, inspector-2 gets areas of both again and resumes from each
Explorer's own chunk store, fetching nothing twice. And under access control, an Explorer's certificate cannot publish, serve
or declare presence under another Explorer's name. Waits are polls with deadlines; durations are
printed, never asserted."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fleet_roles import Fleet, running_fleet
from ports import free_port

from schema.messages import HandoverBundle, StandoffPlan

pytestmark = pytest.mark.slow

ROOT = Path(__file__).parents[1]
ROLES = Path(__file__).parent / "fleet_roles.py"
MISSION = "m-fleet"
EXPLORERS = {"explorer-a": 0.0, "explorer-b": 40.0}  # name -> the y of its drift (metres)
INSPECTORS = ["inspector-1", "inspector-2"]
KILLED = "inspector-2"
REASSIGN_AFTER_S = 3.0


def _read(path: Path):
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):  # not written yet, or mid-rewrite
        return None


def _bundle(out: Path, explorer: str) -> HandoverBundle | None:
    try:
        return HandoverBundle.model_validate_json((out / "explorers" / explorer / "bundle.json").read_text())
    except (FileNotFoundError, ValueError):
        return None


def _shares(outs: dict[str, Path], live: list[str]) -> dict[str, dict[str, list[int]]] | None:
    """Explorer -> {Inspector: areas it planned} when every live Inspector planned the same
    version of every Explorer, which assigns areas to exactly the live ones; else None."""
    fleets = {i: _read(outs[i] / "fleet.json") for i in live}
    if any(f is None or set(f) != set(EXPLORERS) for f in fleets.values()):
        return None
    shares = {}
    for explorer in EXPLORERS:
        versions = {fleets[i][explorer]["bundle_version"] for i in live}
        bundle = _bundle(outs[live[0]], explorer)
        if len(versions) != 1 or bundle is None or bundle.bundle_version != versions.pop():
            return None
        if [a.inspector_id for a in bundle.assignments] != live:
            return None
        shares[explorer] = {i: fleets[i][explorer]["planned_areas"] for i in live}
    return shares


def _wait(predicate, timeout_s: float, what: str, procs: dict):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for name, proc in procs.items():
            assert proc.poll() is None, f"{name} ended early (rc {proc.returncode})"
        if (got := predicate()) is not None:
            return got
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def test_two_explorers_two_inspectors_every_area_planned_once_and_reassigned(tmp_path, supervisor):
    with running_fleet(
        tmp_path, supervisor, MISSION, EXPLORERS, INSPECTORS, (f"handover.reassign_after_s={REASSIGN_AFTER_S}",)
    ) as fleet:
        _two_explorers_two_inspectors(tmp_path, fleet)
    # inspector-1 stopped cleanly: nothing refused, and its ROS 2 outputs carried both Explorers' maps
    outs = fleet.outs
    stats = _read(outs["inspector-1"] / "inspector_stats.json")
    assert stats["errors"] == {} and sorted(stats["explorers"]) == sorted(EXPLORERS), stats
    tiles = sum(len(_bundle(outs["inspector-1"], e).tiles) for e in EXPLORERS)
    assert stats["ros2"]["tiles_published"] >= tiles and stats["ros2"]["map_bytes_out"] > 0, stats["ros2"]


def _two_explorers_two_inspectors(tmp_path: Path, fleet: Fleet) -> None:
    """Both Explorers split their areas over both Inspectors; inspector-2 killed, then restarted."""
    procs, outs = fleet.procs, fleet.outs
    started = time.monotonic()
    # Both Explorers split their areas between the two Inspectors; each area planned once.
    shares = _wait(lambda: _shares(outs, INSPECTORS), 180, "both Explorers assigning to both Inspectors", procs)
    split_s = time.monotonic() - started
    for explorer, by_inspector in shares.items():
        planned = [a for areas in by_inspector.values() for a in areas]
        assert sorted(planned) == [10, 20, 30, 40] and len(planned) == len(set(planned)), (explorer, by_inspector)
        assert all(by_inspector.values()), f"{explorer} left an Inspector without areas: {by_inspector}"
    for i in INSPECTORS:
        plan = StandoffPlan.model_validate_json((outs[i] / "plan.json").read_text())
        record = _read(outs[i] / "fleet.json")
        want = {(e, a) for e in EXPLORERS for a in record[e]["planned_areas"]}
        got = {(s.explorer_id, t.area_id) for t in plan.targets for s in t.sources}
        assert got == want and [b.explorer_id for b in plan.bundles] == sorted(EXPLORERS)
        assert sorted(t.order for t in plan.targets) == list(range(len(plan.targets)))  # one tour
        # each Explorer's chunks in its own store under OUT/explorers/<name>/chunks
        for e in EXPLORERS:
            bundle = _bundle(outs[i], e)
            assert all((outs[i] / "explorers" / e / "chunks").glob("*")) and bundle.explorer_id == e

    # inspector-2 dies: each Explorer drops it after reassign_after_s and gives inspector-1 its areas.
    procs[KILLED].send_signal(signal.SIGKILL)
    procs[KILLED].wait(timeout=10)
    killed_at = time.monotonic()
    del procs[KILLED]
    alone = _wait(lambda: _shares(outs, ["inspector-1"]), 120, "both Explorers reassigning to inspector-1", procs)
    print(
        f"\nareas split between both Inspectors {split_s:.1f} s after start; both Explorers' areas with "
        f"inspector-1 {time.monotonic() - killed_at:.1f} s after the kill (reassign_after_s {REASSIGN_AFTER_S})"
    )
    for explorer, by_inspector in alone.items():
        assert by_inspector == {"inspector-1": [10, 20, 30, 40]}, (explorer, by_inspector)
    plan = StandoffPlan.model_validate_json((outs["inspector-1"] / "plan.json").read_text())
    assert {(s.explorer_id, s.deposit_id) for t in plan.targets for s in t.sources} == {
        (e, d) for e in EXPLORERS for d in (10, 20, 30, 40)
    }
    for explorer in EXPLORERS:
        log = (tmp_path / f"handover-{explorer}.log").read_text()
        assert f"Inspector {KILLED} gone for" in log, log[-2000:]

    # inspector-2 comes back on its folder: both Explorers give it areas again, and it resumes
    # from each Explorer's own chunk store (nothing of either map crosses the link again).
    fleet.start_inspector(KILLED)
    shares = _wait(lambda: _shares(outs, INSPECTORS), 120, "both Explorers assigning to both again", procs)
    assert all(all(by.values()) for by in shares.values()), shares
    for explorer in EXPLORERS:
        records = json.loads((outs[KILLED] / "explorers" / explorer / "versions.json").read_text())
        assert records and records[0]["fetched"] == 0 and records[0]["held"] == records[0]["hashes"], records


@pytest.fixture(scope="module")
def fleet_certs(tmp_path_factory) -> Path:
    """The mission CA with explorer-1 (the router), explorer-2 and inspector-1."""
    out = tmp_path_factory.mktemp("fleet-certs") / "mission"
    args = [str(ROOT / "deploy" / "tls" / "make-certs"), str(out), "--explorer", "explorer-1"]
    args += ["--inspector", "inspector-1", "--inspector", "explorer-2"]  # a client certificate with CN explorer-2
    subprocess.run(args, check=True, capture_output=True, text=True, timeout=60)
    return out


def test_an_explorer_certificate_cannot_publish_under_another_explorers_name(fleet_certs):
    from explorer.acl import handover_acl
    from explorer.channels import Keys
    from explorer.transport import TlsFiles, open_session

    keys = Keys("fleet-acl")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    tls = TlsFiles(fleet_certs / "ca.crt", fleet_certs / "explorer-1.crt", fleet_certs / "explorer-1.key")
    acl = handover_acl(["explorer-1", "explorer-2"], ["inspector-1"])
    seen: list[str] = []
    tokens: list[str] = []
    with open_session(mode="router", listen=[endpoint], tls=tls, access_control=acl) as router:
        subs = [
            router.declare_subscriber("persephone/**", lambda s: seen.append(str(s.key_expr))),
            router.liveliness().declare_subscriber(keys.alive_all(), lambda s: tokens.append(str(s.key_expr))),
        ]
        forger = subprocess.Popen(
            [sys.executable, str(ROLES), "forger", endpoint, str(fleet_certs)],
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert forger.stdout.readline().strip() == "done", forger.stderr.read()
            deadline = time.monotonic() + 30
            while keys.bundle("explorer-2") not in seen or keys.alive("explorer-2", "handover") not in tokens:
                assert time.monotonic() < deadline, f"explorer-2's own bundle and token never arrived: {seen} {tokens}"
                time.sleep(0.1)
            # Sent after every forgery on the same session: what was forged has arrived or been denied.
            answers = [
                r.ok.payload.to_bytes()
                for r in router.get(keys.chunk("explorer-1", "ab" * 32), timeout=2.0)
                if r.ok is not None
            ]
        finally:
            forger.stdin.close()
            forger.wait(timeout=30)
            for sub in subs:
                sub.undeclare()
    assert seen == [keys.bundle("explorer-2")], f"admitted under another Explorer's name: {seen}"
    assert set(tokens) == {keys.alive("explorer-2", "handover")}, tokens  # its own token, coming and going
    assert answers == [], "explorer-2 answered chunk queries of explorer-1"
