"""Fidelity off the tuning set (issue 14, part 7): seeds 20-29 of both mines, 40 s each.

Per (mine, seed) two recordings, `explorer sim` with odometry drift on (`odom_drift=true`, the
simulator's stated rates: yaw random walk `odom_yaw_drift_deg_per_m` 0.05 deg per sqrt(m), scale
error 0.5 %): the world as it is (0 degrees) and turned by 45 degrees (`world_yaw_deg=45`). Then
`explorer run` (oracle segmenter, the frozen defaults) + `explorer evaluate` in four variants:

- `drift`: the 0-degree recording on its drifting /odom (the acceptance variant);
- `truth_odom`: the same recording on /ground_truth/odom, so drift's cost is the difference;
- `yaw45`: the 45-degree recording, drifting /odom;
- `harsh`: the 0-degree recording, drifting /odom, `see.oracle.profile=harsh`.

`--revisit SEEDS` measures instead what drift does where the route comes back (issue 14, part 1):
per seed a 215 s drive round a small network (`layout=network`, 130 m of drifts 10 m apart; the
route drives A, B back and A again, the second pass of A 120 m of path after the first), camera
320 x 240 at 2 Hz, LiDAR 32 x 512 at 2 Hz, drifting /odom; runs with re-localisation off
(`relocalise.enabled=false`), on (the default) and on /ground_truth/odom with it off.

Recordings and runs are kept under --work (a finished run is not redone, so a sweep that was
stopped goes on where it stopped); the table is printed and written as WORK/fidelity.md and
WORK/fidelity.json, and the result saved through `bench/results.py`: docs/results/
fidelity-sweep.json for the whole sweep, fidelity-<mines>-s<seeds>-<variants>.json for another
selection (`--results DIR` puts it elsewhere); `--table-from FILE` prints a saved result's
tables. Jobs run as separate processes, `--jobs` at a time, each one thread.

    PYTHONPATH=. python bench/fidelity.py --work runs/fidelity [--seeds 20-29] [--mines procedural,gm-kum]
        [--variants drift,truth_odom,yaw45,harsh] [--jobs 2] [--only sim]
    PYTHONPATH=. python bench/fidelity.py --work runs/fidelity --revisit 1,2
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script from anywhere: bench.results

from bench import results  # noqa: E402

DURATION_S = 40.0
# Variant -> (recording yaw in degrees, `explorer run` overrides).
VARIANTS: dict[str, tuple[int, list[str]]] = {
    "drift": (0, []),
    "truth_odom": (0, ["bag.odom=/ground_truth/odom"]),
    "yaw45": (45, []),
    "harsh": (0, ["see.oracle.profile=harsh"]),
}
REVISIT_SIM = [
    "layout=network",
    "total_length_m=130",
    "network_spacing_m=10",
    "n_junctions=1",
    "odom_drift=true",
    "camera_width=320",
    "camera_height=240",
    "camera_rate_hz=2",
    "lidar_rate_hz=2",
    "lidar_beams=32",
    "lidar_columns=512",
]
REVISIT_RUNS = {
    "relocalise off": ["relocalise.enabled=false"],
    "relocalise on": [],
    "ground-truth odometry": ["relocalise.enabled=false", "bag.odom=/ground_truth/odom"],
}
# The acceptance bars: means over a mine's seeds, the worst seed's precision and recall, and the
# median normal error and IoU both pooled over every matched deposit of the mine and per seed (a
# pooled median let GM-KUM seed 22's 9.19 degrees pass inside 4.40). Strict recall (`explorer
# evaluate`'s strict score) is reported beside them; no bar was set on it before it was measured.
BARS = {"mean_recall": 0.9, "mean_precision": 0.9, "worst": 0.75, "median_normal_deg": 5.0, "median_iou": 0.6}


def _env() -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return env


def _call(args: list[str], log: Path) -> None:
    with log.open("a") as f:
        f.write(f"$ {' '.join(args)}\n")
        f.flush()
        done = subprocess.run(args, stdout=f, stderr=subprocess.STDOUT, env=_env(), cwd=ROOT)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args[:4])} ... failed ({done.returncode}); see {log}")


def recording(work: Path, mine: str, seed: int, yaw: int) -> Path:
    """The recording's folder, simulated if it is not there yet."""
    rec = work / f"{mine}-s{seed}-y{yaw}"
    if (rec / "ground_truth.json").exists():
        if all("surface_cells" in d for d in json.loads((rec / "ground_truth.json").read_text())["deposits"]):
            return rec
        # made before the ground truth's surface cells: add them (nothing is rendered again)
        _call(
            [sys.executable, "-c", f"from explorer.sim.run import add_surface_cells; add_surface_cells({str(rec)!r})"],
            work / f"{rec.name}.log",
        )
        return rec
    shutil.rmtree(rec, ignore_errors=True)
    work.mkdir(parents=True, exist_ok=True)
    sets = ["odom_drift=true", f"world_yaw_deg={yaw}"]
    _call(
        [sys.executable, "-m", "explorer", "sim", "--out", str(rec), "--world", mine, "--seed", str(seed)]
        + ["--duration", str(DURATION_S), "--quiet"]
        + [a for s in sets for a in ("--set", s)],
        work / f"{rec.name}.log",
    )
    return rec


def scored_run(work: Path, mine: str, seed: int, variant: str) -> dict:
    """metrics.json of one variant's run (run + evaluate when not there yet), with the run's stats."""
    yaw, sets = VARIANTS[variant]
    rec = recording(work, mine, seed, yaw)
    out = rec / f"run_{variant}"
    log = work / f"{rec.name}.log"
    if not (out / "metrics.json").exists():
        shutil.rmtree(out, ignore_errors=True)
        _call(
            [sys.executable, "-m", "explorer", "run", "-i", str(rec), "-o", str(out), "--quiet"]
            + [a for s in sets for a in ("--set", s)],
            log,
        )
    if (
        not (out / "metrics.json").exists()
        or "whole_normal_error_deg" not in json.loads((out / "metrics.json").read_text())["overall"]
    ):
        # scored now, or before the strict score and the surface cells: the run stands, evaluate again
        _call(
            [
                sys.executable,
                "-m",
                "explorer",
                "evaluate",
                "--run",
                str(out),
                "--truth",
                str(rec / "ground_truth.json"),
            ],
            log,
        )
    metrics = json.loads((out / "metrics.json").read_text())
    return {"mine": mine, "seed": seed, "variant": variant, **_figures(metrics)}


def revisit_rows(work: Path, seed: int) -> list[dict]:
    """The revisit drive of one seed, simulated if needed, scored in the three REVISIT_RUNS."""
    rec = work / f"revisit-s{seed}"
    log = work / f"{rec.name}.log"
    if not (rec / "ground_truth.json").exists():
        shutil.rmtree(rec, ignore_errors=True)
        work.mkdir(parents=True, exist_ok=True)
        _call(
            [sys.executable, "-m", "explorer", "sim", "--out", str(rec), "--seed", str(seed), "--duration", "215"]
            + ["--quiet"]
            + [a for s in REVISIT_SIM for a in ("--set", s)],
            log,
        )
    rows = []
    for name, sets in REVISIT_RUNS.items():
        out = rec / f"run_{name.replace(' ', '_')}"
        if not (out / "metrics.json").exists():
            shutil.rmtree(out, ignore_errors=True)
            _call(
                [sys.executable, "-m", "explorer", "run", "-i", str(rec), "-o", str(out), "--quiet"]
                + [a for s in sets for a in ("--set", s)],
                log,
            )
            _call(
                [
                    sys.executable,
                    "-m",
                    "explorer",
                    "evaluate",
                    "--run",
                    str(out),
                    "--truth",
                    str(rec / "ground_truth.json"),
                ],
                log,
            )
        metrics = json.loads((out / "metrics.json").read_text())
        verdicts = [e["verdict"] for e in metrics.get("explanations", {}).get("false_positives", [])]
        stats = json.loads((out / "stats.json").read_text())
        rows.append(
            {
                "seed": seed,
                "run": name,
                **_figures(metrics),
                "split_pieces": verdicts.count("split piece"),
                "relocalise": stats.get("relocalise"),
                "relocalise_p95_ms": stats["stage_time"].get("relocalise", {}).get("p95_ms"),
            }
        )
    return rows


def _figures(metrics: dict) -> dict:
    o = metrics["overall"]
    why = metrics.get("explanations", {"truth": [], "false_positives": []})
    return {
        # what `explorer evaluate` says of each deposit not matched whole and of each false positive
        "misses": sorted(e["verdict"] for e in why["truth"] if e["verdict"] != "matched"),
        "false_positives": sorted(e["verdict"] for e in why["false_positives"]),
        "normals": [m["normal_error_deg"] for m in metrics["matches"]],
        # against each deposit's mean normal (the figure before the ground truth's surface cells)
        "whole_normals": [m.get("whole_normal_error_deg", m["normal_error_deg"]) for m in metrics["matches"]],
        "ious": [m["iou"] for m in metrics["matches"]],
        "n_truth": o["n_truth"],
        "n_pred": o["n_pred"],
        "precision": o["precision"],
        "recall": o["recall"],
        "normal_deg": o["normal_error_deg"]["median"],
        "whole_normal_deg": (o.get("whole_normal_error_deg") or o["normal_error_deg"])["median"],
        "iou": o["iou"]["median"],
        "centroid_m": o["centroid_error_m"]["median"],
        # the strict score (a run scored before it has none)
        "strict_recall": o.get("strict_recall"),
        "pieces_per_found": o.get("pieces_per_found_deposit"),
        "offset_m": (o.get("offset_m") or {}).get("median"),
        "strict": [
            {k: d[k] for k in ("truth_id", "mineral", "iou", "normal_error_deg", "offset_m", "map_offset_m", "failed")}
            for d in metrics.get("strict", [])
        ],
    }


def seed_bars_missed(row: dict) -> list[str]:
    """The per-seed bars a row misses: "P", "R" (worst-seed 0.75), "normal" (median > 5 deg), "IoU" (< 0.6)."""
    out = []
    if row["precision"] is None or row["precision"] < BARS["worst"]:
        out.append("P")
    if row["recall"] is None or row["recall"] < BARS["worst"]:
        out.append("R")
    if row["normal_deg"] is None or row["normal_deg"] > BARS["median_normal_deg"]:
        out.append("normal")
    if row["iou"] is None or row["iou"] < BARS["median_iou"]:
        out.append("IoU")
    return out


def summarise(rows: list[dict]) -> dict:
    """Per (mine, variant) and over both mines per variant: mean and worst seed of precision and
    recall, the median normal error and IoU over every matched deposit of those seeds (and the
    worst seed's median), and whether the acceptance bars hold."""
    out: dict[str, dict] = {}
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["mine"], r["variant"]), []).append(r)
        groups.setdefault(("both", r["variant"]), []).append(r)
    for (mine, variant), rs in sorted(groups.items()):
        p = np.array([r["precision"] for r in rs])
        rc = np.array([r["recall"] for r in rs])
        normal = np.array([v for r in rs for v in r["normals"]])
        iou = np.array([v for r in rs for v in r["ious"]])
        whole = np.array([v for r in rs for v in r.get("whole_normals", r["normals"])])
        seed_normal = [r["normal_deg"] for r in rs if r["normal_deg"] is not None]
        seed_iou = [r["iou"] for r in rs if r["iou"] is not None]
        s = {
            "n": len(rs),
            "mean_precision": float(p.mean()),
            "mean_recall": float(rc.mean()),
            "worst_precision": float(p.min()),
            "worst_recall": float(rc.min()),
            "median_normal_deg": float(np.median(normal)) if normal.size else None,
            "worst_normal_deg": max(seed_normal) if seed_normal else None,
            "median_whole_normal_deg": float(np.median(whole)) if whole.size else None,
            "median_iou": float(np.median(iou)) if iou.size else None,
            "worst_iou": min(seed_iou) if seed_iou else None,
            "mean_strict_recall": _mean([r.get("strict_recall") for r in rs]),
            "worst_strict_recall": _min([r.get("strict_recall") for r in rs]),
            "mean_pieces_per_found": _mean([r.get("pieces_per_found") for r in rs]),
            "median_offset_m": _median([d["offset_m"] for r in rs for d in r.get("strict", [])]),
            # seed -> the per-seed bars it misses
            "seeds_missing_bars": {str(r["seed"]): m for r in rs if (m := seed_bars_missed(r))},
        }
        s["pooled_bars_met"] = bool(
            s["mean_precision"] >= BARS["mean_precision"]
            and s["mean_recall"] >= BARS["mean_recall"]
            and min(s["worst_precision"], s["worst_recall"]) >= BARS["worst"]
            and s["median_normal_deg"] is not None
            and s["median_normal_deg"] <= BARS["median_normal_deg"]
            and s["median_iou"] >= BARS["median_iou"]
        )
        s["bars_met"] = s["pooled_bars_met"] and not s["seeds_missing_bars"]
        out[f"{mine}/{variant}"] = s
    return out


def _known(values) -> list[float]:
    return [float(v) for v in values if v is not None]


def _mean(values) -> float | None:
    v = _known(values)
    return float(np.mean(v)) if v else None


def _min(values) -> float | None:
    v = _known(values)
    return min(v) if v else None


def _median(values) -> float | None:
    v = _known(values)
    return float(np.median(v)) if v else None


def markdown(rows: list[dict], summary: dict, variants: list[str]) -> str:
    def cell(r: dict) -> str:
        n = "-" if r["normal_deg"] is None else f"{r['normal_deg']:.2f}"
        i = "-" if r["iou"] is None else f"{r['iou']:.3f}"
        sr = "-" if r.get("strict_recall") is None else f"{r['strict_recall']:.3f}"
        return f"{r['n_pred']}/{r['n_truth']} {r['precision']:.3f} / {r['recall']:.3f} / {n} / {i} / {sr}"

    by = {(r["mine"], r["seed"], r["variant"]): r for r in rows}
    lines = [
        "| mine | seed | " + " | ".join(variants) + " |",
        "|---|---|" + "---|" * len(variants),
    ]
    for mine, seed in sorted({(r["mine"], r["seed"]) for r in rows}):
        cells = [cell(by[mine, seed, v]) if (mine, seed, v) in by else "" for v in variants]
        lines.append(f"| {mine} | {seed} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "| mine | variant | deposits not matched whole, by verdict | false positives, by origin |",
        "|---|---|---|---|",
    ]
    for mine, variant in sorted({(r["mine"], r["variant"]) for r in rows}):
        rs = [r for r in rows if r["mine"] == mine and r["variant"] == variant]
        lines.append(
            f"| {mine} | {variant} | {_counts(v for r in rs for v in r['misses'])} | "
            f"{_counts(v for r in rs for v in r['false_positives'])} |"
        )
    lines += [
        "",
        "| mine | variant | seeds | mean P | mean R | worst P | worst R | median normal | worst seed's "
        "| median normal vs the deposit's mean | median IoU "
        "| worst seed's | mean strict R | worst strict R | pieces per found | median offset m | seeds missing a bar "
        "| bars |",
    ]
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for key, s in summary.items():
        mine, variant = key.split("/")

        def f(v, fmt):
            return "-" if v is None else format(v, fmt)

        lines.append(
            f"| {mine} | {variant} | {s['n']} | {s['mean_precision']:.3f} | {s['mean_recall']:.3f} | "
            f"{s['worst_precision']:.3f} | {s['worst_recall']:.3f} | {f(s['median_normal_deg'], '.2f')} | "
            f"{f(s['worst_normal_deg'], '.2f')} | {f(s.get('median_whole_normal_deg'), '.2f')} | "
            f"{f(s['median_iou'], '.3f')} | {f(s['worst_iou'], '.3f')} | "
            f"{f(s['mean_strict_recall'], '.3f')} | {f(s['worst_strict_recall'], '.3f')} | "
            f"{f(s['mean_pieces_per_found'], '.2f')} | {f(s['median_offset_m'], '.3f')} | "
            f"{_missing(s['seeds_missing_bars'])} | {'met' if s['bars_met'] else 'missed'} |"
        )
    return "\n".join(lines)


def _missing(seeds: dict) -> str:
    return ", ".join(f"{seed} ({' '.join(bars)})" for seed, bars in seeds.items()) or "none"


def _counts(verdicts) -> str:
    counts = Counter(verdicts)
    return ", ".join(f"{k} {n}" for k, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))) or "none"


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--seeds", default="20-29")
    ap.add_argument("--mines", default="procedural,gm-kum")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", choices=["sim"], help="sim: make the recordings only")
    ap.add_argument("--revisit", help="seeds of the revisit drive (measures drift where the route comes back)")
    ap.add_argument(
        "--table-from", type=Path, help="print the tables of a saved result (docs/results/fidelity-*.json) and stop"
    )
    results.add_arguments(ap)
    args = ap.parse_args()
    if args.table_from:
        saved = results.load_path(args.table_from).figures
        print(markdown(saved["rows"], saved["summary"], saved["variants"]))
        return
    if args.revisit:
        run = results.start("fidelity", variant="revisit")
        rows = [r for seed in _seeds(args.revisit) for r in revisit_rows(args.work, seed)]
        print(
            "| seed | run | polygons / deposits | precision | recall | split pieces | median centroid error m | "
            "median IoU | revisit scans / registrations accepted / rejected |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            rl = r["relocalise"] or {}
            print(
                f"| {r['seed']} | {r['run']} | {r['n_pred']} / {r['n_truth']} | {r['precision']:.3f} | {r['recall']:.3f} | "
                f"{r['split_pieces']} | {r['centroid_m']:.3f} | {r['iou']:.3f} | "
                f"{rl.get('revisit_scans', 0)} / {rl.get('accepted', 0)} / {rl.get('rejected', 0)} |"
            )
        (args.work / "revisit.json").write_text(json.dumps(rows, indent=1))
        print(f"saved {run.save({'rows': rows}, directory=args.results)}")
        return
    seeds, mines, variants = _seeds(args.seeds), args.mines.split(","), args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    t0 = time.perf_counter()
    run = results.start("fidelity", variant=result_variant(mines, args.seeds, variants))
    if args.only == "sim":
        jobs = sorted({(m, s, VARIANTS[v][0]) for m in mines for s in seeds for v in variants})
        with ThreadPoolExecutor(args.jobs) as pool:
            for rec in pool.map(lambda j: recording(args.work, *j), jobs):
                print(f"{rec.name} ({time.perf_counter() - t0:.0f} s)", flush=True)
        return

    # One job per (mine, seed): its variants in order, so a recording's runs follow its simulation.
    def job(ms: tuple[str, int]) -> list[dict]:
        rows = [scored_run(args.work, ms[0], ms[1], v) for v in variants]
        print(f"{ms[0]} seed {ms[1]} done ({time.perf_counter() - t0:.0f} s)", flush=True)
        return rows

    with ThreadPoolExecutor(args.jobs) as pool:
        rows = [r for rs in pool.map(job, [(m, s) for m in mines for s in seeds]) for r in rs]
    summary = summarise(rows)
    table = markdown(rows, summary, variants)
    print("cells: polygons/deposits, precision / recall / median normal error (deg) / median IoU / strict recall\n")
    print(table)
    (args.work / "fidelity.md").write_text(table + "\n")
    (args.work / "fidelity.json").write_text(json.dumps({"rows": rows, "summary": summary, "bars": BARS}, indent=1))
    figures = {"rows": rows, "summary": summary, "bars": BARS, "mines": mines, "seeds": seeds, "variants": variants}
    print(f"saved {run.save(figures, directory=args.results)}")


def result_variant(mines: list[str], seeds: str, variants: list[str]) -> str:
    """The saved result's variant: "sweep" for the whole sweep (seeds 20-29 of both mines, the four
    variants), else a name of the selection, so a part never overwrites the whole."""
    if (
        sorted(mines) == ["gm-kum", "procedural"]
        and _seeds(seeds) == list(range(20, 30))
        and variants == list(VARIANTS)
    ):
        return "sweep"
    return "-".join(["_".join(sorted(mines)), "s" + seeds.replace(",", "_"), "_".join(variants)])


if __name__ == "__main__":
    main()
