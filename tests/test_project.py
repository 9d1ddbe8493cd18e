"""The foundation the rest stands on: the layout, one distribution with its extras and console
scripts, the README's two commands with `.ci/run` calling exactly its test command, a test run
that collects nothing failing loudly, msgpack confined to the one codec module, and the layers'
import contract (docs/architecture.md, "Layers")."""

from __future__ import annotations

import ast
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
    assert any(re.fullmatch(r"pydantic>=2[^,]*,<3", r) for r in PROJECT["dependencies"]), "pydantic v2"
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
            e.name: e.value for e in metadata.distribution(PROJECT["name"]).entry_points if e.group == "console_scripts"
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
    packages = re.search(r"^APT_PACKAGES := (.+)$", (ROOT / "Makefile").read_text(), re.M).group(1).split()
    if shutil.which("make") is None or shutil.which("node") is None or shutil.which("dpkg") is None:
        pytest.skip("needs make, node and dpkg (run `make setup`)")
    if subprocess.run(["dpkg", "-s", *packages], capture_output=True).returncode != 0:
        pytest.skip("the Debian packages of `make setup` are not installed (a test never apt-gets)")


def test_ci_fails_when_pytest_collects_nothing(tmp_path):
    """pytest exits 5 when it collects no test; `make test` and `.ci/run` must fail with it, not
    pass. The same checkout with one passing test passes, so the failure is the empty run's."""
    _setup_is_done()
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "PYTEST_ADDOPTS")}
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
        [str(_fake_checkout(tmp_path / "one", "def test_one():\n    assert True\n") / ".ci" / "run")],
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


# --- The layers' import contract (docs/architecture.md, "Layers") --------------------------------
# Read statically with `ast`: every import in a file counts, those inside functions and under
# TYPE_CHECKING included (a lazy import is still a dependency), and import_module("...") literals.

LOCAL = ("explorer", "explorer_tools", "inspector_stub", "schema")
# Pure stages and the handover core: arrays and messages in and out, no transport, no driver.
STAGES = (
    "explorer.fleet",
    "explorer.see",
    "explorer.locate",
    "explorer.track",
    "explorer.model",
    "explorer.plan",
    "explorer.voxel_map",
    "explorer.pipeline",
    "explorer.message_memo",
    "explorer.memo",
    "explorer.map_stats",
    "explorer.miss_trace",
    "explorer.frames",
    "explorer.camera",
    "explorer.keyframes",
    "explorer.handover.tiles",
    "explorer.handover.map_codec",
    "explorer.handover.bundle",
    "explorer.handover.chunk_store",
    "explorer.handover.tile_table",
    "explorer.handover.budget",
)
# What every layer may use: atomic files, the checkpoint format, inputs and the segmenter factory.
NEUTRAL = ("explorer.files", "explorer.map_checkpoint", "explorer.inputs", "explorer.config")
TRANSPORT = (
    "zenoh",
    "explorer.transport",
    "explorer.channels",
    "explorer.node_stats",
    "explorer.acl",
    "explorer.status",
    "explorer.nodes",
    "explorer.handover.service",
    "explorer.handover.presence",
)
DRIVERS = (
    "explorer.run",
    "explorer.mainjob",
    "explorer.cli",
    "explorer.evaluate",
    "explorer.report",
    "explorer.plots",
    "explorer.html_report",
    "explorer.rerun_log",
    "explorer_tools",
)
# The Inspector (its own machine) needs from the Explorer's tree only: the wire contract (schema),
# the handover core it decodes tiles and keeps chunks with, the transport (sessions, the channel
# table, typed status), atomic files, its config sections, the PCD writer and the CLI's one-line
# errors and signal stop.
INSPECTOR_MAY_IMPORT = (
    "schema",
    "inspector_stub",
    "explorer.handover.tiles",
    "explorer.handover.map_codec",
    "explorer.handover.chunk_store",
    "explorer.handover.bundle",
    "explorer.transport",
    "explorer.channels",
    "explorer.node_stats",
    "explorer.status",
    "explorer.files",
    "explorer.config",
    "explorer.pcd",
    "explorer.cli_errors",
    "explorer.security_profile",
    "explorer.notify",
    "explorer.fleet.merge",  # a fleet's Inspector merges deposits two Explorers saw (pure)
    "explorer.fleet.align",  # a fleet's Inspector registers a not-surveyed Explorer's map (pure)
)
EXPORT_EXTRA = ("torch", "transformers", "onnx", "explorer_tools")


def _module_of(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module name `path` imports; `from a import b` gives a and a.b (b may be a module)."""
    module = _module_of(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*parent, base] if base else parent)
            names.add(base)
            names |= {f"{base}.{a.name}" for a in node.names if a.name != "*" and not a.name.startswith("__")}
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            names.add(node.args[0].value)
    return names


def _under(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _sources() -> dict[str, set[str]]:
    files = [p for top in (*LOCAL, "bench") for p in (ROOT / top).rglob("*.py")]
    return {_module_of(p): _imports(p) for p in files}


def _offenders(importers: tuple[str, ...], forbidden: tuple[str, ...], except_: tuple[str, ...] = ()) -> list[str]:
    return sorted(
        f"{module} imports {name}"
        for module, names in _sources().items()
        if _under(module, importers) and not _under(module, except_)
        for name in names
        if _under(name, forbidden)
    )


# Every module in one layer, lowest first: a module may import its own layer and those below, never
# one above (the most specific prefix names a module's layer; `pkg.__init__` is a package's own
# file). Within transport the order is sessions < channel rows < what is built on the rows, so
# transport.py never reaches back into the table.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("wire contract", ("schema",)),
    (
        "base",
        (
            "explorer.__init__",
            "explorer.config",
            "explorer.files",
            "explorer.cli_errors",
            "explorer.security_profile",
            "explorer.pcd",
            "explorer.notify",
        ),
    ),
    ("stages", (*STAGES, "explorer.handover.__init__")),
    ("sources", ("explorer.datasets", "explorer.sim")),  # recordings and the simulator: frames in
    ("neutral", ("explorer.inputs", "explorer.map_checkpoint")),
    ("sessions", ("explorer.transport",)),
    ("channel rows", ("explorer.channels",)),
    (
        "on the rows",
        ("explorer.node_stats", "explorer.acl", "explorer.status", "explorer.supervisor", "explorer.mission"),
    ),
    ("handover service", ("explorer.handover.service", "explorer.handover.presence")),
    ("processes", ("explorer.nodes", "explorer.relay", "inspector_stub")),
    (
        "drivers",
        (
            "explorer.run",
            "explorer.run_outcome",
            "explorer.mainjob",
            "explorer.cli",
            "explorer.__main__",
            "explorer.evaluate",
            "explorer.report",
            "explorer.plots",
            "explorer.html_report",
            "explorer.rerun_log",
            "explorer.config_docs",
            "explorer.testing",
            "explorer_tools",
        ),
    ),
    ("bench", ("bench",)),
)
# The only production modules that talk to Zenoh itself; everything else goes through them.
ZENOH_MODULES = ("explorer.transport", "explorer.channels")


def _packages() -> set[str]:
    return {_module_of(p) for top in (*LOCAL, "bench") for p in (ROOT / top).rglob("__init__.py")}


def _layer_of(module: str, packages: set[str]) -> int | None:
    """The index in LAYERS of `module`'s layer (its most specific prefix), None if it has none."""
    name = module + ".__init__" if module in packages else module
    found = [(len(p), i) for i, (_, prefixes) in enumerate(LAYERS) for p in prefixes if _under(name, (p,))]
    return max(found)[1] if found else None


def _upward(graph: dict[str, set[str]], packages: set[str]) -> list[str]:
    """Every import of a module from a higher layer than the importer's."""
    layer = {m: _layer_of(m, packages) for m in graph}
    return sorted(
        f"{m} ({LAYERS[layer[m]][0]}) imports {n} ({LAYERS[layer[n]][0]})"
        for m, names in graph.items()
        for n in names
        if n in graph and layer[m] is not None and layer[n] is not None and layer[n] > layer[m]
    )


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of `graph` (its strongly connected components of more than one module,
    Tarjan's algorithm without recursion)."""
    edges = {m: sorted(n for n in names if n in graph and n != m) for m, names in graph.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, 0)]
        while work:
            v, i = work.pop()
            if i == 0:
                index[v] = low[v] = len(index)
                stack.append(v)
                on_stack.add(v)
            if i < len(edges[v]):
                work.append((v, i + 1))
                w = edges[v][i]
                if w not in index:
                    work.append((w, 0))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            if low[v] == index[v]:
                component = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    component.append(w)
                    if w == v:
                        break
                if len(component) > 1:
                    cycles.append(sorted(component))
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[v])
    return cycles


def test_every_module_has_a_layer():
    packages = _packages()
    assert [m for m in sorted(_sources()) if _layer_of(m, packages) is None] == []


def test_nothing_imports_from_a_higher_layer():
    assert _upward(_sources(), _packages()) == []


def test_no_import_cycle():
    """Function-level imports count too: a lazy import that closes a circle still makes two
    modules one (transport and channels once did)."""
    assert _cycles(_sources()) == []


def test_only_transport_and_channels_import_zenoh():
    """Zenoh sits behind the sessions (explorer/transport.py) and the channel adapter
    (explorer/channels.py); tests and bench/ drive real sessions and are not production code."""
    importers = sorted(
        module
        for module, names in _sources().items()
        if not _under(module, ("bench",)) and any(_under(n, ("zenoh",)) for n in names)
    )
    assert importers == sorted(ZENOH_MODULES)


def test_the_contract_checks_fail_on_a_cycle_and_an_upward_import():
    """The checks above on a made-up graph: they can fail."""
    graph = {
        "explorer.transport": {"explorer.channels"},  # sessions reaching up to the rows ...
        "explorer.channels": {"explorer.transport", "schema.codec"},  # ... and back: a circle
        "explorer.pipeline": {"explorer.config"},
        "explorer.config": set(),
        "schema.codec": set(),
        "explorer.nodes.mapper": {"explorer.pipeline", "explorer.nodes.common"},
        "explorer.nodes.common": {"explorer.nodes.mapper"},
    }
    assert _cycles(graph) == [
        ["explorer.channels", "explorer.transport"],
        ["explorer.nodes.common", "explorer.nodes.mapper"],
    ]
    assert _upward(graph, set()) == ["explorer.transport (sessions) imports explorer.channels (channel rows)"]
    assert (
        _layer_of("explorer.handover", {"explorer.handover"}) == 2
        and _layer_of("explorer.handover.service", set()) == 8
    )


def test_stages_never_import_transport_or_nodes():
    assert _offenders((*STAGES, *NEUTRAL), TRANSPORT) == []


def test_stages_never_import_a_driver_or_the_scoring():
    """The pipeline fills what evaluate reads (explorer.map_stats), never the other way."""
    assert _offenders((*STAGES, *NEUTRAL), DRIVERS) == []


def test_online_code_never_imports_the_offline_driver():
    """The nodes, the main job and bench/ share explorer.inputs and explorer.map_checkpoint
    with `explorer run` instead of importing it."""
    assert _offenders(("explorer.nodes", "explorer.mainjob", "explorer.handover", "bench"), ("explorer.run",)) == []


def test_transport_never_imports_nodes_drivers_or_the_inspector():
    """The transport layer is shared by the Explorer's nodes and the Inspector: it sits below both."""
    transport = (
        "explorer.transport",
        "explorer.channels",
        "explorer.node_stats",
        "explorer.acl",
        "explorer.status",
        "explorer.handover.service",
        "explorer.handover.presence",
    )
    assert _offenders(transport, ("explorer.nodes", *DRIVERS, "inspector_stub")) == []
    assert _offenders(("explorer",), ("inspector_stub",)) == []  # the Explorer never imports the Inspector


def test_schema_imports_nothing_local():
    assert _offenders(("schema",), ("explorer", "explorer_tools", "inspector_stub")) == []


def test_the_inspector_imports_only_schema_the_handover_core_and_transport():
    offenders = sorted(
        f"{module} imports {name}"
        for module, names in _sources().items()
        if _under(module, ("inspector_stub",))
        for name in names
        if _under(name, LOCAL) and name != "explorer" and not _under(name, INSPECTOR_MAY_IMPORT)
    )
    assert offenders == []


def test_notify_imports_nothing_local():
    """sd_notify (readiness to systemd) is called by serve, the Inspector and the relay: the standard library only."""
    assert _offenders(("explorer.notify",), LOCAL) == []


def test_config_imports_nothing_local():
    """Every layer reads the config, the Inspector included: it depends on no other layer."""
    assert _offenders(("explorer.config",), LOCAL) == []


def test_the_runtime_never_imports_the_export_extra():
    """torch, transformers and onnx are the [export] extra's; only `explorer model export`
    reaches the exporter, lazily."""
    assert _offenders(("explorer", "inspector_stub", "schema"), EXPORT_EXTRA, except_=("explorer.cli",)) == []


def test_the_inspector_loads_no_stage_and_no_opencv():
    """What the imports above mean at run time: `inspector listen` starts without OpenCV or any
    Explorer stage (it once loaded Track, and OpenCV with it, to write a file atomically)."""
    code = (
        "import sys, inspector_stub.cli, inspector_stub.node, inspector_stub.receiver, inspector_stub.ros2_io\n"
        "bad = ('cv2', 'torch', 'open3d', 'explorer.see', 'explorer.locate', 'explorer.track', 'explorer.model',"
        " 'explorer.plan', 'explorer.pipeline', 'explorer.nodes', 'explorer.run')\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('cv2', 'torch', 'open3d') or m in bad))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
