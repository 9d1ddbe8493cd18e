"""explorer/mission.py, the one description of a mission's processes: what each argv holds (the
options the CLIs parse, checked by parsing them with the CLIs themselves), the security files
handed to each side, and that nothing else in the house builds a mission's argv or Zenoh's
connect-retry settings (an AST scan)."""

from __future__ import annotations

import ast
from pathlib import Path

import typer.main

from explorer.cli import app as explorer_app
from explorer.config import load_config
from explorer.mission import EXPLORER_ZENOH, Mission, Process, Security, commands_text
from explorer.supervisor import Supervisor
from inspector_stub.cli import app as inspector_app

ROOT = Path(__file__).parents[1]


def _parsed(app, argv: list[str]) -> dict:
    """The parameters click reads from `argv` (after `python -m PACKAGE`), nothing run."""
    cmd, args = typer.main.get_command(app), list(argv)
    while hasattr(cmd, "get_command"):  # a group (`explorer node map`: a group in the group)
        cmd, args = cmd.get_command(cmd.context_class(cmd), args[0]), args[1:]
    return cmd.make_context(cmd.name, args).params


def _mission(tmp_path: Path, endpoint: str = "tcp/0.0.0.0:7447", **kwargs) -> Mission:
    return Mission("m-spec", endpoint, tmp_path / "state", logs=tmp_path / "logs", **kwargs)


def test_serve_and_node_argv_carry_the_mission_the_config_and_every_set(tmp_path):
    config_file = tmp_path / "c.yaml"
    config_file.write_text("mission_id: m-spec\n")
    (tmp_path / "rec").mkdir()
    mission = _mission(tmp_path, config_file=config_file, overrides=("a.b=1", "c.d=2"), explorer_zenoh=EXPLORER_ZENOH)
    serve = mission.serve(tmp_path / "rec", 0.5, exit_when_acked="all", timeout_s=200)
    assert serve.cmd[1:4] == ["-m", "explorer", "serve"] and serve.log == tmp_path / "logs" / "serve.log"
    params = _parsed(explorer_app, serve.cmd[3:])
    assert (params["endpoint"], params["state"], params["mission"]) == (
        "tcp/0.0.0.0:7447",
        tmp_path / "state",
        "m-spec",
    )
    assert (params["rate"], params["exit_when_acked"], params["timeout"]) == (0.5, "all", 200.0)
    assert params["config"] == config_file
    assert params["set_"] == ["a.b=1", "c.d=2", f"nodes.zenoh_config={EXPLORER_ZENOH}"]
    handover, mapper, perceive = mission.nodes(tmp_path / "rec", 0.0, max_restarts=3)
    assert [p.name for p in (handover, mapper, perceive)] == ["handover", "map", "perceive"]
    assert all(p.max_restarts == 3 for p in (handover, mapper, perceive))
    assert _parsed(explorer_app, mapper.cmd[3:])["set_"] == params["set_"]
    replay = _parsed(explorer_app, perceive.cmd[3:])
    assert (replay["input"], replay["rate"]) == (tmp_path / "rec", 0.0)
    assert "input" not in _parsed(explorer_app, handover.cmd[3:])  # only perceive replays


def test_of_config_is_what_serve_hands_its_nodes(tmp_path):
    cfg = load_config(overrides=["nodes.endpoint=tcp/127.0.0.1:7000", f"nodes.state_dir={tmp_path}", "mission_id=x"])
    mission = Mission.of_config(cfg, None, ["model.ransac_backend=numpy"])
    assert (mission.mission_id, mission.endpoint, mission.state) == ("x", "tcp/127.0.0.1:7000", tmp_path)
    assert mission.cwd is None and mission.logs is None  # serve's nodes: its own directory and output
    assert mission.node("map").log is None


def test_the_profile_is_on_every_command_the_cli_parses_it_and_serve_hands_it_on(tmp_path):
    (tmp_path / "rec").mkdir()
    for profile, secure in (("secure", True), ("lab", False), (None, None)):
        mission = _mission(tmp_path, profile=profile)
        commands = [mission.serve(tmp_path / "rec", 0.0), *mission.nodes(tmp_path / "rec", 0.0)]
        for process in commands:
            assert _parsed(explorer_app, process.cmd[3:])["secure"] is secure, (profile, process.name)
        assert _parsed(inspector_app, mission.inspector(tmp_path / "out").cmd[3:])["secure"] is secure, profile
    # What serve gives its nodes: the profile its own config ended with (flag or file).
    cfg = load_config(overrides=["security.profile=lab"])
    assert Mission.of_config(cfg, None, [], profile=cfg.security.profile).node("map").cmd.count("--insecure") == 1


def test_the_inspector_dials_a_listener_on_every_interface_on_loopback(tmp_path):
    listen = _mission(tmp_path).inspector(tmp_path / "out", "inspector-2", eta_m=1.5, overrides=["inspector.x=1"])
    params = _parsed(inspector_app, listen.cmd[3:])
    assert (params["connect"], params["mission"], params["inspector_id"]) == (
        ["tcp/127.0.0.1:7447"],  # (issue 23) repeatable: a fleet Inspector dials every Explorer's router
        "m-spec",
        "inspector-2",
    )
    assert (params["eta"], params["set_"], params["out"]) == (1.5, ["inspector.x=1"], tmp_path / "out")


def test_security_gives_each_side_its_own_files(tmp_path):
    folder = tmp_path / "tls"
    folder.mkdir()
    for name in ("ca.crt", "inspector-2.crt", "inspector-2.key", "bundle-signing.pub"):  # the CLI checks they exist
        (folder / name).touch()
    security = Security(folder, "explorer-7", ("inspector-1", "inspector-2"))
    mission = _mission(tmp_path, "tls/0.0.0.0:7447", security=security)
    listen = _parsed(inspector_app, mission.inspector(tmp_path / "o", "inspector-2").cmd[3:])
    assert (listen["tls_ca"], listen["tls_cert"], listen["tls_key"]) == (
        folder / "ca.crt",
        folder / "inspector-2.crt",
        folder / "inspector-2.key",
    )
    # (issue 23) PATH alone: the one Explorer's key, bound to --explorer-id (NAME=PATH names it in a fleet)
    assert listen["explorer_keys"] == [str(folder / "bundle-signing.pub")] and listen["explorer_id"] == "explorer-7"
    sets = _parsed(explorer_app, mission.node("handover").cmd[3:])["set_"]
    cfg = load_config(overrides=[*sets, "nodes.endpoint=tls/0.0.0.0:7447"])  # what the Explorer's nodes run with
    assert cfg.nodes.tls_root_ca == folder / "ca.crt" and cfg.nodes.tls_certificate == folder / "explorer-7.crt"
    assert (
        cfg.nodes.tls_private_key == folder / "explorer-7.key"
        and cfg.nodes.signing_key == folder / "bundle-signing.key"
    )
    assert cfg.nodes.access_control and cfg.nodes.explorer_identities == ["explorer-7"]
    assert cfg.nodes.inspector_identities == ["inspector-1", "inspector-2"]
    assert Security.of_nodes(cfg.nodes, "explorer-7") == security
    assert Security.of_nodes(load_config().nodes, "explorer-1") is None
    unsigned = Security(folder, signed=False)
    assert "--explorer-key" not in unsigned.inspector_args("inspector-1")
    assert not any(s.startswith("nodes.signing_key") for s in unsigned.explorer_overrides())


def test_a_process_runs_wrapped_with_its_env_on_the_supervisor(tmp_path):
    process = Process(
        "probe",
        ("python3", "-c", "import os, sys; print(sys.argv[0], os.environ['MISSION_SPEC_TEST'])"),
        log=tmp_path / "logs" / "probe.log",
        env={"MISSION_SPEC_TEST": "yes"},
    ).wrapped("env")
    assert process.cmd[:2] == ["env", "python3"]
    assert commands_text([process]) == " ".join(process.cmd) + "\n"
    with Supervisor() as sup:
        assert process.start(sup).wait(timeout=60) == 0
    assert (tmp_path / "logs" / "probe.log").read_text().split() == ["-c", "yes"]


# --- one place: no other file builds a mission's argv or the connect-retry settings ----------
LAUNCHES = (("explorer", "serve"), ("explorer", "node"), ("inspector_stub", "listen"))
RETRY_KEYS = ("connect/exit_on_failure", "connect/timeout_ms")


def _copies(path: Path) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in RETRY_KEYS:
            found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value}")
        if isinstance(node, (ast.List, ast.Tuple)):
            items = [e.value if isinstance(e, ast.Constant) else None for e in node.elts]
            for a, b in zip(items, items[1:], strict=False):
                if (a, b) in LAUNCHES:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {a} {b}")
    return found


def test_no_copy_of_a_mission_argv_or_of_the_connect_retry_settings():
    own = {ROOT / "explorer" / "mission.py", ROOT / "explorer" / "transport.py", Path(__file__).resolve()}
    files = [p for top in ("explorer", "inspector_stub", "tests", "bench") for p in (ROOT / top).rglob("*.py")]
    assert [c for p in files if p.resolve() not in own for c in _copies(p)] == []
    # the scan sees them where they belong
    assert _copies(ROOT / "explorer" / "mission.py") and _copies(ROOT / "explorer" / "transport.py")
