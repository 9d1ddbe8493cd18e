"""Fidelity off the tuning set (slow; issue 14, part 7): seeds 20-22 of both mines (of the
sweep's 20-29, never used to choose a threshold), 40 s each, on the drifting /odom, through
`bench/fidelity.py` (separate `explorer sim` / `run` / `evaluate` processes, two at a time).

Per seed: the acceptance's worst-seed bar, precision and recall >= 0.75, and the median normal
error <= 5 degrees and median IoU >= 0.6 over that seed's matched deposits (a median pooled over a
mine let one seed's 9 degrees pass inside it); its strict score (`explorer evaluate`) is there and
no higher than the lenient one. Per mine over the three seeds: mean precision and recall >= 0.9,
median normal error <= 5 degrees and median IoU >= 0.6 over every matched deposit. A known miss is a strict xfail carrying its figures (the whole sweep
and what each miss was: docs/geometry.md, "Fidelity off the tuning set").

EXPLORER_FIDELITY_WORK=DIR keeps the recordings and runs in DIR (a finished run is not redone), to
re-score a sweep without simulating it again."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
GM_KUM = ROOT.parent / "shared" / "data" / "worlds" / "GM-KUM.stl"
SEEDS = (20, 21, 22)
MINES = ("procedural", "gm-kum")
pytestmark = [pytest.mark.slow, pytest.mark.timeout(3600)]

# Known misses, each a strict xfail with its figures: (mine, seed) -> why, mine -> why. None of
# these six recordings misses a bar, the per-seed normal and IoU bars included (seed medians
# 0.49-1.41 degrees, IoU 0.718-0.845: docs/geometry.md); a rule change that makes one miss must be
# recorded here, with the figures, or fixed.
KNOWN_SEED_MISSES: dict[tuple[str, int], str] = {}
KNOWN_MINE_MISSES: dict[str, str] = {}


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> dict:
    work = Path(os.environ.get("EXPLORER_FIDELITY_WORK") or tmp_path_factory.mktemp("fidelity"))
    mines = ",".join(m for m in MINES if m != "gm-kum" or GM_KUM.exists())
    args = [sys.executable, "bench/fidelity.py", "--work", str(work), "--seeds", f"{SEEDS[0]}-{SEEDS[-1]}"]
    # its saved result goes to the work folder, not over docs/results (the runs the docs quote)
    args += ["--mines", mines, "--variants", "drift", "--jobs", "2", "--results", str(work)]
    subprocess.run(args, cwd=ROOT, check=True, timeout=3300)
    return json.loads((work / "fidelity.json").read_text())


def _mine_param(mine: str):
    marks = [pytest.mark.skipif(mine == "gm-kum" and not GM_KUM.exists(), reason="../shared GM-KUM mesh absent")]
    if mine in KNOWN_MINE_MISSES:
        marks.append(pytest.mark.xfail(strict=True, reason=KNOWN_MINE_MISSES[mine]))
    return pytest.param(mine, marks=marks, id=mine)


def _seed_param(mine: str, seed: int):
    marks = [pytest.mark.skipif(mine == "gm-kum" and not GM_KUM.exists(), reason="../shared GM-KUM mesh absent")]
    if (mine, seed) in KNOWN_SEED_MISSES:
        marks.append(pytest.mark.xfail(strict=True, reason=KNOWN_SEED_MISSES[mine, seed]))
    return pytest.param(mine, seed, marks=marks, id=f"{mine}-{seed}")


@pytest.mark.parametrize(("mine", "seed"), [_seed_param(m, s) for m in MINES for s in SEEDS])
def test_every_seed_meets_the_worst_seed_bar(sweep, mine, seed):
    (row,) = [r for r in sweep["rows"] if r["mine"] == mine and r["seed"] == seed and r["variant"] == "drift"]
    assert row["n_truth"] >= 5, row
    assert row["precision"] >= 0.75 and row["recall"] >= 0.75, row
    assert row["normal_deg"] <= 5.0 and row["iou"] >= 0.6, row
    assert row["strict_recall"] is not None and row["strict_recall"] <= row["recall"], row
    assert len(row["strict"]) == row["n_truth"], row


@pytest.mark.parametrize("mine", [_mine_param(m) for m in MINES])
def test_each_mine_meets_the_bars_over_its_seeds(sweep, mine):
    s = sweep["summary"][f"{mine}/drift"]
    assert s["n"] == len(SEEDS)
    assert s["mean_precision"] >= 0.9 and s["mean_recall"] >= 0.9, s
    assert s["median_normal_deg"] <= 5.0 and s["median_iou"] >= 0.6, s
    assert s["pooled_bars_met"], s
