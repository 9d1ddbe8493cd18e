"""Security of the handover (docs/security.md), with real Zenoh sessions in separate processes on
loopback: mutual TLS with certificates from deploy/tls/make-certs, the router's access control by
certificate common name, and Ed25519-signed bundles checked by the Inspector."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ports import free_port

from explorer.acl import handover_acl
from explorer.mission import Mission as MissionSpec
from explorer.mission import Security
from explorer.supervisor import Supervisor
from explorer.transport import TlsFiles, zenoh_config

ROOT = Path(__file__).parents[1]
ROLES = Path(__file__).with_name("security_roles.py")
MAKE_CERTS = ROOT / "deploy" / "tls" / "make-certs"
INTRUDERS = ["no_cert", "other_ca", "unknown_cn", "inspector_2", "plain_tcp"]


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> tuple[Path, Path]:
    """The mission's identities, and a second CA's (an attacker's) with the same names."""
    root = tmp_path_factory.mktemp("certs")
    mission, other = root / "mission", root / "other"
    for out, names in ((mission, ["inspector-1", "inspector-2", "visitor-1"]), (other, ["inspector-1"])):
        args = [str(MAKE_CERTS), str(out)] + [a for n in names for a in ("--inspector", n)]
        subprocess.run(args, check=True, capture_output=True, text=True, timeout=60)
    return mission, other


def _role(*args: str, log: Path | None = None) -> subprocess.Popen:
    err = log.open("w") if log else subprocess.PIPE
    return subprocess.Popen(
        [sys.executable, str(ROLES), *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True
    )


def _last_json(proc: subprocess.Popen, timeout: float) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def _wait_for(path: Path, timeout: float) -> None:
    deadline = time.time() + timeout
    while not path.exists():
        assert time.time() < deadline, f"{path} did not appear in {timeout} s"
        time.sleep(0.1)


def test_make_certs_makes_a_ca_named_identities_and_no_key_in_git(certs):
    mission, _ = certs
    for name in ("ca", "explorer-1", "inspector-1", "inspector-2"):
        assert (mission / f"{name}.crt").is_file()
    for name in ("explorer-1", "inspector-1"):
        subject = subprocess.run(
            ["openssl", "x509", "-in", str(mission / f"{name}.crt"), "-noout", "-subject"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert f"CN = {name}" in subject or f"CN={name}" in subject
        verified = subprocess.run(
            ["openssl", "verify", "-CAfile", str(mission / "ca.crt"), str(mission / f"{name}.crt")],
            capture_output=True,
            text=True,
        )
        assert verified.returncode == 0, verified.stdout + verified.stderr
    assert all((p.stat().st_mode & 0o077) == 0 for p in mission.glob("*.key"))
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    assert not [f for f in tracked if f.endswith((".key", ".pem")) and "tests/data" not in f]


def test_tls_config_refuses_plain_endpoints_and_missing_files(certs, tmp_path):
    mission, _ = certs
    tls = TlsFiles(mission / "ca.crt", mission / "inspector-1.crt", mission / "inspector-1.key")
    with pytest.raises(ValueError, match="tls/HOST:PORT"):
        zenoh_config(connect=["tcp/127.0.0.1:7447"], tls=tls)
    with pytest.raises(FileNotFoundError, match="make-certs"):
        zenoh_config(
            connect=["tls/127.0.0.1:7447"], tls=TlsFiles(tmp_path / "ca.crt", tls.certificate, tls.private_key)
        )
    with pytest.raises(ValueError, match="certificate"):
        zenoh_config(listen=["tcp/127.0.0.1:7447"], access_control=handover_acl(["explorer-1"], ["inspector-1"]))
    conf = zenoh_config(
        connect=["tls/127.0.0.1:7447"], tls=tls, access_control=handover_acl(["explorer-1"], ["inspector-1"])
    )
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]


@pytest.fixture(scope="module")
def intrusion(certs, tmp_path_factory) -> dict:
    """One TLS + ACL Explorer router with signed bundles, a real `inspector listen` over mutual
    TLS, and every kind of intruder trying its luck while both run."""
    mission, other = certs
    work = tmp_path_factory.mktemp("intrusion")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    explorer = _role("explorer", endpoint, str(mission), str(work), log=work / "explorer.log")
    out = work / "inspector"
    procs = Supervisor(stop_timeout_s=30.0)
    spec = MissionSpec("sec-mission", endpoint, work / "state", security=Security(mission), logs=work, cwd=ROOT)
    listen = spec.inspector(out).start(procs)
    try:
        assert explorer.stdout.readline().strip() == "published v1"
        _wait_for(out / "plan.json", 60)
        intruders = [
            _role("intruder", kind, endpoint, str(mission), str(other), "12", log=work / f"{kind}.log")
            for kind in INTRUDERS
        ]
        results = {}
        for proc in intruders:
            r = _last_json(proc, 90)
            results[r["kind"]] = r
        # The sentinel: a genuine v2 put after every intruder is done. Once the Inspector planned
        # it, whatever an intruder got through would have reached it before.
        (work / "sentinel").touch()
        assert explorer.stdout.readline().strip() == "published v2"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and json.loads((out / "plan.json").read_text()).get("bundle_version") != 2:
            time.sleep(0.2)
        listen.send_signal(signal.SIGINT)
        listen.wait(timeout=30)
        (work / "stop").touch()
        served = _last_json(explorer, 30)
    finally:
        for proc in (listen, explorer):
            if proc.poll() is None:
                proc.kill()
        procs.stop_all()  # closes the Inspector's log
    return {
        "intruders": results,
        "explorer": served,
        "inspector": json.loads((out / "inspector_stats.json").read_text()),
        "inspector_log": (work / "inspector.log").read_text(),
        "plan": json.loads((out / "plan.json").read_text()),
    }


def test_signed_mtls_handover_completes(intrusion):
    inspector, explorer = intrusion["inspector"], intrusion["explorer"]
    assert inspector["planned_versions"] == [1, 2], intrusion["inspector_log"][-3000:]
    assert inspector["errors"] == {} and inspector["fetched"] > 0
    assert intrusion["plan"]["bundle_version"] == 2 and intrusion["plan"]["targets"]
    assert explorer["acks"] == {"inspector-1": 2}
    assert "signatures are NOT checked" not in intrusion["inspector_log"]


@pytest.mark.parametrize("kind", ["no_cert", "other_ca", "plain_tcp"])
def test_peer_without_a_valid_certificate_receives_nothing_and_injects_nothing(intrusion, kind):
    got = intrusion["intruders"][kind]
    assert got["connected"] is False, got
    assert got["bundles"] == got["chunks"] == got["anything"] == 0, got


def test_mission_certificate_unknown_to_the_acl_gets_nothing(intrusion):
    got = intrusion["intruders"]["unknown_cn"]
    # Its certificate is the mission CA's: the TLS link is up (else "nothing" would prove nothing),
    # and the access control, which names no such identity, lets nothing through either way.
    assert got["connected"] is True, got
    assert got["bundles"] == got["chunks"] == got["anything"] == 0, got


def test_inspector_identity_may_read_but_cannot_publish_a_bundle_or_ack_for_another(intrusion):
    got = intrusion["intruders"]["inspector_2"]
    assert got["connected"] and got["bundles"] >= 1 and got["chunks"] == 1, got  # reading is allowed
    # ... but its (validly signed!) bundle v104, its chunk answers and its ack as inspector-1
    # never got past the router: the ACL, not the signature, stopped them.
    assert intrusion["explorer"]["bundles_seen"] == 2  # the router saw only its own v1 and v2
    assert intrusion["explorer"]["acks_seen"] == [
        ["inspector-1", 1],
        ["inspector-1", 2],
    ]  # and only the real Inspector's acks
    assert intrusion["explorer"]["forged_chunk_replies"] == 0  # its chunk queryable never got declared


def test_nothing_injected_reached_the_inspector_or_the_explorer(intrusion):
    assert intrusion["inspector"]["planned_versions"] == [1, 2]
    inspector = intrusion["inspector"]
    # Received: the two genuine bundles and the chunks it fetched; no error: nothing else arrived.
    assert inspector["received"] == 2 + inspector["fetched"] and inspector["errors"] == {}
    assert intrusion["explorer"]["acks_seen"] == [["inspector-1", 1], ["inspector-1", 2]]
    assert intrusion["explorer"]["errors"] == {}


def test_forged_altered_and_unsigned_bundles_through_a_relay_are_rejected_with_reasons(certs, tmp_path):
    mission, _ = certs
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    relay = _role("relay", endpoint, str(mission), str(tmp_path), log=tmp_path / "relay.log")
    try:
        assert relay.stdout.readline().strip() == "relay up"
        inspector = _role("inspector", endpoint, str(mission), str(tmp_path), "60", log=tmp_path / "inspector.log")
        result = _last_json(inspector, 60)
    finally:
        (tmp_path / "stop").touch()
        relay.wait(timeout=20)
    log = (tmp_path / "inspector.log").read_text()
    # Only the genuine sentinel bundle, put after every forged one, was taken and completed.
    assert result["completed"] == [15] and result["fetched"] > 0, log[-3000:]
    errors = dict(result["errors"])
    # Each chunk's first answer came under the relay's own name: refused, asked again.
    assert errors.pop("chunk_sender_mismatch") == result["fetched"]
    assert result["received"] == 1 + 2 * result["fetched"]  # a refused chunk was received (decoded), then dropped
    named = ("sender_mismatch", "explorer_id_mismatch", "key_explorer_mismatch", "mission_mismatch")
    assert errors == {"unsigned_bundle": 1, "unknown_signing_key": 1, "bad_signature": 2, **{r: 1 for r in named}}, log
    for reason in ("unsigned_bundle", "unknown_signing_key", "bad_signature", *named):
        assert f"rejected a bundle: {reason}" in log


@pytest.mark.slow
def test_secured_serve_and_inspector_end_to_end(certs, tmp_path, supervisor):
    """`explorer serve` (three processes: the router with TLS, ACL and a signing key, map and
    perceive connecting to it over mTLS on loopback) hands over to `inspector listen`."""
    from sim_helpers import short_recording

    from schema import codec
    from schema.messages import HandoverBundle, StandoffPlan

    mission, _ = certs
    recording = short_recording(tmp_path / "mine", seed=5)
    port = free_port()
    state, out = tmp_path / "state", tmp_path / "inspector"
    out.mkdir()
    spec = MissionSpec(
        "m-sec",
        f"tls/0.0.0.0:{port}",  # the Inspector dials it on loopback, which the Explorer's certificate names
        state,
        overrides=("nodes.publish_every_frames=10",),
        security=Security(mission, name_explorer=False),
        profile="secure",  # `--secure` on serve (handed on to its nodes) and on listen
        logs=tmp_path,
        cwd=ROOT,
    )
    listen = spec.inspector(out)
    serve = spec.serve(recording, 0, exit_when_acked="inspector-1", timeout_s=200)
    assert "--secure" in listen.cmd and "--secure" in serve.cmd
    listen.start(supervisor)
    try:
        served = subprocess.run(serve.cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    finally:
        supervisor.stop("inspector")
    log = (tmp_path / "inspector.log").read_text()
    assert served.returncode == 0, served.stderr[-4000:]
    assert "signed by key" in served.stderr
    assert "NOT SECURED" not in served.stderr + log
    for node in ("handover", "map", "perceive"):  # serve started each node under the secure profile
        assert "profile: secure" in (state / "config" / f"{node}.yaml").read_text(), node
    last = codec.decode_as((state / "handover" / "latest_bundle.msgpack").read_bytes(), HandoverBundle)
    plan = codec.decode_as((out / "plan.msgpack").read_bytes(), StandoffPlan)
    assert plan.bundle_version == last.bundle_version and plan.targets, log[-3000:]
    stats = json.loads((out / "inspector_stats.json").read_text())
    assert stats["errors"] == {} and stats["planned_versions"][-1] == last.bundle_version, stats
    from explorer.handover.chunk_store import ChunkStore

    assert set(ChunkStore(out / "chunks").list()) >= {t.content_hash for t in last.tiles}


def test_identity_mismatches_are_refused_before_any_session(certs):
    """An Inspector id that is not its certificate's name (its acks would be denied), and an
    Explorer certificate its own ACL does not name (its own nodes would be denied)."""
    from typer.testing import CliRunner

    from explorer.config import load_config
    from explorer.nodes.common import session_kwargs
    from inspector_stub.cli import app

    mission, _ = certs
    result = CliRunner().invoke(
        app,
        [
            "listen",
            "--connect",
            "tls/127.0.0.1:1",
            "--mission",
            "m",
            "--out",
            str(mission / "unused"),
            "--id",
            "inspector-2",
            "--tls-ca",
            str(mission / "ca.crt"),
            "--tls-cert",
            str(mission / "inspector-1.crt"),
            "--tls-key",
            str(mission / "inspector-1.key"),
        ],
    )
    assert result.exit_code == 2 and "common name" in result.output
    cfg = load_config(
        overrides=[
            "nodes.endpoint=tls/0.0.0.0:7447",
            f"nodes.tls_root_ca={mission / 'ca.crt'}",
            f"nodes.tls_certificate={mission / 'explorer-1.crt'}",
            f"nodes.tls_private_key={mission / 'explorer-1.key'}",
            "nodes.access_control=true",
            "nodes.explorer_identities=[explorer-9]",
        ]
    )
    with pytest.raises(ValueError, match="explorer_identities"):
        session_kwargs(cfg, "router")
    cfg.nodes.explorer_identities = ["explorer-1"]
    assert session_kwargs(cfg, "client")["connect"] == ["tls/127.0.0.1:7447"]
    assert session_kwargs(cfg, "router")["access_control"]["default_permission"] == "deny"


@pytest.fixture(scope="module")
def forgery(certs, tmp_path_factory) -> dict:
    """The Explorer's secured router (watcher) and a process holding the genuine inspector-1
    certificate that claims other identities on every kind of key, then puts its genuine
    sentinel ack; the watcher counts once that sentinel has arrived."""
    mission, _ = certs
    work = tmp_path_factory.mktemp("forgery")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    watcher = _role("watcher", endpoint, str(mission), log=work / "watcher.log")
    forger = None
    try:
        assert watcher.stdout.readline().strip() == "published v1"
        forger = _role("forger", endpoint, str(mission), str(work), log=work / "forger.log")
        seen = _last_json(watcher, 150)
        (work / "stop").touch()
        forged = _last_json(forger, 30)
    finally:
        (work / "stop").touch()
        for proc in (forger, watcher):
            if proc is not None and proc.poll() is None:
                proc.kill()
    return {"explorer": seen, "forger": forged, "log": (work / "watcher.log").read_text()}


def test_an_inspector_cannot_ack_in_another_name_through_the_secured_router(forgery):
    """Issue 16: inspector-1, on its own ack key (which the ACL allows), acked as inspector-3.
    After the run the Explorer's acks hold only the genuine name, at the genuine sentinel."""
    explorer = forgery["explorer"]
    assert explorer["sentinel"], forgery["log"][-3000:]
    assert explorer["acks"] == {"inspector-1": 77}


def test_every_forged_identity_is_refused_and_counted_by_reason(forgery):
    explorer, sent = forgery["explorer"], forgery["forger"]["sent"]
    assert forgery["forger"]["bundles"] >= 1  # the forger could read: it was a connected Inspector
    # On its own ack key, each payload naming someone else was dropped under its reason.
    assert explorer["handover_errors"] == {
        "ack_name_mismatch": 1,
        "sender_mismatch": 3,
        "mission_mismatch": 1,
        "ack_mission_mismatch": 1,
        "UnknownKindError": 1,
    }, forgery["log"][-3000:]
    assert sum(explorer["handover_errors"].values()) == sum(
        n for name, n in sent.items() if not name.startswith("denied_")
    )
    # Maps and graphs in the Explorer's name, on its key or its own, never got past the router.
    assert explorer["data_accepted"] == [] and explorer["data_errors"] == {}
    # Presence: its own token is seen (the positive control), none in another name.
    assert explorer["tokens"] == [
        f"persephone/sec-mission/alive/{n}" for n in ("explorer-1/handover", "inspector-1/inspector")
    ]
    # Stats: only the Explorer's own answer; the forger's queryables never got declared.
    assert (
        explorer["stats"] == [{"robot": "explorer-1", "node": "handover", "forged": False}]
        and explorer["monitor_errors"] == {}
    )
