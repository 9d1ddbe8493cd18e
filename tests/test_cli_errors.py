"""Every console command fails cleanly on bad input: one line on stderr naming what is wrong,
exit code 2, no traceback (explorer/cli_errors.py); `--debug` brings the traceback back.

Runs the installed console scripts themselves (not CliRunner), as a user would."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


def _run(prog: str, *args: str, timeout: float = 90.0, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / prog), *args], capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("cli")
    pcd = root / "cloud.pcd"
    pcd.write_text(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n0 0 0\n"
    )
    bad_yaml = root / "bad.yaml"
    bad_yaml.write_text("track:\n  rho: 7\n")
    not_a_bag = root / "not_a_bag"
    not_a_bag.mkdir()
    (not_a_bag / "metadata.yaml").write_text("garbage: [")
    run_dir = root / "run"
    run_dir.mkdir()
    (root / "truth").mkdir()
    truth = root / "truth" / "ground_truth.json"
    truth.write_text("{not json")
    return {"root": root, "pcd": pcd, "bad_yaml": bad_yaml, "not_a_bag": not_a_bag, "run": run_dir, "truth": truth}


# (program, arguments, words the one-line message must contain)
CASES = [
    ("explorer", ["sim", "--out", "{root}/sim", "--duration", "-1"], ["duration_s", "greater than 0"]),
    ("explorer", ["sim", "--out", "{root}/sim", "--set", "no_such_field=3"], ["no_such_field"]),
    ("explorer", ["sim", "--out", "{root}/sim", "--world", "{root}/missing.stl"], ["missing.stl"]),
    ("explorer", ["bag-info", "{pcd}"], ["rosbag2"]),
    ("explorer", ["bag-info", "{root}/nowhere"], ["does not exist"]),
    ("explorer", ["bag-info", "{not_a_bag}"], ["rosbag2"]),
    (
        "explorer",
        ["run", "--input", "{not_a_bag}", "--out", "{root}/out", "--set", "track.rho=7"],
        ["track.rho", "less than or equal to 1"],
    ),
    ("explorer", ["run", "--input", "{not_a_bag}", "--out", "{root}/out", "--config", "{bad_yaml}"], ["track.rho"]),
    (
        "explorer",
        ["run", "--input", "{not_a_bag}", "--out", "{root}/out"],
        ["ground_truth.json", "--segmenter clipseg"],
    ),
    ("explorer", ["run", "--input", "{not_a_bag}", "--out", "{root}/out", "--segmenter", "magic"], ["see.segmenter"]),
    ("explorer", ["evaluate", "--run", "{run}", "--truth", "{truth}"], ["handover.msgpack"]),
    ("explorer", ["config", "show", "--set", "nodes.endpoint=garbage"], ["endpoint", "PROTOCOL/HOST:PORT"]),
    ("explorer", ["config", "show", "--set", "nodes.endpoint=tcp/127.0.0.1:70000"], ["endpoint"]),
    ("explorer", ["config", "show", "--set", "track"], ["section.field=value"]),
    ("explorer", ["config", "show", "--config", "{pcd}"], ["cloud.pcd"]),
    ("explorer", ["node", "map", "--endpoint", "tcp/nowhere"], ["endpoint"]),
    ("explorer", ["node", "perceive"], ["--input", "--live"]),
    ("explorer", ["serve", "--input", "{not_a_bag}", "--endpoint", "garbage"], ["endpoint"]),
    ("explorer", ["demo", "--segmenter", "clipseg"], ["--model"]),
    ("explorer", ["model", "export", "--out", "{root}/model"], ["--source", "--random-init", "--tiny"]),
    ("explorer", ["frobnicate"], ["frobnicate"]),
    (
        "inspector",
        ["listen", "--connect", "tcp/127.0.0.1:1", "--mission", "m", "--out", "{root}/insp", "--eta", "-1"],
        ["eta_m"],
    ),
    ("inspector", ["export", "--from", "{run}", "--ros2-bag", "{root}/bag2"], ["plan.json"]),
    ("inspector", ["export", "--from", "{root}/nowhere", "--ros2-bag", "{root}/bag2"], ["does not exist"]),
    ("inspector", ["listen", "--connect", "garbage", "--mission", "m", "--out", "{root}/insp"], ["endpoint"]),
    (
        "inspector",
        ["listen", "--connect", "tcp/127.0.0.1:1", "--mission", "m", "--out", "{root}/insp", "--tls-ca", "{pcd}"],
        ["--tls"],
    ),
]


@pytest.mark.parametrize("prog, args, words", CASES, ids=[" ".join(c[1][:2]) + f" #{i}" for i, c in enumerate(CASES)])
def test_bad_input_is_one_clean_line_with_exit_code_2(prog, args, words, files):
    argv = [a.format(**{k: str(v) for k, v in files.items()}) for a in args]
    result = _run(prog, *argv)
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"{prog}: error: "), lines[0]
    assert "Traceback" not in result.stderr and "Traceback" not in result.stdout
    for word in words:
        assert word in lines[0], (word, lines[0])


def test_debug_brings_the_traceback_back(files):
    result = _run("explorer", "sim", "--out", str(files["root"] / "sim"), "--duration", "-1", "--debug")
    assert result.returncode != 0 and "Traceback" in result.stderr and "ValidationError" in result.stderr


def test_serve_on_a_taken_port_fails_at_once(files):
    """Something already listens on the router's port: serve says so and exits 2, instead of its
    client session waiting forever for a router that never comes."""
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        bag = files["root"] / "bag"
        bag.mkdir(exist_ok=True)
        result = _run(
            "explorer",
            "serve",
            "--input",
            str(bag),
            "--endpoint",
            f"tcp/127.0.0.1:{port}",
            "--state",
            str(files["root"] / "state"),
            timeout=60,
        )
    assert result.returncode == 2, result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert f"cannot listen on tcp/127.0.0.1:{port}" in line and "choose another --endpoint" in line, line


def test_a_good_command_still_succeeds():
    result = _run(
        "explorer",
        "config",
        "show",
        "--set",
        "nodes.endpoint=tls/[::1]:7447",
        "--set",
        "nodes.tls_root_ca=a",
        "--set",
        "nodes.tls_certificate=b",
        "--set",
        "nodes.tls_private_key=c",
    )
    assert result.returncode == 0 and "tls/[::1]:7447" in result.stdout, result.stderr
    assert _run("inspector", "--version").returncode == 0
