"""bench/results.py, the saved-result format every bench writes through (docs/results/): what a
result holds, that it reads back as written, and that bad names, non-JSON figures and files of
another format are refused with a clear error."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from bench import results
from bench.results import ROOT, ResultError


def test_a_saved_result_reads_back_with_commit_machine_command_and_figures(tmp_path):
    run = results.start("scale", variant="short", argv=[str(ROOT / "bench" / "scale.py"), "--minutes", "5"])
    figures = {"per_scan_ms": {"p50": np.float64(41.5), "p95": 60.25}, "scans": np.int64(300), "curve": np.arange(3)}
    path = run.save(figures, directory=tmp_path, machine_extra={"providers": ("CPUExecutionProvider",)})
    assert path == tmp_path / "scale-short.json"

    loaded = results.load("scale", "short", directory=tmp_path)
    assert loaded.figures == {"per_scan_ms": {"p50": 41.5, "p95": 60.25}, "scans": 300, "curve": [0, 1, 2]}
    assert loaded.command == ["bench/scale.py", "--minutes", "5"]
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    assert loaded.commit["sha"] == head and isinstance(loaded.commit["dirty"], bool)
    machine = loaded.machine
    assert machine["cores"] >= 1 and machine["usable_cores"] >= 1 and machine["cpu"]
    assert machine["providers"] == ["CPUExecutionProvider"] and len(machine["load_at_start"]) == 3
    assert loaded.started_utc <= loaded.finished_utc
    raw = json.loads(path.read_text())
    assert raw["format"] == results.FORMAT and raw["bench"] == "scale" and raw["variant"] == "short"
    assert not list(tmp_path.glob("*.partial"))


def test_no_variant_names_the_file_after_the_bench_and_load_all_finds_it(tmp_path):
    results.save("state_bytes", {"bytes_per_voxel": 12.5}, directory=tmp_path, argv=["bench/state_bytes.py"])
    results.save("see", {"x": 1}, variant="fp32", directory=tmp_path, argv=["bench/see.py"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["see-fp32.json", "state_bytes.json"]
    assert [(r.bench, r.variant) for r in results.load_all(tmp_path)] == [("see", "fp32"), ("state_bytes", None)]


@pytest.mark.parametrize(
    "bench, variant", [("Scale", None), ("scale/x", None), ("", None), ("scale", "a b"), ("scale", "-x")]
)
def test_bad_names_are_refused_before_the_run(bench, variant):
    with pytest.raises(ResultError):
        results.start(bench, variant)


def test_non_finite_figures_are_written_as_null(tmp_path):
    results.save("scale", {"ratio": float("nan"), "p95": [np.float64("inf"), 1.5]}, directory=tmp_path)
    assert results.load("scale", directory=tmp_path).figures == {"ratio": None, "p95": [None, 1.5]}


@pytest.mark.parametrize("figure", [object(), {(1, 2): 3}, {1.5: "float key"}])
def test_figures_that_are_not_json_are_refused_and_nothing_is_written(tmp_path, figure):
    with pytest.raises(ResultError, match="figures"):
        results.save("scale", {"bad": figure}, directory=tmp_path)
    assert not list(tmp_path.iterdir())


def test_a_file_of_another_format_or_renamed_is_refused(tmp_path):
    (tmp_path / "scale.json").write_text(json.dumps({"rows": []}))
    with pytest.raises(ResultError, match="not a bench result"):
        results.load("scale", directory=tmp_path)
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ResultError, match="broken.json"):
        results.load("broken", directory=tmp_path)
    saved = results.save("live", {"x": 1}, directory=tmp_path)
    saved.rename(tmp_path / "live-other.json")
    with pytest.raises(ResultError, match="file name differs"):
        results.load("live", "other", directory=tmp_path)
    data = json.loads((tmp_path / "live-other.json").read_text())
    del data["figures"]
    (tmp_path / "live.json").write_text(json.dumps(data))
    with pytest.raises(ResultError, match="missing figures"):
        results.load("live", directory=tmp_path)


def test_benches_run_as_scripts_can_import_it(tmp_path):
    """The benches run as `PYTHONPATH=<repo> python bench/<name>.py`, sys.path[0] their own folder:
    `from bench import results` must import there (a script elsewhere, PYTHONPATH the repository)."""
    script = tmp_path / "a_bench.py"
    script.write_text(
        "from bench import results\nprint(results.save('probe', {'x': 1}, directory=results.Path('.')))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True, check=True
    )
    assert results.load_path(tmp_path / out.stdout.strip()).command == [str(script)]


BENCHES = sorted(
    p.name for p in (ROOT / "bench").glob("*.py") if p.name not in {"__init__.py", "results.py", "tables.py"}
)
LIBRARIES = {"bars.py", "relay_sim.py", "sim_reference.py"}  # imported by benches, not run: no result of their own


@pytest.mark.parametrize("name", [n for n in BENCHES if n not in LIBRARIES])
def test_every_bench_saves_through_bench_results_and_runs_as_a_script(name, tmp_path):
    """Every bench starts a BenchRun and saves it, and takes --results; `--help` from another
    folder without PYTHONPATH proves its imports (bench.results included) work as a script."""
    text = (ROOT / "bench" / name).read_text()
    assert "results.start(" in text and ".save(" in text and "results.add_arguments(" in text, name
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench" / name), "--help"], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "--results" in done.stdout
