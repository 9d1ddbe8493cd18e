"""The robots' service units (deploy/systemd/) and container recipe (deploy/container/), without
starting a service: explorer/notify.py delivers to a socket this test binds (a path and an
abstract name) and does nothing without one; `deploy/systemd/install ROLE --dry-run` prints the
unit, the environment file and the commands and writes nothing; the units it writes for every
role pass `systemd-analyze verify` with no message at all; `uninstall` removes what install wrote;
the Containerfile copies only files that exist and its entrypoint starts the CLIs' real commands.
tests/test_readiness.py starts the installed commands and waits for READY=1."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from explorer import notify

ROOT = Path(__file__).parents[1]
INSTALL = ROOT / "deploy" / "systemd" / "install"
CONTAINER = ROOT / "deploy" / "container"
ROLES = ("explorer", "relay", "inspector")

SECURED = """\
mission_id: mine-7
robot_id: explorer-1
nodes:
  endpoint: tls/0.0.0.0:7447
  tls_root_ca: /etc/persephone/tls/ca.crt
  tls_certificate: /etc/persephone/tls/explorer-1.crt
  tls_private_key: /etc/persephone/tls/explorer-1.key
  access_control: true
  inspector_identities: [inspector-2]
  signing_key: /etc/persephone/tls/bundle-signing.key
"""


def role_args(role: str, recording: Path) -> list[str]:
    """The options each role needs beyond the config."""
    return {
        "explorer": ["--input", str(recording)],
        "relay": ["--upstream", "tls/10.0.0.1:7447", "--listen", "tls/0.0.0.0:7448", "--id", "relay-3"],
        "inspector": ["--connect", "tls/10.0.0.1:7447", "--id", "inspector-2"],
    }[role]


def run_install(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PERSEPHONE_PYTHON": sys.executable}
    return subprocess.run([str(INSTALL), *args], capture_output=True, text=True, env=env, timeout=120)


@pytest.fixture
def config(tmp_path) -> Path:
    path = tmp_path / "mission.yaml"
    path.write_text(SECURED)
    return path


# -- sd_notify ---------------------------------------------------------------------------------


@pytest.mark.parametrize("abstract", [False, True])
def test_notify_reaches_the_socket(tmp_path, abstract):
    name = f"@persephone-test-{uuid.uuid4().hex}" if abstract else str(tmp_path / "notify")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(b"\0" + name[1:].encode() if abstract else name)
        sock.settimeout(5)
        env = {"NOTIFY_SOCKET": name}
        assert notify.notify("READY=1", "STATUS=router up", environ=env)
        assert sock.recv(4096) == b"READY=1\nSTATUS=router up"
        assert notify.notify("STOPPING=1", environ=env)
        assert sock.recv(4096) == b"STOPPING=1"


def test_notify_without_a_socket_does_nothing(tmp_path, monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert notify.ready("up") is False
    assert notify.notify("READY=1", environ={"NOTIFY_SOCKET": "relative/name"}) is False
    # A socket that went away (systemd restarting) is logged, never raised: the node goes on.
    assert notify.notify("READY=1", environ={"NOTIFY_SOCKET": str(tmp_path / "gone")}) is False


# -- install -----------------------------------------------------------------------------------


@pytest.mark.parametrize("role", ROLES)
def test_dry_run_prints_the_unit_and_environment_and_writes_nothing(tmp_path, config, role):
    root = tmp_path / "root"
    root.mkdir()
    done = run_install(role, "--config", str(config), *role_args(role, tmp_path), "--dry-run", "--root", str(root))
    assert done.returncode == 0, done.stderr
    assert list(root.iterdir()) == []
    out = done.stdout
    unit = f"persephone-{role}.service"
    assert f"### {root}/etc/systemd/system/{unit} (mode 644)" in out
    assert f"### {root}/etc/persephone/{role}.env (mode 640)" in out
    assert f"ExecStart={sys.executable} -m " in out
    assert "@PYTHON@" not in out and "@ROOT@" not in out and "@PROTECT_HOME@" not in out
    assert "PERSEPHONE_MISSION=mine-7\n" in out
    assert f"would run: systemctl enable {unit}" in out
    assert "useradd --system" in out
    if role == "explorer":
        assert "PERSEPHONE_ENDPOINT=tls/0.0.0.0:7447\n" in out
        assert "--set nodes.tls_private_key=/etc/persephone/tls/explorer-1.key" in out
        assert "--set nodes.signing_key=/etc/persephone/tls/bundle-signing.key" in out
        assert "would run: chmod 600 /etc/persephone/tls/bundle-signing.key" in out
    else:
        ident = "relay-3" if role == "relay" else "inspector-2"
        assert f"--tls-cert /etc/persephone/tls/{ident}.crt --tls-key /etc/persephone/tls/{ident}.key" in out
        assert f"would run: chown persephone:persephone /etc/persephone/tls/{ident}.key" in out
        assert "bundle-signing.pub" in out and "--explorer-id explorer-1" in out
        assert "bundle-signing.key" not in out.split("### ")[2]  # the env file: no private signing key off the Explorer
    if role == "inspector":
        assert "PERSEPHONE_CONNECT=tls/10.0.0.1:7447\n" in out
    if role == "relay":
        assert "PERSEPHONE_UPSTREAM=tls/10.0.0.1:7447\n" in out and "PERSEPHONE_LISTEN=tls/0.0.0.0:7448\n" in out
    # The missing key files are named, not silently accepted.
    assert "does not exist yet" in done.stderr


def test_install_refuses_what_cannot_run(tmp_path, config):
    missing = run_install("explorer", "--config", str(config), "--dry-run")
    assert missing.returncode == 2 and "give --input" in missing.stderr
    relay = run_install("relay", "--config", str(config), "--dry-run")
    assert relay.returncode == 2 and "--upstream" in relay.stderr
    spaced = run_install("explorer", "--config", str(config), "--input", str(tmp_path / "a b"), "--dry-run")
    assert spaced.returncode == 2 and "spaces" in spaced.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("nodes:\n  endpoint: 7447\n")
    broken = run_install("inspector", "--config", str(bad), "--dry-run")
    assert broken.returncode == 2 and "cannot read the mission config" in broken.stderr


def installed(tmp_path: Path, config: Path) -> Path:
    root = tmp_path / "root"
    for role in ROLES:
        done = run_install(role, "--config", str(config), *role_args(role, tmp_path), "--root", str(root))
        assert done.returncode == 0, done.stderr
        assert "skipped (--root): systemctl daemon-reload" in done.stdout
    return root


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="systemd-analyze absent (make setup installs systemd)"
)
def test_every_unit_passes_systemd_analyze_verify(tmp_path, config):
    root = installed(tmp_path, config)
    units = sorted((root / "etc" / "systemd" / "system").glob("*.service"))
    assert [u.name for u in units] == [f"persephone-{r}.service" for r in sorted(ROLES)]
    assert {p.name for p in (ROOT / "deploy" / "systemd").glob("*.service")} == {u.name for u in units}
    for unit in units:
        done = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
        # Clean means silent: an unknown or misspelt directive is only a warning to systemd.
        assert (done.returncode, done.stdout + done.stderr) == (0, ""), unit.name


def test_a_misspelt_directive_fails_the_check(tmp_path, config):
    """The check above can fail: the same verify on a unit with one typo reports it."""
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze absent (make setup installs systemd)")
    root = installed(tmp_path, config)
    unit = root / "etc" / "systemd" / "system" / "persephone-inspector.service"
    bad = tmp_path / "persephone-typo.service"
    bad.write_text(unit.read_text().replace("TasksMax=", "TaskMax="))
    done = subprocess.run(["systemd-analyze", "verify", str(bad)], capture_output=True, text=True, timeout=60)
    assert "Unknown key 'TaskMax'" in done.stderr


def test_units_state_what_the_issue_asks(tmp_path, config):
    root = installed(tmp_path, config)
    for role in ROLES:
        text = (root / "etc" / "systemd" / "system" / f"persephone-{role}.service").read_text()
        for line in (
            "Type=notify",
            "User=persephone",
            f"StateDirectory=persephone/{role}",
            "Restart=on-failure",
            "After=network-online.target",
            "Wants=network-online.target",
            f"EnvironmentFile=/etc/persephone/{role}.env",
            "ProtectSystem=strict",
            "NoNewPrivileges=yes",
            "PrivateTmp=yes",
            "ReadOnlyPaths=/etc/persephone",
            "StandardOutput=journal",
        ):
            assert re.search(f"^{re.escape(line)}$", text, re.M), (role, line)
        assert re.search(r"^MemoryMax=\d+[MG]$", text, re.M) and re.search(r"^TasksMax=\d+$", text, re.M)
        assert re.search(r"^RestartSec=\d+$", text, re.M) and re.search(r"^StartLimitBurst=\d+$", text, re.M)
        # The environment file and the config copy the unit names are the ones install wrote.
        assert (root / "etc" / "persephone" / f"{role}.env").is_file()
        assert (root / "etc" / "persephone" / f"{role}.yaml").is_file()


def test_a_python_under_home_keeps_its_home_readable(tmp_path, config):
    done = run_install("inspector", "--config", str(config), "--python", "/root/p/.venv/bin/python", "--dry-run")
    assert done.returncode == 0, done.stderr
    assert "ProtectHome=read-only" in done.stdout and "ProtectHome=yes" not in done.stdout


def test_uninstall_removes_what_install_wrote(tmp_path, config):
    dry = run_install("uninstall", "inspector", "--dry-run")
    assert dry.returncode == 0, dry.stderr
    assert "systemctl disable --now persephone-inspector.service" in dry.stdout
    assert "rm -f /etc/systemd/system/persephone-inspector.service /etc/persephone/inspector.env" in dry.stdout
    assert "rm -rf" not in dry.stdout and "kept the state" in dry.stderr
    purge = run_install("uninstall", "explorer", "--purge", "--dry-run")
    assert "would run: rm -rf /var/lib/persephone/explorer" in purge.stdout


# -- container ---------------------------------------------------------------------------------
# Docker and podman cannot build here (no daemon, no registry): what can be checked without
# them is that the recipe refers to files and commands that exist and starts what the units do.


def containerfile() -> list[tuple[str, str]]:
    """(instruction, arguments) of deploy/container/Containerfile, continuation lines joined."""
    text = (CONTAINER / "Containerfile").read_text().replace("\\\n", " ")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    return [(ln.split(None, 1)[0].upper(), ln.split(None, 1)[1]) for ln in lines]


def test_containerfile_copies_files_that_exist_and_enters_through_the_role_switch():
    steps = containerfile()
    assert [a for i, a in steps if i == "FROM"][1:] and " AS build" in steps[0][1]  # multi-stage
    copied, sources_copied = {}, set()
    for instruction, args in steps:
        if instruction != "COPY" or args.startswith("--from="):
            continue
        *sources, dest = args.split()
        for source in sources:
            assert (ROOT / source).exists(), f"COPY {source}: not in the repository"
            copied[dest] = source
            sources_copied.add(source)
    entry = next(a for i, a in steps if i == "ENTRYPOINT")
    (path,) = re.findall(r'"([^"]+)"', entry)
    assert copied[path] == "deploy/container/entrypoint.sh"
    assert os.access(ROOT / copied[path], os.X_OK)
    assert subprocess.run(["sh", "-n", str(ROOT / copied[path])]).returncode == 0
    # The runtime installs the wheel only; the wheel is built from the package sources copied.
    assert any(i == "RUN" and "pip install" in a and "--no-index" in a for i, a in steps)
    for package in ("explorer", "inspector_stub", "schema", "pyproject.toml"):
        assert package in sources_copied
    assert "deploy/zenoh" in sources_copied


def test_the_wheel_holds_what_the_entrypoint_runs(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "-co", "--exclude-standard"], capture_output=True, text=True
    )
    for name in archive.stdout.split():  # the build context the Containerfile copies (tracked files and new ones)
        if name.split("/")[0] in (
            "pyproject.toml",
            "README.md",
            "explorer",
            "explorer_tools",
            "inspector_stub",
            "schema",
        ):
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    import zipfile

    (wheel,) = tmp_path.glob("persephone_handover-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for module in ("explorer/__main__.py", "inspector_stub/__main__.py", "explorer/notify.py", "schema/json/ack.json"):
        assert module in names


@pytest.mark.parametrize("role", ROLES)
def test_entrypoint_runs_the_units_command(tmp_path, config, role):
    """The same env file (quotes kept, as `docker run --env-file` reads it) gives the entrypoint
    the unit's argv, the interpreter aside."""
    from systemd_units import exec_start, parse_env_file

    root = installed(tmp_path, config)
    env_file = root / "etc" / "persephone" / f"{role}.env"
    unit = root / "etc" / "systemd" / "system" / f"persephone-{role}.service"
    state = tmp_path / "state"
    expected = exec_start(unit, parse_env_file(env_file), state)
    stub = tmp_path / "python"
    stub.write_text('#!/bin/sh\nfor a in "$@"; do printf "%s\\n" "$a"; done\n')
    stub.chmod(0o755)
    env = {"PATH": os.environ["PATH"], **parse_env_file(env_file, unquote=False)}
    env |= {"PERSEPHONE_PYTHON": str(stub), "PERSEPHONE_STATE": str(state / "persephone")}
    done = subprocess.run([str(CONTAINER / "entrypoint.sh"), role], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == expected[1:]
    # Extra options go last; a missing variable is named.
    extra = subprocess.run(
        [str(CONTAINER / "entrypoint.sh"), role, "--set", "x.y=1"], capture_output=True, text=True, env=env
    )
    assert extra.stdout.splitlines()[-2:] == ["--set", "x.y=1"]
    env.pop("PERSEPHONE_MISSION")
    missing = subprocess.run([str(CONTAINER / "entrypoint.sh"), role], capture_output=True, text=True, env=env)
    assert missing.returncode == 2 and "needs PERSEPHONE_MISSION" in missing.stderr


def test_the_roles_commands_exist(tmp_path):
    """Each role's command answers --help (the relay's once `explorer relay` is in this checkout:
    docs/deploy.md says where its readiness hook goes)."""
    from explorer.mission import Mission

    mission = Mission("m", "tcp/127.0.0.1:7447", tmp_path / "state")
    commands = [mission.serve(tmp_path, 1.0).cmd[:4], mission.inspector(tmp_path / "out").cmd[:4]]
    top = subprocess.run([sys.executable, "-m", "explorer", "--help"], capture_output=True, text=True, timeout=120)
    if re.search(r"^\W*relay\b", top.stdout, re.M):
        commands.append([sys.executable, "-m", "explorer", "relay"])
    for command in commands:
        done = subprocess.run([*command, "--help"], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, (command, done.stderr)


def test_the_sandbox_scores_low_exposure(tmp_path, config):
    """`systemd-analyze security` (offline: it reads the unit, no running systemd) rates each unit's
    sandbox from 0 (locked down) to 10 (none); the units score 1.4, "OK" (a unit with no sandboxing
    at all scores 9.6). Bar: 2.0, so that dropping a hardening line fails here."""
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze absent (make setup installs systemd)")
    root = installed(tmp_path, config)
    units = root / "etc" / "systemd" / "system"
    for role in ROLES:
        done = subprocess.run(
            ["systemd-analyze", "security", "--offline=yes", f"persephone-{role}.service"],
            capture_output=True,
            text=True,
            cwd=units,
            timeout=60,
        )
        (level,) = re.findall(r"Overall exposure level for \S+: ([\d.]+)", done.stdout + done.stderr)
        assert float(level) <= 2.0, (role, level)


def test_a_real_install_needs_a_running_systemd(monkeypatch, capsys, config):
    """Without systemd as init (no /run/systemd/system: this machine, a container) a real install
    refuses before it creates a user or writes a file, instead of failing at `systemctl enable`."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("persephone_install", INSTALL.with_suffix(".py"))
    install = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, install)  # its dataclasses look their module up
    spec.loader.exec_module(install)
    monkeypatch.setattr(install, "SYSTEMD_RUN", Path("/nonexistent/run/systemd/system"))
    monkeypatch.setattr(install.os, "geteuid", lambda: 0)
    monkeypatch.setattr(install, "carry_out", lambda *a, **k: pytest.fail("install went ahead"))
    assert install.main(["inspector", "--config", str(config)]) == 2
    assert "systemd does not run this machine" in capsys.readouterr().err
