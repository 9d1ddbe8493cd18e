"""A fleet's figures (issue 23, part 8): alignment against the simulator's truth, duplicates
before and after merging, per-Explorer fidelity, and bytes on the link per Explorer.

    python bench/fleet.py [--align-seeds 0,1,2,20,...] [--apart-seeds 0,1,2] [--fidelity-seed 0]
                          [--work DIR] [--results DIR] [--variant NAME]

- alignment: per seed a two-Explorer fleet (explorer/sim/fleet.py, the compact network mine with
  its small sensors, routes overlapping 20 m at the first junction; `--drift` adds odometry drift);
  `explorer run` on both, alpha told its start pose, bravo not (it registers its map to alpha's,
  explorer/fleet/align.py). Error of bravo's world_from_odom against the truth at the junction
  (metres and degrees), status, reason, fitness. `--apart-seeds`: the same with routes that do not
  overlap (bravo stays on B); every one must be refused.
- fidelity and merging (`--fidelity-seed`): the test's fleet (tests/test_fleet.py: 320x240 camera
  at 5 Hz, 64 x 1024 LiDAR at 5 Hz, the oracle's pixel scales halved): per-Explorer recall and
  precision (explorer evaluate, mission frame), polygons of both against the fleet's truth before
  merging (duplicates: predictions beyond the true positives) and after (explorer/fleet/merge.py),
  and the bytes of each Explorer's handover (bundle + tile chunks: what an Inspector fetches).

Recordings and runs are kept under --work (default /tmp/persephone-bench-fleet) and reused.
The result is saved through bench/results.py (docs/results/fleet[-VARIANT].json).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a script: bench.results, explorer

from bench import results  # noqa: E402

SMALL_SENSORS: dict = {}  # fleet_mine's own: 320x240 at 2 Hz, 32 x 512 LiDAR at 5 Hz
TEST_SENSORS = dict(camera_rate_hz=5.0, lidar_beams=64, lidar_columns=1024)


def explorer_run(recording: Path, out: Path, overrides: list[str]) -> None:
    """`explorer run` on a recording, as its CLI (the bench drives the offline driver from outside)."""
    import subprocess

    sets = [a for o in overrides for a in ("--set", o)]
    cmd = [sys.executable, "-m", "explorer", "run", "--input", str(recording), "--out", str(out), "--quiet", *sets]
    subprocess.run(cmd, check=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})


def fleet_runs(work: Path, seed: int, sensors: dict, overlapping: bool, drift: bool, overrides: list[str]) -> dict:
    """Simulate (once) a two-Explorer fleet and run `explorer run` on both; returns paths and seconds."""
    from explorer.sim.fleet import fleet_mine, simulate_fleet, two_robot_fleet

    sim_dir = work / "sim"
    seconds = {}
    if not (sim_dir / "fleet.json").exists():
        tic = time.perf_counter()
        fleet = two_robot_fleet(fleet_mine(seed=seed, **sensors), overlap_m=20.0, overlapping=overlapping, drift=drift)
        simulate_fleet(fleet, sim_dir, progress=False)
        seconds["simulate"] = time.perf_counter() - tic
    record = json.loads((sim_dir / "fleet.json").read_text())
    alpha, bravo = record["robots"]
    runs = work / "runs"
    jobs = [
        (alpha, [f"align.world_from_odom={json.dumps(alpha['T_world_odom'])}", "robot_id=alpha"]),
        (
            bravo,
            [
                "align.surveyed=false",
                f"align.reference_run={runs / 'alpha'}",
                "align.reference_explorer=alpha",
                "robot_id=bravo",
            ],
        ),
    ]
    for robot, extra in jobs:
        out = runs / robot["name"]
        if not (out / "stats.json").exists():
            tic = time.perf_counter()
            explorer_run(sim_dir / robot["name"], out, overrides + extra)
            seconds[f"run_{robot['name']}"] = time.perf_counter() - tic
    return {"sim": sim_dir, "runs": runs, "record": record, "seconds": seconds}


def _bundle(run: Path):
    from schema import codec
    from schema.messages import HandoverBundle

    return codec.decode_as((run / "handover.msgpack").read_bytes(), HandoverBundle)


def _map(run: Path) -> np.ndarray:
    from explorer.pcd import read_pcd

    f = read_pcd(run / "map.pcd")
    return np.column_stack([f["x"], f["y"], f["z"]]).astype(np.float64)


def alignment_row(work: Path, seed: int, overlapping: bool, drift: bool, reference_work: Path | None = None) -> dict:
    """One registration of bravo's map to alpha's. Overlapping: through `explorer run` (the
    bundle's alignment) and again directly (explorer/fleet/align.register_maps, for the figures a
    bundle does not carry). Apart: bravo alone on B in the same mine, registered to alpha's map of
    the overlapping fleet of the same seed (`reference_work`)."""
    from explorer.config import load_config
    from explorer.fleet.align import alignment_error, register_maps
    from explorer.sim.fleet import fleet_mine, simulate_fleet, two_robot_fleet

    seconds = {}
    if overlapping:
        got = fleet_runs(work, seed, SMALL_SENSORS, True, drift, [])
        record, bravo_run, seconds = got["record"], got["runs"] / "bravo", got["seconds"]
        reference = got
        T_true = np.asarray(record["robots"][1]["T_world_odom"])
        overlap_m = record["driven_overlap_m"]["alpha/bravo"]
        bundle_status = _bundle(bravo_run).alignment.status
    else:
        reference = fleet_runs(reference_work, seed, SMALL_SENSORS, True, drift, [])
        sim_dir, bravo_run = work / "sim", work / "run"
        if not (sim_dir / "fleet.json").exists():
            tic = time.perf_counter()
            apart = two_robot_fleet(fleet_mine(seed=seed), overlap_m=20.0, overlapping=False, drift=drift)
            simulate_fleet(apart.model_copy(update={"robots": apart.robots[1:]}), sim_dir, progress=False)
            seconds["simulate"] = time.perf_counter() - tic
        if not (bravo_run / "stats.json").exists():
            explorer_run(sim_dir / "bravo", bravo_run, ["robot_id=bravo"])
        T_true = np.asarray(json.loads((sim_dir / "fleet.json").read_text())["robots"][0]["T_world_odom"])
        overlap_m = 0.0
        bundle_status = None
    T_alpha = np.asarray(reference["record"]["robots"][0]["T_world_odom"])
    alpha_world = _map(reference["runs"] / "alpha") @ T_alpha[:3, :3].T + T_alpha[:3, 3]
    bravo = _map(bravo_run)
    tic = time.perf_counter()
    result = register_maps(bravo, alpha_world, load_config().align)
    seconds["register"] = time.perf_counter() - tic
    junction_world = np.asarray(_junction(reference["sim"]), np.float64)
    junction_odom = np.linalg.inv(T_true) @ np.r_[junction_world, 1.0]
    metres, degrees = alignment_error(result.T_ref_odom, T_true, junction_odom[:3])
    row = {
        "seed": seed,
        "overlapping": overlapping,
        "drift": drift,
        "driven_overlap_m": overlap_m,
        "status": result.status,
        "bundle_status": bundle_status,
        "reason": result.reason,
        "detail": result.detail,
        "fitness": result.fitness,
        "rmse_m": result.rmse_m,
        "constraint": result.constraint,
        "overlap_points": result.overlap_points,
        # Of the transform it ended with (the coarse match when refused): how wrong a refusal was.
        "error_m": metres,
        "error_deg": degrees,
        "bravo_map_points": len(bravo),
        "seconds": seconds,
    }
    return row


def _junction(sim_dir: Path) -> list[float]:
    """World position of the first junction: the point of alpha's route nearest bravo's route end."""
    alpha = np.asarray(json.loads((sim_dir / "alpha" / "ground_truth.json").read_text())["route"]["polyline"])
    record = json.loads((sim_dir / "fleet.json").read_text())
    start = np.asarray(record["robots"][1]["T_world_odom"])[:3, 3]
    # bravo starts on B; the junction is the point of A (alpha's drive) nearest the middle of bravo's path.
    d = np.linalg.norm(alpha[:, :2] - start[:2], axis=1)
    return alpha[int(np.argmin(d))].tolist()


def fidelity_and_merge(work: Path, seed: int) -> dict:
    from explorer.evaluate import Deposit, evaluate
    from explorer.fleet.merge import bundle_sightings, merge_sightings
    from explorer.report import evaluate_run
    from explorer.sim.fleet import HALF_RESOLUTION_OVERRIDES

    got = fleet_runs(work, seed, TEST_SENSORS, True, False, list(HALF_RESOLUTION_OVERRIDES))
    record, runs, sim = got["record"], got["runs"], got["sim"]
    per_explorer, sightings, link = {}, [], {}
    for robot in record["robots"]:
        name = robot["name"]
        metrics, _ = evaluate_run(runs / name, sim / name / "ground_truth.json")
        per_explorer[name] = {
            k: metrics["overall"][k] for k in ("n_pred", "n_truth", "true_positives", "precision", "recall")
        }
        bundle = _bundle(runs / name)
        sightings += bundle_sightings(bundle, np.asarray(bundle.alignment.world_from_odom))
        chunks = sum(t.n_bytes for t in bundle.tiles)
        link[name] = {
            "bundle_bytes": (runs / name / "handover.msgpack").stat().st_size,
            "tile_chunks": len(bundle.tiles),
            "chunk_bytes": chunks,
            "map_points": sum(t.n_points for t in bundle.tiles),
        }
    truth = [Deposit.from_dict({**d, "corners": d["rectangle"]}) for d in record["deposits"] if d["seen_by"]]

    def scored(kept) -> dict:
        pred = [
            Deposit(f"{s.explorer_id}.{s.deposit_id}.{s.part}", s.mineral, s.centroid, s.normal, s.corners, 0)
            for s in kept
        ]
        overall = evaluate(pred, truth)["overall"]
        return {
            "polygons": overall["n_pred"],
            "true_positives": overall["true_positives"],
            "duplicates_or_false": overall["n_pred"] - overall["true_positives"],
            "precision": overall["precision"],
            "recall": overall["recall"],
        }

    merged = merge_sightings(sightings)
    return {
        "seed": seed,
        "truth_deposits": len(truth),
        "seen_by_both": sum(len(d["seen_by"]) == 2 for d in record["deposits"]),
        "per_explorer": per_explorer,
        "before_merge": scored(sightings),
        "after_merge": scored([sightings[i] for m in merged for i in m.keep]),
        "merged_groups_with_two_explorers": sum(m.duplicated for m in merged),
        "link": link,
        "seconds": got["seconds"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--align-seeds", default="0,1,2,20,21,22,23,24,25,26,27,28,29")
    ap.add_argument("--apart-seeds", default="0,1,2")
    ap.add_argument("--drift-seeds", default="", help="overlapping fleets with odometry drift on")
    ap.add_argument("--fidelity-seed", type=int, default=0, help="-1: skip")
    ap.add_argument("--work", type=Path, default=Path("/tmp/persephone-bench-fleet"))
    ap.add_argument("--variant", default=None)
    results.add_arguments(ap)
    args = ap.parse_args()
    run = results.start("fleet", variant=args.variant)

    def seeds(text: str) -> list[int]:
        return [int(s) for s in text.split(",") if s.strip()]

    rows = []
    for kind, seed_list, overlapping, drift in (
        ("overlap", seeds(args.align_seeds), True, False),
        ("drift", seeds(args.drift_seeds), True, True),
        ("apart", seeds(args.apart_seeds), False, False),
    ):
        for seed in seed_list:
            reference = args.work / f"overlap-{seed}"
            row = alignment_row(args.work / f"{kind}-{seed}", seed, overlapping, drift, reference)
            rows.append(row)
            print(json.dumps(row), flush=True)
    registered = [r for r in rows if r["overlapping"] and not r["drift"] and r["status"] == "registered"]
    summary = {
        "overlapping": sum(r["overlapping"] and not r["drift"] for r in rows),
        "registered": len(registered),
        "max_error_m": max((r["error_m"] for r in registered), default=None),
        "max_error_deg": max((r["error_deg"] for r in registered), default=None),
        "apart": sum(not r["overlapping"] for r in rows),
        "apart_refused": sum(not r["overlapping"] and r["status"] == "refused" for r in rows),
        "refusal_reasons": sorted({r["reason"] for r in rows if r["status"] == "refused"}),
    }
    print(json.dumps(summary), flush=True)
    figures = {"alignment": rows, "alignment_summary": summary}
    if args.fidelity_seed >= 0:
        figures["fidelity_merge"] = fidelity_and_merge(args.work / f"fidelity-{args.fidelity_seed}", args.fidelity_seed)
        print(json.dumps(figures["fidelity_merge"]), flush=True)
    path = run.save(figures, directory=args.results)
    print(f"saved {path}")


if __name__ == "__main__":
    main()
