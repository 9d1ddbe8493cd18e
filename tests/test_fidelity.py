"""The acceptance bars on a full recording (slow): the procedural mine with a fixed seed, and the
real GM-KUM mine mesh when ../shared is present, through `explorer run` with the oracle segmenter
and `explorer evaluate`: recall and precision >= 0.9, median normal error <= 5 degrees, median
polygon IoU >= 0.6, and the bundle >= 100x smaller than the raw semantic cloud."""

from __future__ import annotations

from pathlib import Path

import pytest

from explorer.config import load_config
from explorer.report import evaluate_run
from explorer.run import run_offline
from explorer.sim.config import SimConfig
from explorer.sim.run import simulate

GM_KUM = Path(__file__).parents[1].parent / "shared" / "data" / "worlds" / "GM-KUM.stl"
pytestmark = pytest.mark.slow


def _score(tmp_path: Path, world: str) -> tuple[dict, dict]:
    mine, out = tmp_path / "mine", tmp_path / "run"
    simulate(SimConfig(world=world, seed=0, duration_s=40.0), mine, progress=False)
    stats = run_offline(mine, out, load_config(None, []), progress=False)
    metrics, table = evaluate_run(out, mine / "ground_truth.json")
    print(f"\n{world}:\n{table}\nbytes {stats['bytes']}")
    return metrics["overall"], stats


def _assert_bars(overall: dict, stats: dict) -> None:
    assert overall["n_truth"] >= 5
    assert overall["recall"] >= 0.9 and overall["precision"] >= 0.9, overall
    assert overall["normal_error_deg"]["median"] <= 5.0, overall
    assert overall["iou"]["median"] >= 0.6, overall
    assert stats["bytes"]["raw_over_bundle"] >= 100 and stats["bytes"]["mineral_over_bundle"] >= 100, stats["bytes"]


def test_procedural_mine_meets_the_bars(tmp_path):
    _assert_bars(*_score(tmp_path, "procedural"))


@pytest.mark.skipif(not GM_KUM.exists(), reason="../shared/data/worlds/GM-KUM.stl is absent")
def test_gm_kum_mine_meets_the_bars(tmp_path):
    _assert_bars(*_score(tmp_path, "gm-kum"))
