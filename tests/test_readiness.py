"""Readiness as systemd sees it: the exact command line of each installed unit (its ExecStart with
its EnvironmentFile and %S expanded the way systemd does) runs with NOTIFY_SOCKET naming a socket
this test binds. `explorer serve` sends READY=1 once, and only when the handover router, map and
perceive all show their presence tokens; `inspector listen` sends READY=1 with no Explorer
anywhere (its session is up, the router may be hours away), then STATUS=connected once serve's
router is there; `explorer relay` sends READY=1 with its upstream out of range; SIGTERM (what
`systemctl stop` sends) brings STOPPING=1 and a clean exit 0.
A short simulated recording replayed slowly, on a free loopback port, in clear and secured
(mutual TLS, access control, signed bundles: the options install derived from the config)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from ports import free_port
from sim_helpers import short_recording
from systemd_units import exec_start, parse_env_file
from waits import NotifySocket

from explorer import channels
from explorer.channels import Keys
from explorer.mission import Mission, Security
from explorer.transport import TlsFiles, open_session

pytestmark = pytest.mark.slow  # three Zenoh processes and a short simulation: tens of seconds

ROOT = Path(__file__).parents[1]
INSTALL = ROOT / "deploy" / "systemd" / "install"
MISSION = "m-ready"
READY_TIMEOUT_S = 180.0  # as the unit's TimeoutStartSec for serve: on a loaded 2-core machine


def install(role: str, root: Path, config: Path, *args: str) -> list[str]:
    """`deploy/systemd/install ROLE --root ROOT`, then the command its unit would run."""
    env = {**os.environ, "PERSEPHONE_PYTHON": sys.executable}
    done = subprocess.run(
        [str(INSTALL), role, "--config", str(config), "--root", str(root), *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    etc = root / "etc"
    unit_env = parse_env_file(etc / "persephone" / f"{role}.env")
    # The unit reads /etc/persephone/ROLE.yaml; here it lies under ROOT.
    for key, value in unit_env.items():
        unit_env[key] = value.replace("/etc/persephone/", f"{etc}/persephone/")
    state = root / "var" / "lib"
    (state / "persephone" / role).mkdir(parents=True, exist_ok=True)  # systemd's StateDirectory=
    return exec_start(etc / "systemd" / "system" / f"persephone-{role}.service", unit_env, state)


def start(cmd: list[str], notify: NotifySocket, cwd: Path, log: Path) -> subprocess.Popen:
    env = {**os.environ, "NOTIFY_SOCKET": notify.name}
    return subprocess.Popen(cmd, cwd=cwd, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen, timeout_s: float = 90.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    return proc.wait(timeout=timeout_s)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return short_recording(tmp_path_factory.mktemp("sim") / "mine", seed=5, duration_s=2.0)


def secured_config(tmp_path: Path, port: int) -> tuple[str, TlsFiles]:
    """A mission YAML's text with mutual TLS, access control and signed bundles (files from
    deploy/tls/make-certs), and the Explorer's identity for the test's own session."""
    tls = tmp_path / "tls"
    made = subprocess.run(
        [
            str(ROOT / "deploy" / "tls" / "make-certs"),
            str(tls),
            "--explorer",
            "explorer-1",
            "--inspector",
            "inspector-1",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert made.returncode == 0, made.stderr
    text = (
        f"mission_id: {MISSION}\nnodes:\n  endpoint: tls/127.0.0.1:{port}\n"
        f"  tls_root_ca: {tls}/ca.crt\n  tls_certificate: {tls}/explorer-1.crt\n"
        f"  tls_private_key: {tls}/explorer-1.key\n  access_control: true\n"
        f"  inspector_identities: [inspector-1]\n  signing_key: {tls}/bundle-signing.key\n"
    )
    return text, TlsFiles(tls / "ca.crt", tls / "explorer-1.crt", tls / "explorer-1.key")


@pytest.mark.parametrize("secured", [False, True], ids=["tcp", "tls"])
def test_serve_and_inspector_report_ready_once_their_sessions_are_up(tmp_path, recording, secured):
    """Secured: the environment files carry the security options install derived from the
    config (the Explorer's --set nodes.tls_*, the Inspector's --tls-* and --explorer-key), and
    the processes start with them. Either way each unit's command is the one explorer/mission.py
    builds for the role."""
    port = free_port()
    config = tmp_path / "mission.yaml"
    proto, tls = "tcp", None
    if secured:
        text, tls = secured_config(tmp_path, port)
        proto = "tls"
    else:
        text = f"mission_id: {MISSION}\nnodes:\n  endpoint: tcp/127.0.0.1:{port}\n"
    config.write_text(text)
    endpoint = f"{proto}/127.0.0.1:{port}"
    # Replay slowly (0.1 of real time): perceive is still running when readiness is checked.
    root = tmp_path / "root"
    serve_cmd = install("explorer", root, config, "--input", str(recording), "--rate", "0.1")
    listen_cmd = install("inspector", root, config)
    state = root / "var" / "lib" / "persephone"
    etc = root / "etc" / "persephone"
    items = []
    if secured:
        items = [
            f"nodes.{n}={tmp_path / 'tls' / f}"
            for n, f in (
                ("tls_root_ca", "ca.crt"),
                ("tls_certificate", "explorer-1.crt"),
                ("tls_private_key", "explorer-1.key"),
            )
        ]
        items += ["nodes.access_control=true", f"nodes.signing_key={tmp_path / 'tls' / 'bundle-signing.key'}"]
    zenoh = ROOT / "deploy" / "zenoh"
    explorer = Mission(
        MISSION,
        endpoint,
        state / "explorer",
        config_file=etc / "explorer.yaml",
        overrides=tuple(items),
        explorer_zenoh=zenoh / "explorer.json5",
        python=sys.executable,
    )
    assert serve_cmd == explorer.serve(recording, 0.1, timeout_s=30 * 24 * 3600.0).cmd
    security = Security(tmp_path / "tls") if secured else None
    inspector = Mission(MISSION, endpoint, state / "explorer", security=security, python=sys.executable)
    out = state / "inspector"
    expected = inspector.inspector(
        out, "inspector-1", "--config", str(etc / "inspector.yaml"), zenoh_config=zenoh / "inspector.json5"
    )
    assert listen_cmd == expected.cmd

    inspector_sock = NotifySocket(str(tmp_path / "inspector.notify"))  # a path
    explorer_sock = NotifySocket(f"@persephone-ready-{uuid.uuid4().hex}")  # an abstract name
    listen = serve = None
    try:
        # The Inspector first, with no Explorer: ready as soon as its own session is up.
        listen = start(listen_cmd, inspector_sock, state / "inspector", tmp_path / "inspector.log")
        inspector_sock.wait_for("READY=1", listen, READY_TIMEOUT_S)
        assert not any("connected to" in m for m in inspector_sock.messages)

        serve = start(serve_cmd, explorer_sock, state / "explorer", tmp_path / "serve.log")
        explorer_sock.wait_for("READY=1", serve, READY_TIMEOUT_S)
        # READY came after the nodes were up: their presence tokens are there now (a router
        # that listens is not enough), and perceive is still replaying.
        with open_session(mode="client", connect=[endpoint], tls=tls) as session:
            for node in ("handover", "map", "perceive"):
                assert list(channels.liveliness_get(session, Keys(MISSION), "explorer-1", node, 5.0)), node
        assert (state / "explorer" / "config").is_dir()  # the nodes write into the unit's state folder

        inspector_sock.wait_for(f"STATUS=connected to the Explorer's router at {endpoint}", listen, 60.0)

        assert stop(serve) == 0
        assert stop(listen) == 0
        for sock in (explorer_sock, inspector_sock):
            messages = sock.drain()
            assert sum("READY=1" in m.split("\n") for m in messages) == 1, messages
            assert any("STOPPING=1" in m.split("\n") for m in messages), messages
        assert any("STATUS=handover, map, perceive up on" in m for m in explorer_sock.messages)
    finally:
        for proc in (serve, listen):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
        explorer_sock.close()
        inspector_sock.close()


def test_relay_reports_ready_with_its_upstream_out_of_range(tmp_path):
    """`explorer relay` from its installed unit: READY=1 once its router session is open, with no
    Explorer upstream (a relay is placed before the robots drive past it); SIGTERM: STOPPING=1, 0."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    public = tmp_path / "bundle-signing.pub"
    public.write_bytes(
        Ed25519PrivateKey.generate()
        .public_key()
        .public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    )
    upstream, listen = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    config = tmp_path / "mission.yaml"
    config.write_text(f"mission_id: {MISSION}\nnodes:\n  endpoint: {upstream}\n")
    root = tmp_path / "root"
    args = ("--upstream", upstream, "--listen", listen, "--explorer-key", str(public), "--id", "relay-2")
    relay_cmd = install("relay", root, config, *args)
    sock = NotifySocket(str(tmp_path / "relay.notify"))
    relay = start(relay_cmd, sock, root / "var" / "lib" / "persephone" / "relay", tmp_path / "relay.log")
    try:
        sock.wait_for("READY=1", relay, READY_TIMEOUT_S)
        assert any(f"relay relay-2: upstream {upstream}, listening on {listen}" in m for m in sock.messages)
        assert stop(relay) == 0
        messages = sock.drain()
        assert sum("READY=1" in m.split("\n") for m in messages) == 1
        assert any("STOPPING=1" in m.split("\n") for m in messages), messages
        assert (root / "var" / "lib" / "persephone" / "relay" / "stats" / "relay.json").is_file()  # its --store
    finally:
        if relay.poll() is None:
            relay.kill()
            relay.wait()
        sock.close()
