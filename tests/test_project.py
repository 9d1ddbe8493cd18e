"""The foundation the rest stands on: the layout, one distribution with its extras and console
scripts, the README's two commands with `.ci/run` calling exactly its test command, a test run
that collects nothing failing loudly, and msgpack confined to the one codec module."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

import explorer
import inspector_stub

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PROJECT = PYPROJECT["project"]


def _names(requirements: list[str]) -> set[str]:
    return {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower() for r in requirements}


def test_layout_of_the_design_card():
    for folder in (
        "explorer",
        "inspector_stub",
        "schema",
        "deploy",
        "tests",
        "docs",
        "bench",
        ".ci",
    ):
        assert (ROOT / folder).is_dir(), folder
    for file in ("pyproject.toml", "README.md", "Makefile"):
        assert (ROOT / file).is_file(), file
    assert os.access(ROOT / ".ci" / "run", os.X_OK), ".ci/run must be executable"


def test_one_distribution_three_packages_two_scripts_and_the_extras():
    assert PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"] == [
        "explorer*",
        "inspector_stub*",
        "schema*",
    ]
    # The exporter lives outside the runtime package but ships with it (`explorer model export`).
    from setuptools import find_packages

    found = find_packages(str(ROOT), include=PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"])
    assert "explorer_tools" in found and "explorer.see" in found and not any(p.startswith("tests") for p in found)
    assert PROJECT["scripts"] == {
        "explorer": "explorer.cli:entry",
        "inspector": "inspector_stub.cli:entry",
    }
    card = {
        "eclipse-zenoh",
        "onnxruntime",
        "opencv-python-headless",
        "numpy",
        "scipy",
        "open3d",
        "msgpack",
        "pydantic",
    }
    assert card <= _names(PROJECT["dependencies"])
    assert any(re.fullmatch(r"pydantic>=2[^,]*,<3", r) for r in PROJECT["dependencies"]), (
        "pydantic v2"
    )
    extras = PROJECT["optional-dependencies"]
    assert {"torch", "transformers", "onnx"} <= _names(extras["export"])
    assert {"pytest", "hypothesis", "ruff"} <= _names(extras["dev"])
    # The export extra is for exporting models only: nothing at run time needs it.
    assert not {"torch", "transformers"} & _names(PROJECT["dependencies"])


def test_versions_agree():
    assert explorer.__version__ == inspector_stub.__version__ == PROJECT["version"]


def _installed_script(name: str) -> Path:
    try:
        entry = {
            e.name: e.value
            for e in metadata.distribution(PROJECT["name"]).entry_points
            if e.group == "console_scripts"
        }
    except metadata.PackageNotFoundError:
        pytest.skip(f"{PROJECT['name']} is not installed: run `make setup`")
    assert entry.get(name) == PROJECT["scripts"][name]
    script = Path(sys.executable).parent / name
    if not script.exists():
        pytest.skip(f"no console script {script}: run `make setup`")
    return script


@pytest.mark.parametrize("name, package", [("explorer", explorer), ("inspector", inspector_stub)])
def test_console_script_version(name, package):
    """The installed scripts themselves (not CliRunner): `explorer --version`, `inspector --version`."""
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
    }  # this checkout's code, whatever the editable install points at
    result = subprocess.run(
        [str(_installed_script(name)), "--version"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"{name} {package.__version__}"


def _readme_commands() -> dict[str, str]:
    """The fenced block under "## The two commands": comment -> command."""
    section = (ROOT / "README.md").read_text().split("## The two commands", 1)[1]
    block = section.split("```bash", 1)[1].split("```", 1)[0]
    lines = [line.split("#", 1) for line in block.strip().splitlines()]
    return {comment.strip(): command.strip() for command, comment in lines}


def _ci_commands() -> list[str]:
    """What .ci/run executes, less the shebang, comments, shell options and the cd to the root."""
    lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    return [
        line
        for line in lines
        if line
        and not line.startswith("#")
        and not line.startswith("set -")
        and not line.startswith("cd ")
        and line != "export CI=true"  # the CI machine sets it too; skips then fail (tests/conftest.py)
    ]


def test_readme_has_two_commands_and_ci_runs_exactly_its_test_command():
    commands = _readme_commands()
    assert len(commands) == 2, commands
    (run,) = [c for comment, c in commands.items() if "main job" in comment]
    (test,) = [c for comment, c in commands.items() if "test" in comment and "CI" in comment]
    assert (run, test) == ("make run", "make test")
    assert _ci_commands() == [test]


def _fake_checkout(tmp_path: Path, test_source: str | None) -> Path:
    """A copy of the Makefile, .ci/run and pyproject.toml whose setup is already done (fresh
    markers, `.venv/bin/python` running this interpreter), and a tests/ folder with one test
    file or none."""
    root = tmp_path / "checkout"
    (root / ".ci").mkdir(parents=True)
    (root / "tests" / "node").mkdir(parents=True)
    for rel in (
        "Makefile",
        ".ci/run",
        "pyproject.toml",
        "tests/node/package.json",
        "tests/node/package-lock.json",
    ):
        shutil.copy(ROOT / rel, root / rel)
    if test_source is not None:
        (root / "tests" / "test_one.py").write_text(test_source)
    python = root / ".venv" / "bin" / "python"
    python.parent.mkdir(parents=True)
    python.write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    python.chmod(0o755)
    (root / "tests" / "node" / "node_modules").mkdir()
    later = (root / "pyproject.toml").stat().st_mtime + 60  # markers newer than what they depend on
    (root / ".cache" / "clip-bpe").mkdir(parents=True)
    for marker in (
        root / ".venv" / ".installed",
        root / "tests" / "node" / "node_modules" / ".installed",
        root / ".cache" / "clip-bpe" / ".downloaded",
    ):
        marker.touch()
        os.utime(marker, (later, later))
    return root


def _setup_is_done() -> None:
    packages = (
        re.search(r"^APT_PACKAGES := (.+)$", (ROOT / "Makefile").read_text(), re.M).group(1).split()
    )
    if shutil.which("make") is None or shutil.which("node") is None or shutil.which("dpkg") is None:
        pytest.skip("needs make, node and dpkg (run `make setup`)")
    if subprocess.run(["dpkg", "-s", *packages], capture_output=True).returncode != 0:
        pytest.skip("the Debian packages of `make setup` are not installed (a test never apt-gets)")


def test_ci_fails_when_pytest_collects_nothing(tmp_path):
    """pytest exits 5 when it collects no test; `make test` and `.ci/run` must fail with it, not
    pass. The same checkout with one passing test passes, so the failure is the empty run's."""
    _setup_is_done()
    env = {
        k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "PYTEST_ADDOPTS")
    }
    env["PYTHONPATH"] = str(ROOT)
    empty = subprocess.run(
        [str(_fake_checkout(tmp_path / "empty", None) / ".ci" / "run")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert empty.returncode != 0, empty.stdout + empty.stderr
    assert "no tests ran" in empty.stdout
    one = subprocess.run(
        [
            str(
                _fake_checkout(tmp_path / "one", "def test_one():\n    assert True\n")
                / ".ci"
                / "run"
            )
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert one.returncode == 0, one.stdout + one.stderr
    assert "1 passed" in one.stdout


def test_only_the_codec_module_imports_msgpack():
    """Everything that reads or writes msgpack goes through schema/codec.py (the Node.js
    consumer under tests/node is the other-language check and uses its own library)."""
    pattern = re.compile(
        r"^\s*(import\s+(msgpack|ormsgpack|umsgpack)\b|from\s+(msgpack|ormsgpack|umsgpack)\b)|import_module\(\s*[\"']msgpack",
        re.M,
    )
    skip = {".venv", "node_modules", ".git", "runs", "build", "dist"}
    offenders = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT)
        if skip & set(rel.parts):
            continue
        if pattern.search(path.read_text(errors="replace")):
            offenders.append(str(rel))
    assert offenders == ["schema/codec.py"], offenders
