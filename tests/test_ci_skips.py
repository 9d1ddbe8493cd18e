"""tests/conftest.py's CI rule, proved on scratch modules in a pytest subprocess (the real
conftest copied beside them): under CI=true a skip fails the run, whether it is raised while a
test runs or while its module is collected (a module-level `pytest.importorskip` of a missing
package), and the same modules skip cleanly without CI."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

CONFTEST = Path(__file__).with_name("conftest.py")
MISSING = "persephone_no_such_package_for_the_ci_rule"

MODULE_LEVEL = f'''
import pytest

pytest.importorskip("{MISSING}")


def test_never_runs():
    assert False, "collected although its import was skipped"
'''

MODULE_LEVEL_SKIP = """
import pytest

pytest.skip("not on this machine", allow_module_level=True)


def test_never_runs():
    assert False
"""

RUN_TIME = f'''
import pytest


def test_skips_while_running():
    pytest.importorskip("{MISSING}")
'''

PASSING = """
def test_passes():
    assert True
"""


def _pytest(folder: Path, ci: str | None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci is not None:
        env["CI"] = ci
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(folder)],
        cwd=folder,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture
def scratch(tmp_path) -> callable:
    def make(**modules: str) -> Path:
        folder = tmp_path / "scratch_suite"
        folder.mkdir()
        shutil.copy(CONFTEST, folder / "conftest.py")
        for name, text in modules.items():
            (folder / f"{name}.py").write_text(text)
        return folder

    return make


@pytest.mark.parametrize("module", [MODULE_LEVEL, MODULE_LEVEL_SKIP], ids=["importorskip", "skip-allow-module-level"])
def test_a_collection_time_skip_fails_the_run_under_ci(scratch, module):
    folder = scratch(test_scratch_skip=module, test_scratch_ok=PASSING)
    done = _pytest(folder, "true")
    assert done.returncode != 0, done.stdout
    assert "skipped at collection under CI" in done.stdout, done.stdout
    assert "test_scratch_skip.py" in done.stdout


def test_the_same_module_skips_cleanly_without_ci(scratch):
    folder = scratch(test_scratch_skip=MODULE_LEVEL, test_scratch_ok=PASSING)
    done = _pytest(folder, None)
    assert done.returncode == 0, done.stdout
    assert "1 passed, 1 skipped" in done.stdout, done.stdout
    assert _pytest(folder, "false").returncode == 0


def test_a_run_time_skip_fails_the_run_under_ci(scratch):
    folder = scratch(test_scratch_runtime=RUN_TIME)
    done = _pytest(folder, "true")
    assert done.returncode == 1, done.stdout
    assert "skipped under CI" in done.stdout and "1 failed" in done.stdout, done.stdout


def test_an_allowed_prefix_lets_a_collection_skip_through(scratch):
    folder = scratch(test_scratch_skip=MODULE_LEVEL, test_scratch_ok=PASSING)
    conftest = folder / "conftest.py"
    text = conftest.read_text()
    rule = "CI_ALLOWED_SKIPS: dict[str, str] = {}"
    assert rule in text, "the CI rule's allow-list moved: update this test"
    conftest.write_text(text.replace(rule, 'CI_ALLOWED_SKIPS: dict[str, str] = {"test_scratch_skip.py": "scratch"}'))
    done = _pytest(folder, "true")
    assert done.returncode == 0 and "1 passed, 1 skipped" in done.stdout, done.stdout


def test_the_docs_section_the_rule_cites_exists():
    cited = CONFTEST.read_text().split('docs/reliability.md, section 5 "', 1)[1].split('"', 1)[0]
    doc = (CONFTEST.parents[1] / "docs" / "reliability.md").read_text()
    assert f"## 5. {cited}\n" in doc
    assert "pytest_make_collect_report" in doc and "CI_ALLOWED_SKIPS" in doc
