"""Shared test setup.

Under CI (`CI` set, as `.ci/run` does) a skipped test fails the run: a missing Chromium,
network namespace support, `../shared`, the CLIP BPE file or Node must not turn into a green
run that proved nothing. That holds for skips at collection too (a module-level
`pytest.importorskip` or `pytest.skip(allow_module_level=True)`): the module's collection then
fails. The only skips CI accepts are the ones in `CI_ALLOWED_SKIPS` below, each with the reason
it cannot run on the CI machine (docs/reliability.md, section 5 "The suite").
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"

# test node id prefix -> why CI may skip it. Keep this list short; every entry is a hole.
CI_ALLOWED_SKIPS: dict[str, str] = {}


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() not in ("", "0", "false", "no")


def _allowed(nodeid: str) -> bool:
    return any(nodeid.startswith(prefix) for prefix in CI_ALLOWED_SKIPS)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if not (_in_ci() and report.skipped) or hasattr(report, "wasxfail") or _allowed(item.nodeid):
        return
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    report.outcome = "failed"
    report.longrepr = (
        f"skipped under CI, which must run every test ({reason}); install what it needs in `make setup` "
        "or add it to CI_ALLOWED_SKIPS in tests/conftest.py with the reason"
    )


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    """A skip raised while collecting a module skips every test in it without a run-time report,
    so pytest_runtest_makereport never sees it: under CI it fails the module's collection."""
    outcome = yield
    report = outcome.get_result()
    if not (_in_ci() and report.skipped) or _allowed(report.nodeid):
        return
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    report.outcome = "failed"
    report.longrepr = (
        f"{report.nodeid} skipped at collection under CI, which must run every test ({reason}); install what it "
        "needs in `make setup` or add it to CI_ALLOWED_SKIPS in tests/conftest.py with the reason"
    )


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data (real sensor data, the GM-KUM mesh); skips the test without it."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"{SHARED_DATA} is absent (needs ../shared/data)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def tiny_clipseg_bundle(tmp_path_factory) -> Path:
    """A tiny CLIPSeg (random weights) exported by the project's own exporter: the real
    three-graph onnxruntime path at a test's cost (accuracy means nothing with random weights)."""
    from explorer_tools.clipseg_export import export_model, load_source

    model, processor, vocab, merges, info = load_source(tiny=True, seed=0)
    out = tmp_path_factory.mktemp("tiny_clipseg")
    export_model(model, processor, vocab, merges, info, out)
    return out


@pytest.fixture
def supervisor():
    """An explorer/supervisor.py Supervisor for a test's processes: whatever the test left
    running is stopped at its end (reverse start order, SIGINT then SIGKILL after 60 s)."""
    from explorer.supervisor import Supervisor

    with Supervisor(stop_timeout_s=60.0) as sup:
        yield sup
