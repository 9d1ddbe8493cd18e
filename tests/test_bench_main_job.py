"""bench/main_job.py's measurement and bench/tables.py's `main_job` block, on a small child process
and a synthetic result (the whole main job runs in tests/test_main_job.py, not here)."""

from __future__ import annotations

import json
import os
import sys

from bench import tables
from bench.main_job import from_summary, measure
from bench.results import BenchResult


def test_measure_counts_the_grandchildren_cpu_and_the_largest_rss(tmp_path):
    """The job's own work is in processes it starts: wait4's rusage must include a grandchild's
    CPU time and its resident set."""
    grandchild = "b = bytearray(200 * 1024 * 1024); b[::4096] = b'x' * len(b[::4096]); sum(range(3 * 10**7))"
    child = f"import subprocess, sys; subprocess.run([sys.executable, '-c', {grandchild!r}], check=True)"
    figures = measure([sys.executable, "-c", child], tmp_path / "log", dict(os.environ))
    assert figures["returncode"] == 0
    assert figures["peak_rss_largest_bytes"] >= 200 * 1024 * 1024
    assert figures["cpu_user_s"] + figures["cpu_system_s"] > 0.2  # the sum over 3e7 ints, in the grandchild
    assert figures["cpu_percent"] == 100 * (figures["cpu_user_s"] + figures["cpu_system_s"]) / figures["wall_s"]


def test_measure_reports_a_failing_command(tmp_path):
    figures = measure([sys.executable, "-c", "raise SystemExit(3)"], tmp_path / "log", dict(os.environ))
    assert figures["returncode"] == 3


def _summary(cached: bool, recall_hits: int = 12) -> dict:
    score = {
        "centroid_error_m": {"median": 0.03},
        "normal_error_deg": {"median": 0.7},
        "iou": {"median": 0.87},
    }
    return {
        "segmenter": "oracle: the simulator's masks",
        "bundle_version": 9,
        "received_equals_sent": True,
        "seconds": {
            ("step simulate (cached)" if cached else "step simulate"): 0.5 if cached else 100.0,
            "step mission": 40.0,
            "replay": 35.0,
            "step evaluate + plots": 4.0,
            "step rerun": 3.5,
        },
        "evaluation": {
            "overall": {
                **score,
                "n_truth": 13,
                "true_positives": recall_hits,
                "precision": 1.0,
                "recall": recall_hits / 13,
                "strict_recall": 11 / 13,
                "pieces_per_found_deposit": 1.0,
                "offset_m": {"median": 0.002},
            },
            "per_mineral": {"iron": score},
        },
        "counts": {"polygons": 12, "areas": 3, "map_points": 1000, "map_tiles": 4, "scans_integrated": 400},
        "bytes": {
            "raw_semantic_cloud": 1_000_000,
            "bundle_graph_and_polygons": 1000,
            "raw_over_bundle": 1000.0,
            "map_tiles_compressed": 500,
            "map_raw_float32": 12000,
            "map_compression": 24.0,
            "raw_over_bundle_and_map": 666.7,
        },
        "link": {
            "security": "none (plain TCP)",
            "nodes": {"perceive": {"received": 0, "sent": 800, "bytes_in": 0, "bytes_out": 7_000_000}},
            "inspector": {"received": 200, "bytes_in": 2_000_000, "fetched": 190, "completed_version": 9},
        },
        "outputs": {"rerun": "mission.rrd"},
    }


def _run(tmp_path, name: str, cached: bool) -> dict:
    out = tmp_path / name
    out.mkdir()
    (out / "summary.json").write_text(json.dumps(_summary(cached)))
    (out / "mission.rrd").write_bytes(b"r" * 1234)
    run = {
        "wall_s": 50.0,
        "cpu_user_s": 30.0,
        "cpu_system_s": 10.0,
        "cpu_percent": 80.0,
        "peak_rss_largest_bytes": 5e8,
        "peak_rss_tree_bytes": 1.5e9,
    }
    return {**run, **from_summary(out)}


def _result(figures: dict) -> BenchResult:
    return BenchResult(
        bench="main_job",
        variant=None,
        commit={"sha": "a" * 40, "dirty": False},
        command=["bench/main_job.py"],
        started_utc="2026-12-24T10:00:00Z",
        finished_utc="2026-12-24T10:05:00Z",
        machine={"cores": 2, "load_at_start": [5.0, 5.0, 5.0], "load": [6.0, 6.0, 6.0]},
        figures=figures,
    )


def test_from_summary_reads_the_fields_the_tables_use(tmp_path):
    run = _run(tmp_path, "fresh", cached=False)
    assert run["segmenter"] == "oracle"
    assert run["rerun_file_bytes"] == 1234
    assert run["link"]["inspector"]["completed_version"] == 9
    assert run["link"]["nodes"]["perceive"]["bytes_out"] == 7_000_000


def test_the_block_has_a_column_per_run_it_holds(tmp_path):
    both = {"command": "explorer demo", "mine": "procedural", "fresh": _run(tmp_path, "fresh", cached=False)}
    both["cached"] = _run(tmp_path, "cached", cached=True)
    text = tables.main_job_table({tables.MAIN_JOB_RESULT: _result(both)})
    assert "| simulate the mine | 100.0 s | 0.5 s (cache hit) |" in text
    assert "| **total wall time** (the whole command) | **50.0 s** | **50.0 s** |" in text
    assert "1.000 / 0.923 / 0.846 (1.00)" in text
    assert "| ... iron |" in text
    assert "2.0 MB in 200 messages, 190 chunks fetched" in text

    only_cached = {"command": "explorer demo", "mine": "procedural", "cached": both["cached"]}
    text = tables.main_job_table({tables.MAIN_JOB_RESULT: _result(only_cached)})
    assert "| step | cached recording |" in text and "empty cache" not in text
    assert "cached recording 50 s wall" in tables._main_job_headline(_result(only_cached))


def test_no_result_is_said_not_kept():
    assert tables.main_job_table({}).startswith("**not re-measured in this run**")
