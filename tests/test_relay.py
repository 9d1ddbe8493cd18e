"""Breadcrumb relays on loopback (docs/relay.md), each process its own OS process and Zenoh
session: an Explorer (tests/relay_roles.py), `explorer relay` twice in a chain and
`inspector listen`.

* The chain fills from the Explorer, the Explorer goes away, an Inspector that only reaches
  the last relay completes and verifies the Explorer's signed version from it, and its ack is
  carried back to the Explorer when it returns (presence: the Explorer counts it live).
* A relay killed with -9 and restarted re-fetches nothing it held.
* A relay holding a corrupted chunk does not serve it; the Inspector gets that chunk verified.
* A relay refuses a bundle not signed by the Explorer's key.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ports import free_port
from relay_roles import EXPLORER, MISSION, build_mission_state

from explorer.handover.bundle import fetch_order
from explorer.handover.chunk_store import ChunkStore
from explorer.mission import Mission
from schema import codec
from schema.messages import HandoverBundle

ROOT = Path(__file__).parents[1]
ROLES = Path(__file__).with_name("relay_roles.py")
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def state(tmp_path_factory) -> Path:
    state = tmp_path_factory.mktemp("explorer_state")
    build_mission_state(state)
    return state


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def explorer(
    state: Path, port: int, timeout_s: float = 60, certs: Path | None = None, stay_s: float = 0.0
) -> subprocess.Popen:
    """The Explorer role: serves until inspector-1 acked (and `stay_s` passed), or timeout_s."""
    proto = "tls" if certs else "tcp"
    proc = subprocess.Popen(
        [sys.executable, str(ROLES), "explorer", f"{proto}/127.0.0.1:{port}", str(state), str(timeout_s)]
        + [str(certs) if certs else "-", "-", str(stay_s)],
        cwd=ROOT,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline().strip() == "published v1"
    return proc


def relay(
    state: Path, store: Path, upstream: int, listen: int, relay_id: str, log: Path, certs: Path | None = None
) -> subprocess.Popen:
    proto = "tls" if certs else "tcp"
    cmd = [sys.executable, "-m", "explorer", "relay", "--upstream", f"{proto}/127.0.0.1:{upstream}"]
    cmd += ["--listen", f"{proto}/127.0.0.1:{listen}", "--mission", MISSION, "--store", str(store)]
    cmd += ["--explorer-key", str(state / "bundle-signing.pub"), "--id", relay_id, "--explorer-id", EXPLORER]
    cmd += ["--set", "relay.ack_repeat_s=1.0"]
    if certs:  # mutual TLS on both hops, and the channel table's rules on the relay's own router
        cmd += ["--tls-ca", str(certs / "ca.crt"), "--tls-cert", str(certs / f"{relay_id}.crt")]
        cmd += ["--tls-key", str(certs / f"{relay_id}.key"), "--set", "nodes.access_control=true"]
        cmd += ["--set", "nodes.relay_identities=[relay-1,relay-2]"]
    return subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=log.open("w"), stderr=subprocess.STDOUT)


def inspector(state: Path, port: int, out: Path, log: Path, certs: Path | None = None) -> subprocess.Popen:
    proto = "tls" if certs else "tcp"
    extra = ["--explorer-key", str(state / "bundle-signing.pub"), "--explorer-id", EXPLORER]
    if certs:
        extra += ["--tls-ca", str(certs / "ca.crt"), "--tls-cert", str(certs / "inspector-1.crt")]
        extra += ["--tls-key", str(certs / "inspector-1.key")]
    spec = Mission(MISSION, f"{proto}/127.0.0.1:{port}", state)  # the Inspector dials the relay, not the Explorer
    cmd = spec.inspector(out, None, *extra, exit_after_version=1, connect=f"{proto}/127.0.0.1:{port}").cmd
    return subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=log.open("w"), stderr=subprocess.STDOUT)


def relay_status(store: Path) -> dict:
    try:
        return json.loads((store / "stats" / "relay.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def wait_complete(store: Path, version: int, timeout_s: float, proc: subprocess.Popen) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = relay_status(store)
        if status.get("bundle_version") == version and status.get("complete"):
            return status
        assert proc.poll() is None, f"the relay exited with {proc.returncode}"
        time.sleep(0.2)
    raise AssertionError(f"{store}: not complete after {timeout_s} s: {relay_status(store)}")


def stop(*procs: subprocess.Popen) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def the_bundle(state: Path) -> HandoverBundle:
    return codec.decode_as((state / "handover" / "latest_bundle.msgpack").read_bytes(), HandoverBundle)


def test_chain_serves_without_the_explorer_and_carries_the_ack_back(state, tmp_path):
    """Explorer -> relay-1 -> relay-2 fill up; the Explorer stops; an Inspector on relay-2
    completes from relay-2 alone; the Explorer comes back and records the ack (and counts the
    Inspector live) that the relays kept for it."""
    ports = [free_port() for _ in range(3)]
    bundle = the_bundle(state)
    payload = sum(t.n_bytes for t in bundle.tiles)
    e = explorer(state, ports[0])
    r1 = relay(state, tmp_path / "r1", ports[0], ports[1], "relay-1", tmp_path / "r1.log")
    r2 = relay(state, tmp_path / "r2", ports[1], ports[2], "relay-2", tmp_path / "r2.log")
    try:
        s1 = wait_complete(tmp_path / "r1", 1, 60, r1)
        s2 = wait_complete(tmp_path / "r2", 1, 60, r2)
        for s in (s1, s2):
            assert s["chunks_held"] == len({t.content_hash for t in bundle.tiles})
            assert s["store_bytes"] == payload
        e.send_signal(signal.SIGINT)
        e.wait(timeout=15)  # its links close with it: the relays route no query its way
        # The Explorer is gone: every chunk the Inspector gets comes from a relay.
        out = tmp_path / "inspector"
        i = inspector(state, ports[2], out, tmp_path / "inspector.log")
        assert i.wait(timeout=90) == 0, (tmp_path / "inspector.log").read_text()[-3000:]
        got = json.loads((out / "bundle.json").read_text())
        assert got["bundle_version"] == 1 and got["tiles"] == json.loads(bundle.model_dump_json())["tiles"]
        held = ChunkStore(out / "chunks")
        assert all(held.verify(t.content_hash) for t in bundle.tiles)  # every chunk re-hashed
        stats = json.loads((out / "inspector_stats.json").read_text())
        assert stats["completed_version"] == 1 and stats["fetched"] == len(bundle.tiles)
        assert not stats["errors"], stats["errors"]
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and relay_status(tmp_path / "r1").get("acks") != {"inspector-1": 1}:
            time.sleep(0.2)
        assert relay_status(tmp_path / "r1")["acks"] == {"inspector-1": 1}
        assert relay_status(tmp_path / "r2")["chunks_served"] >= len(bundle.tiles)
        # The Explorer returns: relay-1 delivers the ack it kept.
        e = explorer(state, ports[0], timeout_s=30)
        out_e, _ = e.communicate(timeout=60)
        result = json.loads(out_e.strip().splitlines()[-1])
        assert result["acks"] == {"inspector-1": 1}
        assert result["live"] == ["inspector-1"]
        # Nothing crossed a hop twice: each relay fetched each chunk once.
        for store in ("r1", "r2"):
            s = relay_status(tmp_path / store)
            assert s["chunks_fetched"] == len(bundle.tiles) and s["bytes_fetched"] == payload
    finally:
        stop(e, r1, r2)


def test_relay_killed_restarts_from_its_store_and_a_corrupt_chunk_is_not_served(state, tmp_path):
    """A relay killed with -9 and restarted fetches nothing it held. A chunk corrupted on its
    disk is not served (the store re-hashes every read): with the Explorer away the Inspector
    cannot complete; once the Explorer is back the relay fetches that one chunk again, and the
    Inspector ends with every chunk verified."""
    ports = [free_port() for _ in range(2)]
    bundle = the_bundle(state)
    e = explorer(state, ports[0], timeout_s=120)
    r1 = relay(state, tmp_path / "r1", ports[0], ports[1], "relay-1", tmp_path / "r1.log")
    i = None
    try:
        wait_complete(tmp_path / "r1", 1, 60, r1)
        r1.kill()
        r1.wait()
        stop(e)
        victim = fetch_order(bundle)[0].content_hash  # the first tile the Inspector asks for
        path = ChunkStore(tmp_path / "r1" / "chunks").path(victim)
        path.write_bytes(b"\x00" + path.read_bytes()[1:])
        r1 = relay(state, tmp_path / "r1", ports[0], ports[1], "relay-1", tmp_path / "r1b.log")
        out = tmp_path / "inspector"
        i = inspector(state, ports[1], out, tmp_path / "inspector.log")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not relay_status(tmp_path / "r1").get("errors", {}).get(
            "stored_chunk_corrupt"
        ):
            time.sleep(0.2)
        status = relay_status(tmp_path / "r1")
        assert status["errors"].get("stored_chunk_corrupt") == 1, status
        assert status["chunks_fetched"] == 0 and i.poll() is None  # no Explorer: the Inspector waits
        e = explorer(state, ports[0], timeout_s=60, stay_s=20)  # the ack kept by relay-1 arrives at once
        assert i.wait(timeout=90) == 0, (tmp_path / "inspector.log").read_text()[-3000:]
        held = ChunkStore(out / "chunks")
        assert all(held.verify(t.content_hash) for t in bundle.tiles)
        status = wait_complete(tmp_path / "r1", 1, 30, r1)
        assert status["chunks_fetched"] == 1, status  # only the corrupted chunk crossed again
    finally:
        stop(*(p for p in (e, r1, i) if p is not None))


def test_a_relay_that_forges_chunks_is_counted_and_skipped(state, tmp_path):
    """Explorer - relay-1 - a hostile relay - Inspector: the hostile one answers every chunk
    query, completely (so Zenoh asks it first: it is the nearest), with altered data. The
    Inspector counts each forged reply, asks every holder for that chunk (the `ask_all` retry),
    takes relay-1's genuine reply, and ends with every chunk verified."""
    ports = [free_port() for _ in range(3)]
    bundle = the_bundle(state)
    e = explorer(state, ports[0], timeout_s=90)
    r1 = relay(state, tmp_path / "r1", ports[0], ports[1], "relay-1", tmp_path / "r1.log")
    forger = i = None
    try:
        wait_complete(tmp_path / "r1", 1, 60, r1)
        stop(e)
        forger = subprocess.Popen(
            [sys.executable, str(ROLES), "forger", f"tcp/127.0.0.1:{ports[1]}", str(state), "60"]
            + [f"tcp/127.0.0.1:{ports[2]}"],
            cwd=ROOT,
            env=_env(),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert forger.stdout.readline().strip() == "forging"
        out = tmp_path / "inspector"
        i = inspector(state, ports[2], out, tmp_path / "inspector.log")
        assert i.wait(timeout=90) == 0, (tmp_path / "inspector.log").read_text()[-3000:]
        forged, _ = forger.communicate(input="\n", timeout=30)
        served = json.loads(forged.strip().splitlines()[-1])["served"]
        stats = json.loads((out / "inspector_stats.json").read_text())
        held = ChunkStore(out / "chunks")
        assert all(held.verify(t.content_hash) for t in bundle.tiles)
        assert stats["completed_version"] == 1 and stats["fetched"] == len(bundle.tiles)
        # Zenoh asked the forger first for most chunks (the nearest complete queryable; where it
        # chose relay-1's instead the forger was asked only on no retry): each forged reply the
        # Inspector read was refused by the hash check, and only that.
        assert served >= len(bundle.tiles) // 2, served
        assert set(stats["errors"]) == {"MalformedMessageError"}, stats["errors"]
        assert len(bundle.tiles) // 2 <= stats["errors"]["MalformedMessageError"] <= served
    finally:
        stop(*(p for p in (e, r1, forger, i) if p is not None))


def test_secured_relay_serves_and_one_the_acl_does_not_name_gets_nothing(state, tmp_path):
    """Mutual TLS and the routers' access control across a relay (docs/security.md): relay-1,
    named by the ACL, fills and serves an Inspector over TLS and carries its ack back; relay-9,
    with a certificate of the same mission CA that no rule names, gets no bundle and no chunk."""
    certs = tmp_path / "certs"
    subprocess.run(
        [str(ROOT / "deploy" / "tls" / "make-certs"), str(certs), "--relay", "relay-1", "--relay", "relay-9"],
        check=True,
        capture_output=True,
        timeout=60,
    )
    ports = [free_port() for _ in range(3)]
    bundle = the_bundle(state)
    e = explorer(state, ports[0], timeout_s=90, certs=certs)
    r1 = relay(state, tmp_path / "r1", ports[0], ports[1], "relay-1", tmp_path / "r1.log", certs)
    r9 = relay(state, tmp_path / "r9", ports[0], ports[2], "relay-9", tmp_path / "r9.log", certs)
    i = None
    try:
        wait_complete(tmp_path / "r1", 1, 60, r1)
        out = tmp_path / "inspector"
        i = inspector(state, ports[1], out, tmp_path / "inspector.log", certs)
        assert i.wait(timeout=90) == 0, (tmp_path / "inspector.log").read_text()[-3000:]
        assert all(ChunkStore(out / "chunks").verify(t.content_hash) for t in bundle.tiles)
        out_e, _ = e.communicate(timeout=60)
        assert json.loads(out_e.strip().splitlines()[-1])["acks"] == {"inspector-1": 1}
        # relay-9 was connected all along (its TLS handshake succeeds: same CA) but the ACL
        # forwarded nothing to it.
        s9 = relay_status(tmp_path / "r9")
        assert r9.poll() is None and s9["bundle_version"] == 0 and s9["chunks_held"] == 0, s9
        assert s9["hops_up"] >= 1, "relay-9 never reached the Explorer's router: the test proves nothing"
    finally:
        stop(*(p for p in (e, r1, r9, i) if p is not None))
