"""The figure tables of docs/benchmarks.md, docs/scale.md and docs/live.md, generated from the saved bench
results under docs/results/ (bench/results.py), so that a figure in the docs is the figure a
bench wrote, and a test fails when the two disagree:

    python -m bench.tables            # (re)write the generated blocks of both pages
    python -m bench.tables --check    # exit 1 if a block differs from what its results give

A generated block sits between two marker lines in the page,

    <!-- bench.tables begin NAME -->
    ...
    <!-- bench.tables end NAME -->

and everything between them is this module's output; the rest of the page is prose. A row whose
result file is absent says so ("not re-measured in this run") instead of keeping old figures.
"""

from __future__ import annotations

import argparse
import re
import shlex
import statistics
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.bars import last_over_first
from bench.results import RESULTS_DIR, ROOT, BenchResult, ResultError, load_path, result_name

DOCS = ROOT / "docs"
PAGES = (DOCS / "benchmarks.md", DOCS / "scale.md", DOCS / "live.md", DOCS / "security.md", DOCS / "geometry.md")
_BLOCK = re.compile(
    r"(?P<begin><!-- bench\.tables begin (?P<name>[a-z0-9_-]+) -->\n)(?P<body>.*?)(?P<end><!-- bench\.tables end (?P=name) -->)",
    re.S,
)


class TableError(ValueError):
    """A page whose markers are broken, or a block no renderer knows."""


Results = dict[str, BenchResult]  # result file name -> result


# --- formatting ----------------------------------------------------------------------------------


def _n(value: float, digits: int = 0) -> str:
    return f"{value:,.{digits}f}"


def _span(values: list[float], digits: int = 2, unit: str = "") -> str:
    lo, hi = min(values), max(values)
    return (
        f"{lo:.{digits}f}{unit}"
        if f"{lo:.{digits}f}" == f"{hi:.{digits}f}"
        else f"{lo:.{digits}f}-{hi:.{digits}f}{unit}"
    )


def _verdict(value: float, bar: float, below: bool = True) -> str:
    return "met" if (value <= bar if below else value >= bar) else "**missed**"


def _provenance(result: BenchResult) -> str:
    load = result.machine.get("load_at_start") or result.machine.get("load") or [float("nan")]
    sha = (result.commit.get("sha") or "unknown")[:7] + ("+" if result.commit.get("dirty") else "")
    name = result_name(result.bench, result.variant)
    return (
        f"[{name}](results/{name}): {result.started_utc[:10]}, commit {sha}, "
        f"{result.machine.get('cores')} cores, load {load[0]:.1f}"
    )


# --- the headline rows of docs/benchmarks.md -----------------------------------------------------


def _schema_codec(r: BenchResult) -> str:
    f = r.figures
    mp, js = f["msgpack"], f["json"]
    return (
        f"one {_n(f['points'])}-point augmented cloud: msgpack with raw arrays {_n(mp['bytes'])} B "
        f"({mp['bytes'] / f['raw_bytes']:.3f}x the raw arrays), encode {mp['encode_ms']:.1f} ms, decode "
        f"{mp['decode_ms']:.1f} ms (best of {f['repeats']}); its JSON rendering {js['bytes'] / mp['bytes']:.1f}x the "
        f"bytes, {js['encode_ms'] / mp['encode_ms']:.0f}x slower to encode, {js['decode_ms'] / mp['decode_ms']:.0f}x "
        "slower to decode"
    )


def _geometry_stages(r: BenchResult) -> str:
    parts = []
    for s in r.figures["stages"]:
        total = 1e3 * (s["locate"] + s["track"] + s["model"])
        parts.append(
            f"{_n(s['points'])}-point scan: Locate {1e3 * s['locate']:.1f} + Track {1e3 * s['track']:.1f} + "
            f"Model {1e3 * s['model']:.1f} = {total:.0f} ms"
        )
    return "; ".join(parts) + f" (medians of {r.figures['frames']} frames; the frame budget is 100 ms)"


def _geometry_association(r: BenchResult) -> str:
    grid, linear = r.figures["association"]["hash grid"], r.figures["association"]["linear scan"]
    ratio = grid["n10000_s"] / grid["n100_s"]
    g = r.figures["grouping_per_box_s"]
    return (
        f"100 -> 10,000 boxes: {1e3 * grid['n100_s']:.1f} -> {1e3 * grid['n10000_s']:.1f} ms per frame, ratio "
        f"{ratio:.2f} with the hash grid (bar < 1.5: {_verdict(ratio, 1.5)}); "
        f"{linear['n10000_s'] / linear['n100_s']:.0f}x without it; fragment grouping per box 250 -> 4,000 boxes "
        f"{g['n4000'] / g['n250']:.2f}x"
    )


def _geometry_publish(r: BenchResult) -> str:
    parts = []
    for p in r.figures["publish"]:
        parts.append(
            f"{_n(p['boxes'])} boxes {p['incremental']:.2f} s vs {p['full']:.2f} s full refit "
            f"({p['full'] / p['incremental']:.1f}x; {p['full_mask']:.2f} s with the whole-map surface mask)"
        )
    kd = ", ".join(f"{p['group_dense'] / p['group_kd']:.1f}x" for p in r.figures["publish"])
    return (
        "CPU s per publish (2 new deposits, 8 re-observed, 2 m of new wall): "
        + "; ".join(parts)
        + f"; area grouping k-d tree vs dense matrix {kd} faster"
    )


def _revisit(r: BenchResult) -> str:
    rows = r.figures["rows"]
    seeds = sorted({row["seed"] for row in rows})
    order = ("relocalise off", "relocalise on", "ground-truth odometry")
    dup = []
    for seed in seeds:
        by_run = {row["run"]: row for row in rows if row["seed"] == seed}
        dup.append(f"{' / '.join(str(by_run[name]['split_pieces']) for name in order)} (seed {seed})")
    on = [row for row in rows if row["run"] == "relocalise on"]
    regs = ", ".join(f"{row['relocalise']['accepted']} of {row['relocalise']['revisit_scans']}" for row in on)
    return (
        f"duplicates (split pieces) {', '.join(dup)}; registrations accepted of revisit scans {regs}; "
        f"precision off / on {_span([row['precision'] for row in rows if row['run'] == 'relocalise off'], 3)} / "
        f"{_span([row['precision'] for row in on], 3)}"
    )


def _fidelity(r: BenchResult) -> str:
    parts = []
    for key, s in r.figures["summary"].items():
        if key.startswith("both/"):
            continue
        parts.append(
            f"{key}: {s['n']} seeds, mean P / R {s['mean_precision']:.3f} / {s['mean_recall']:.3f}, "
            f"mean strict R {s['mean_strict_recall']:.3f} (worst {s['worst_strict_recall']:.3f}), "
            f"median normal {s['median_normal_deg']:.2f} deg (worst seed {s['worst_normal_deg']:.2f}), "
            f"median IoU {s['median_iou']:.3f}, bars {'met' if s['bars_met'] else 'missed'}"
        )
    return "; ".join(parts)


def _normal_causes(r: BenchResult) -> str:
    rows = r.figures["rows"]
    counts: dict[str, int] = {}
    for row in rows:
        counts[row["cause"]] = counts.get(row["cause"], 0) + 1
    after = [row.get("after_normal_error_deg") for row in rows]
    still = sum(a is None or a > r.figures["threshold_deg"] for a in after)
    by = ", ".join(f"{k} {n}" for k, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))
    return f"{len(rows)} deposits over {r.figures['threshold_deg']:g} deg: {by}; over it after the fix: {still}"


def _sim(r: BenchResult) -> str:
    f = r.figures
    d = next(c for c in f["configs"] if c["config"].startswith("default"))
    per_second = f["camera_rate_hz"] * d["cam_new_cpu"] + f["lidar_rate_hz"] * d["lid_new_cpu"]
    return (
        f"640x480 camera {1 / d['cam_new_cpu']:.1f} frames per CPU s ({d['cam_old_cpu'] / d['cam_new_cpu']:.2f}x "
        f"the old renderer), 64x1024 LiDAR {1 / d['lid_new_cpu']:.1f} scans per CPU s "
        f"({d['lid_old_cpu'] / d['lid_new_cpu']:.2f}x); one second of the default mission "
        f"({f['camera_rate_hz']:g} + {f['lidar_rate_hz']:g} Hz) costs {per_second:.2f} CPU s "
        f"({1 / per_second:.2f}x real time on one core); noise-free images as the old renderer's but "
        f"{100 * d['diff_frac']:.4f} % of pixels (at most {d['diff_max']} DN)"
    )


def _handover(r: BenchResult) -> str:
    ratios = r.figures["ratios"]
    clouds = sorted({x["cloud"] for x in ratios})
    bounds = sorted({x["max_error_m"] for x in ratios})
    worst = min(ratios, key=lambda x: x["draco_over_ours_bytes"])
    return (
        f"Draco needs {_span([x['draco_over_ours_bytes'] for x in ratios])}x our bytes "
        f"({', '.join(clouds)}; {', '.join(f'{1e3 * b:g}' for b in bounds)} mm); the closest: "
        f"{worst['cloud']} at {1e3 * worst['max_error_m']:g} mm, {worst['draco']}"
        + ("" if r.figures["real_data"] else "; the real clouds (../shared/data/real) were absent")
    )


def _fleet_link(r: BenchResult) -> str:
    rows = r.figures["sizes"]
    held = [v["held_bytes"] for row in rows for per in row["per_inspector"].values() for v in per.values()]
    sizes = ", ".join(f"{row['explorers']}x{row['inspectors']} {row['wall_s']:.0f} s" for row in rows)
    complete = all(row["all_complete"] for row in rows)
    return (
        f"Explorers x Inspectors on loopback, replaying recorded handovers: every Inspector held every Explorer's "
        f"handover ({'all sizes' if complete else '**not all sizes**'}) after {sizes}; "
        f"{min(held) / 1e3:.0f}-{max(held) / 1e3:.0f} kB per Explorer per Inspector; "
        f"targets planned over all Inspectors {', '.join(str(row['targets_planned']) for row in rows)} "
        "(the 3rd and 4th Explorers replay the first two: their deposits merged, planned once)"
    )


def _fleet_truth(r: BenchResult) -> str:
    row = r.figures["sizes"][0]
    t = row["planned_against_truth"]
    return (
        f"{row['explorers']} Explorers x {row['inspectors']} Inspectors, separate processes on loopback, replaying "
        f"the two-Explorer fleet: {t['n_pred']} targets planned over all Inspectors for {t['n_truth']} deposits either "
        f"Explorer saw, {t['true_positives']} matched (precision {t['precision']:.2f}, recall {t['recall']:.2f}: each "
        f"planned exactly once), {row['targets_naming_several_explorers']} naming both Explorers"
    )


def _fleet(r: BenchResult) -> str:
    f = r.figures
    a = f["alignment_summary"]
    text = (
        f"alignment from an untold start, routes overlapping 20 m: {a['registered']}/{a['overlapping']} registered, "
        f"worst {a['max_error_m']:.3f} m / {a['max_error_deg']:.2f} deg "
        f"(bar 0.10 m / 1 deg: {_verdict(a['max_error_m'], 0.10)}, {_verdict(a['max_error_deg'], 1.0)}); "
        f"routes apart: {a['apart_refused']}/{a['apart']} refused ({', '.join(a['refusal_reasons']) or 'none'})"
    )
    m = f.get("fidelity_merge")
    if m:
        per = "; ".join(
            f"{name} recall {v['recall']:.2f} precision {v['precision']:.2f}" for name, v in m["per_explorer"].items()
        )
        text += (
            f"; two Explorers, {m['truth_deposits']} deposits ({m['seen_by_both']} seen by both): {per} (bar 0.9); "
            f"polygons beyond the true positives {m['before_merge']['duplicates_or_false']} before merging, "
            f"{m['after_merge']['duplicates_or_false']} after (recall {m['after_merge']['recall']:.2f})"
        )
    return text


def _ros2_map(r: BenchResult) -> str:
    f = r.figures
    recording = f.get("source", {}).get("recording")
    drive = f"the recorded mission {recording}" if recording else "a synthetic drive"
    text = (
        f"{f['versions']} versions of {drive} ({f['final_points'] / 1e6:.1f} M voxels, {f['final_tiles']} "
        f"tiles): {_n(f['whole_map_bytes'])} B whole map per plan, {_n(f['tiled_bytes'])} B tiled "
        f"({f['whole_over_tiled']:.1f}x less), **{f['tiled_over_distinct']:.3f}x** the "
        f"{f['distinct_tile_versions_bytes'] / 1e6:.1f} MB of distinct tile versions received (bar 1.3x: "
        f"{_verdict(f['tiled_over_distinct'], 1.3)})"
    )
    late = f.get("zenoh_late_joiner")
    if late:
        text += (
            f"; through Zenoh a late joiner gets the {late['tiles']} current tiles, {late['bytes'] / 1e6:.1f} MB, once"
        )
    return text


def _abuse(r: BenchResult) -> str:
    f = r.figures
    undisturbed = sorted(b["honest"]["seconds"] for b in f["baselines"])
    parts = []
    for mbit, rows in f["attacks"].items():
        cap = "uncapped" if float(mbit) == 0 else f"at {float(mbit):g} Mbit/s"
        if f.get("link") == "radio":
            cap = "attacker's hop unshaped" if float(mbit) == 0 else f"attacker's hop at {float(mbit):g} Mbit/s"
        cells = ", ".join(f"{row['attack']} {row['honest_time_ratio']:.2f}" for row in rows)
        rss = max(row["explorer_peak_rss_ratio"] for row in rows)
        done = all(row["honest_completed"] == 1 for row in rows)
        parts.append(
            f"{cap}: honest time x {cells}; Explorer peak RSS at most {rss:.2f}x (bar 1.3x: {_verdict(rss, 1.3)}); "
            f"the honest Inspector {'completed under every attack' if done else '**did not complete under every attack**'}"
        )
    return (
        f"{f['tiles']}-tile signed bundle over mTLS + ACL, attacks of {f['seconds']:g} s, each run "
        f"{f['repeat']} times, medians compared; undisturbed median {undisturbed[len(undisturbed) // 2]:.2f} s; "
        f"time bar 1.5x; " + "; ".join(parts)
    )


def _bundle(r: BenchResult) -> str:
    f = r.figures
    raw, graph = f["raw_semantic_bytes"]["v2"], f["bundle_graph_polygons_bytes"]["v2"]
    return (
        f"{_n(graph)} B vs {_n(raw)} B: {raw / graph:,.0f}x smaller (bar 100x: {_verdict(raw / graph, 100, below=False)}); "
        f"{f['raw_mineral_bytes_v2'] / graph:,.0f}x smaller than the mineral points alone; map tiles "
        f"{f['map_float32_bytes'] / f['map_tiles_bytes_v2']:.1f}x smaller than float32; version 2 sends "
        f"{f['v2_changed_tiles']} of {f['tiles_v2']} tiles"
    )


def _live_headline(r: BenchResult) -> str:
    labels = {
        "geometry_latency_p95_s": "geometry-only latency p95 s",
        "labelled_latency_p95_s": "labelled keyframes' p95 s",
        "min_keyframes_per_s": "keyframes per s (at least)",
        "map_rss_bytes_per_new_voxel": "map RSS B per new voxel",
        "other_rss_ratio": "other RSS ratio",
    }
    cells = []
    for s in r.figures["summaries"]:
        graded = s.get("bars") or {}
        cells.append(
            f"{s['segmenter']}, {r.figures['duration_s']:.0f} s{' looped' if r.figures.get('looped') else ''}: "
            f"{s['scans_mapped']:,} of {s['scans_in_bag']:,} scans mapped, {s['dropped'].get('overflow', 0):,} dropped; "
            + "; ".join(f"{label} {_graded_cell(graded[k])}" for k, label in labels.items() if k in graded)
        )
    return " / ".join(cells)


def _graded_cell(g: dict) -> str:
    value = "n/a" if g["value"] is None else f"{g['value']:.3g}"
    return f"{value} (bar {g['bar']:g}: {'met' if g['met'] else '**missed**'})"


def _see(r: BenchResult) -> str:
    """Three-graph vs reference usage and int8 vs fp32, on the minimum CPU time of the repeats."""
    cells = {
        (c["precision"], c["backend"], c["width"], c["height"], c["prompts"]): min(c["cpu_s"])
        for c in r.figures["latency"]
    }
    sizes = sorted({(w, h) for _, _, w, h, _ in cells})
    counts = sorted({p for *_, p in cells if p >= 2})
    parts = []
    for precision in ("fp32", "int8"):
        for w, h in sizes:
            ratios = [cells[(precision, "single", w, h, p)] / cells[(precision, "three", w, h, p)] for p in counts]
            met = all(x >= 0.7 * p for x, p in zip(ratios, counts, strict=True))
            shown = " / ".join(f"{x:.2f}x" for x in ratios)
            parts.append(f"{precision} {w}x{h} {shown} ({'met' if met else '**missed**'})")
    int8 = [cells[("fp32", "three", w, h, p)] / cells[("int8", "three", w, h, p)] for w, h in sizes for p in counts]
    peak = {(m["precision"], m["backend"]): m["peak"] for m in r.figures["memory_mib"]}
    return (
        f"three-graph vs reference, P = {' / '.join(map(str, counts))} prompts, CPU time: {'; '.join(parts)} "
        f"(bar 0.7 P); int8 vs fp32 (three-graph) {_span(int8)}x in CPU time (bar 1.8x: "
        f"{_verdict(min(int8), 1.8, below=False)}); peak RSS three-graph int8 {peak[('int8', 'three')]:.0f} MiB vs fp32 "
        f"{peak[('fp32', 'three')]:.0f} MiB; {r.figures['threads']} onnxruntime threads, best of {r.figures['repeats']}"
    )


def _overlabel(r: BenchResult) -> str:
    f = r.figures
    parts = []
    for name, rows in f["segmenters"].items():
        off, on = rows["off"], rows["on"]
        parts.append(
            f"{name}: Track {1e3 * off['track_median']:.0f} -> {1e3 * on['track_median']:.0f} ms CPU per frame "
            f"({off['track_median'] / on['track_median']:.2f}x; p95 {off['track_p95'] / on['track_p95']:.2f}x), one Model "
            f"pass {off['model']:.2f} -> {on['model']:.2f} s ({off['model'] / on['model']:.2f}x), polygons "
            f"{off['polygons']} / {on['polygons']}, recall {off['recall']:.3f} / {on['recall']:.3f}"
        )
    return f"{f['frames']} frames, cost bounds off -> on: " + "; ".join(parts)


def _relay(r: BenchResult) -> str:
    f = r.figures
    parts = []
    m = f.get("measured") or {}
    d = m.get("disjoint")
    if d:
        ratios = list(d["hop_ratio"].values())
        parts.append(
            f"{d['relays']}-relay chain, {d['loss_pct']} % loss, {d['rate']} per hop, one hop up at a time: bytes per hop "
            f"{' / '.join(f'{x:.2f}' for x in ratios)}x the payload (bar 1.3x: {_verdict(max(ratios), 1.3)}), complete "
            f"{d['completed_s']:.1f} s after {d['window_s_before_completion']:.1f} s of windows, ack at the Explorer "
            f"{d['acked_s']:.1f} s"
        )
    if m.get("path"):
        parts.append(
            f"every hop up at once: {_span(list(m['path']['hop_ratio'].values()), 1)}x per hop, complete in "
            f"{m['path']['completed_s']:.1f} s"
        )
    if "outage_cost_s" in m:
        parts.append(f"a 10 s outage of the middle hop costs {m['outage_cost_s']:.1f} s")
    if m.get("random"):
        parts.append(f"random hop windows: complete at {m['random']['completed_s']:.1f} s")
    chain = f["simulated"]["chain"].get("8/0.4")
    if chain:
        with_relays, routers = chain["store_and_forward"]["median_s"], chain["routers_only"]["median_s"]
        parts.append(
            f"simulation, 8 relays at 40 % down: {with_relays} s median with relays, "
            + (f"{routers} s without" if routers is not None else "never delivered without")
        )
    return "; ".join(parts) if parts else "simulation only"


def _scale_headline(r: BenchResult) -> str:
    graded = r.figures.get("graded")
    if graded is None:  # saved before bench/bars.py graded the results
        bars = r.figures.get("bars", {})
        return (
            f"{r.figures['mission_s'] / 60:.0f}-minute light-sensor mission (a shorter configuration): map CPU per scan "
            f"last 5 min / first 5 {bars.get('scan_cost_last_over_first', float('nan')):.2f} (bar 1.3), p95 "
            f"{bars.get('scan_p95_last_over_first', float('nan')):.2f}; checkpoint bytes per scan "
            f"{bars.get('checkpoint_bytes_last_over_first', float('nan')):.2f} (bar 1.3); no-change version "
            f"{100 * bars.get('no_change_over_full', float('nan')):.1f} % of a full encode (bar 5 %); details in scale.md"
        )
    shown = {
        "scan_median_last_over_first": "map CPU per scan, median, last 5 min / first 5",
        "scan_p95_last_over_first": "p95",
        "version_cpu_last_over_first": "CPU per version",
        "checkpoint_bytes_last_over_first": "checkpoint bytes per scan",
        "no_change_over_full": "no-change version / full encode",
    }
    cells = [f"{label} {_graded_cell(g)}" for key, label in shown.items() if (g := graded.get(key))]
    return f"{r.figures['mission_s'] / 60:.0f}-minute light-sensor mission, offline: " + "; ".join(cells)


def _odometry(r: BenchResult) -> str:
    cells = []
    for row in r.figures["rows"]:
        span = "100m" if "100m" in row["drift_pct"] else max(row["drift_pct"], default=None)
        ate = row["ate_m"]
        cell = (
            f"{row['world']} seed {row['seed']}, {row['path_m']:.0f} m: ATE odom {ate['odom']:.3f} / lidar "
            f"{ate['lidar']:.3f} m ({ate['lidar'] / ate['odom']:.2f}x)"
        )
        if span is not None:
            d = row["drift_pct"][span]
            ok = "met" if d["lidar"] <= d["odom"] else "**missed**"
            cell += (
                f", drift over {span[:-1]} m odom {d['odom']:.2f} / lidar {d['lidar']:.2f} % "
                f"({d['lidar'] / d['odom']:.2f}x; bar <= 1: {ok})"
            )
        cells.append(cell + f"; KISS-ICP {row['lidar_cpu_ms_per_scan']:.0f} ms CPU per scan")
    return "; ".join(cells)


def _scan_cost(r: BenchResult) -> str:
    f = r.figures
    g, lab = f["geometry"], f["labelled"]
    flat = max(g["last_over_first"], lab["last_over_first"])
    # A recording the bench simulated itself lives in a temporary scan_cost_* folder: no name to give.
    name = None if "scan_cost_" in f["recording"] else Path(f["recording"]).name
    return (
        f"{f'recording {name}, ' if name else ''}"
        f"{f['mission_s']:.0f} s mission, camera 1 Hz / LiDAR 2 Hz, oracle: geometry only {g['median_ms']:.1f} ms CPU "
        f"per scan ({g['scans']} scans), labelled {lab['median_ms']:.1f} ms ({lab['scans']}), "
        f"{f['labelled_over_geometry']:.1f}x; last quarter / first {g['last_over_first']:.2f} and "
        f"{lab['last_over_first']:.2f} (bar 1.3: {_verdict(flat, 1.3)})"
    )


@dataclass(frozen=True)
class Row:
    what: str
    command: str
    source: str | None  # result file name; None: no bench writes one (say where the figure is)
    headline: Callable[[BenchResult], str] | None
    details: str


FIDELITY_SWEEP = "fidelity-sweep.json"  # the whole sweep, bench/fidelity.py's defaults
NOT_RE_MEASURED = "**not re-measured in this run**: no saved result (earlier figures below)"

ROWS: tuple[Row, ...] = (
    Row(
        "See: three graphs vs reference usage; int8 vs fp32",
        "`PYTHONPATH=. python bench/see.py --repeats 3`",
        "see.json",
        _see,
        "[models.md](models.md#measured-figures)",
    ),
    Row(
        "Locate + Track + Model per frame",
        "`PYTHONPATH=. python bench/geometry.py`",
        "geometry.json",
        _geometry_stages,
        "[geometry.md](geometry.md)",
    ),
    Row(
        "Track: cost vs map size",
        "same run",
        "geometry.json",
        _geometry_association,
        "[geometry.md](geometry.md)",
    ),
    Row(
        "Model + Plan per publish: incremental vs full refit",
        "same run (`--only publish` for this part alone)",
        "geometry.json",
        _geometry_publish,
        "[geometry.md](geometry.md)",
    ),
    Row(
        "Drift on a revisit: re-localisation off / on / exact odometry",
        "`PYTHONPATH=. python bench/fidelity.py --work runs/fidelity --revisit 1,2`",
        "fidelity-revisit.json",
        _revisit,
        "[geometry.md](geometry.md#odometry-drift-and-re-localisation-on-revisits)",
    ),
    Row(
        "Fidelity, GM-KUM seeds 0-2 and 20-29, drifting odometry: lenient and strict",
        "`PYTHONPATH=. python bench/fidelity.py --work runs/fidelity --seeds 0-2,20-29 --mines gm-kum --variants drift`",
        "fidelity-gm-kum-s0-2_20-29-drift.json",
        _fidelity,
        "[geometry.md](geometry.md#the-gm-kum-normals-issue-25-part-2)",
    ),
    Row(
        "Fidelity off the tuning set: seeds 20-29 of both mines, 40 s; drifting odometry, true odometry, "
        "45 degrees, harsh oracle; lenient and strict",
        "`PYTHONPATH=. python bench/fidelity.py --work runs/fidelity` (about 2 h)",
        FIDELITY_SWEEP,
        _fidelity,
        "[geometry.md](geometry.md#fidelity-off-the-tuning-set)",
    ),
    Row(
        "GM-KUM normals over 10 degrees, by cause (before the tilt rule, after it)",
        "`PYTHONPATH=. python bench/normal_causes.py --work runs/fidelity --seeds 0-2,20-29 --variant drift_before "
        "--after drift`",
        "normal_causes-gm-kum-drift_before-drift.json",
        _normal_causes,
        "[geometry.md](geometry.md#the-gm-kum-normals-issue-25-part-2)",
    ),
    Row(
        "Track + Model with an over-labelling segmenter",
        "`PYTHONPATH=. python bench/overlabel.py --recording-frames 40`",
        "overlabel.json",
        _overlabel,
        "[geometry.md](geometry.md#bounded-cost-whatever-the-segmenter-says)",
    ),
    Row(
        "Map codec vs Draco at the same max error",
        "`PYTHONPATH=. python bench/handover.py`",
        "handover.json",
        _handover,
        "[handover.md](handover.md#6-measured-figures)",
    ),
    Row(
        "Handover bundle vs raw semantic cloud",
        "`PYTHONPATH=. python bench/bundle.py`",
        "bundle.json",
        _bundle,
        "[handover.md](handover.md#7-bundles-and-versions-on-a-pipeline-run)",
    ),
    Row(
        "Simulator speed",
        "`PYTHONPATH=. python bench/sim.py`",
        "sim.json",
        _sim,
        "[simulator.md](simulator.md#speed-benchsimpy)",
    ),
    Row(
        "Schema codec",
        "`PYTHONPATH=. python bench/schema_codec.py --repeats 3`",
        "schema_codec.json",
        _schema_codec,
        "[schema.md](schema.md)",
    ),
    Row(
        "Live: real rate through the processes",
        "`PYTHONPATH=. python bench/live.py --recording runs/default120 --segmenters oracle --variant default-2min-oracle`",
        "live-default-2min-oracle.json",
        _live_headline,
        "[live.md](live.md#measured-real-rate-on-this-machine-benchlivepy)",
    ),
    Row(
        "Long missions",
        "`PYTHONPATH=. python bench/scale.py --recording runs/mine1200 --only offline --variant 30min-light ...`",
        "scale-30min-light.json",
        _scale_headline,
        "[scale.md](scale.md)",
    ),
    Row(
        "Abuse: an admitted Inspector attacks the secured Explorer",
        "`PYTHONPATH=. python bench/abuse.py --seconds 5 --repeat 5`",
        "abuse.json",
        _abuse,
        "[security.md](security.md#bounded-under-abuse-budgets-and-size-filters-since-schema-14)",
    ),
    Row(
        "Abuse, each Inspector on its own radio hop (the honest one's at 4 Mbit/s)",
        "`PYTHONPATH=. python bench/abuse.py --link radio --seconds 10 --repeat 5` (root, netns)",
        "abuse-radio-4mbit.json",
        _abuse,
        "[security.md](security.md#bounded-under-abuse-budgets-and-size-filters-since-schema-14)",
    ),
    Row(
        "Breadcrumb relays",
        "`PYTHONPATH=. python bench/relay.py` (root, netns)",
        "relay.json",
        _relay,
        "[relay.md](relay.md)",
    ),
    Row(
        "LiDAR odometry (KISS-ICP) vs the drifting /odom, against the truth: procedural",
        "`PYTHONPATH=. python bench/odometry.py --world procedural --seeds 20`",
        "odometry-procedural-20.json",
        _odometry,
        "[odometry.md](odometry.md#measured-on-the-simulator)",
    ),
    Row(
        "same, procedural seed 21",
        "`PYTHONPATH=. python bench/odometry.py --world procedural --seeds 21`",
        "odometry-procedural-21.json",
        _odometry,
        "[odometry.md](odometry.md#measured-on-the-simulator)",
    ),
    Row(
        "same, GM-KUM (its longest drivable path is 81 m)",
        "`PYTHONPATH=. python bench/odometry.py --world gm-kum --seeds 20`",
        "odometry-gm-kum-20.json",
        _odometry,
        "[odometry.md](odometry.md#measured-on-the-simulator)",
    ),
    Row(
        "Every scan in the map: per-scan cost, geometry only vs labelled",
        "`PYTHONPATH=. python bench/scan_cost.py`",
        "scan_cost.json",
        _scan_cost,
        "[odometry.md](odometry.md#every-scan-in-the-map)",
    ),
    Row(
        "same, over the 30-minute mission",
        "`PYTHONPATH=. python bench/scan_cost.py --recording runs/mine1200 --set locate.sync_slop_s=0.25 --variant mine1200`",
        "scan_cost-mine1200.json",
        _scan_cost,
        "[odometry.md](odometry.md#every-scan-in-the-map)",
    ),
    Row(
        "Inspector ROS 2 map bytes: whole map per plan vs tiled",
        "`PYTHONPATH=. python bench/ros2_map.py --zenoh`",
        "ros2_map-zenoh.json",
        _ros2_map,
        "[ros2.md](ros2.md#the-map-follows-what-changed)",
    ),
    Row(
        "Inspector ROS 2 map bytes on the 30-minute mission",
        "`PYTHONPATH=. python bench/ros2_map.py --recording runs/mine1200 --set locate.sync_slop_s=0.25 --zenoh`",
        "ros2_map-mine1200-zenoh.json",
        _ros2_map,
        "[ros2.md](ros2.md#the-map-follows-what-changed)",
    ),
    Row(
        "A fleet: alignment, per-Explorer fidelity, merging",
        "`PYTHONPATH=. python bench/fleet.py --variant tuning`",
        "fleet-tuning.json",
        _fleet,
        "[fleet.md](fleet.md#measured)",
    ),
    Row(
        "A fleet on seeds nobody tuned on",
        "`PYTHONPATH=. python bench/fleet.py --variant heldout --align-seeds 40,41,42 --apart-seeds 40 --fidelity-seed 40`",
        "fleet-heldout.json",
        _fleet,
        "[fleet.md](fleet.md#measured)",
    ),
    Row(
        "A fleet: every deposit planned exactly once over two Inspectors",
        "`PYTHONPATH=. python bench/fleet_link.py --runs RUNS --truth SIM/fleet.json --sizes 2x2 --variant 2x2-truth`",
        "fleet_link-2x2-truth.json",
        _fleet_truth,
        "[fleet.md](fleet.md#measured)",
    ),
    Row(
        "A fleet on the link: Explorers x Inspectors",
        "`PYTHONPATH=. python bench/fleet_link.py --runs RUNS`",
        "fleet_link.json",
        _fleet_link,
        "[fleet.md](fleet.md#measured)",
    ),
    Row(
        "The main job end to end (`make run`): fidelity on the default mine, time from an empty cache and cached",
        "`PYTHONPATH=. python bench/main_job.py`",
        "main_job.json",
        lambda r: _main_job_headline(r),  # defined with its block below
        "[below](#the-main-job-make-run), [quickstart.md](quickstart.md)",
    ),
)


def headline_table(found: Results) -> str:
    lines = ["| what | command | measured (bar) | saved result | details |", "|---|---|---|---|---|"]
    for row in ROWS:
        result = found.get(row.source) if row.source else None
        command = row.command
        if result is not None and row.headline is not None:
            cell, where = row.headline(result), _provenance(result)
            if row.command != "same run":  # the command line the result was made with
                command = f"`PYTHONPATH=. python {shlex.join(result.command)}`"
        else:
            cell, where = NOT_RE_MEASURED, "none"
        lines.append(f"| {row.what} | {command} | {cell} | {where} | {row.details} |")
    return "\n".join(lines) + "\n"


# --- docs/scale.md ------------------------------------------------------------------------------


# The scale results docs/scale.md quotes, each in its own block: (block name, result file).
SCALE_RESULTS = (
    ("scale", "scale-10min-light.json"),
    ("scale_30min", "scale-30min-light.json"),
    ("scale_30min_rate1", "scale-30min-light-rate1.json"),
    ("scale_default", "scale-2min-default-rate1.json"),
)
# bench/bars.py's names, as the tables label them (the bar itself is the graded one in the result)
_SCALE_LABELS = {
    "scan_median_last_over_first": "map CPU per scan (decode + integrate + checkpoints amortised), median, last 5 min / first 5",
    "scan_cost_last_over_first": "map per-scan CPU, median, last 5 minutes / first 5",
    "scan_p95_last_over_first": "map CPU per scan, p95, last 5 min / first 5",
    "version_cpu_last_over_first": "CPU per version (map publish + handover version), median, last 5 min / first 5",
    "checkpoint_bytes_last_over_first": "checkpoint bytes written per scan, last 5 minutes / first 5",
    "no_change_over_full": "a version after scans that changed no tile / a full encode (worst probe)",
    "map_rss_growth_bytes_per_voxel": "map-node RSS growth per map voxel, bytes",
    "proc_scan_median_last_over_first": "processes: map process CPU per scan (all it does, per 5 s poll), median, last 5 / first 5",
    "proc_scan_p95_last_over_first": "processes: the same, p95",
    "replay_lag_max_s": "processes at rate 1: newest mapped scan behind wall time (growth since the first), worst poll, s",
    "replay_dropped": "processes: frames dropped (perceive overflow + map inbox full)",
    "replay_wall_over_mission": "processes: replay wall time / mission time",
}
_EARLIER_LABELS = {  # what the same names measured before bench/bars.py
    "scan_p95_last_over_first": "map per-scan CPU (integrate only), p95, median of per-minute p95s, last 5 / first 5",
    "scan_cost_last_over_first": "map per-scan CPU (integrate only), median of per-minute medians, last 5 / first 5",
    "no_change_over_full": "the same map published twice (no scan between) / a full encode (worst probe)",
    "map_rss_total_bytes_per_voxel": "map-node peak RSS per map voxel, process included, bytes",
}
_OLD_LIMITS = {  # results saved before bench/bars.py graded them
    "scan_cost_last_over_first": 1.3,
    "checkpoint_bytes_last_over_first": 1.3,
    "no_change_over_full": 0.05,
    "map_rss_growth_bytes_per_voxel": 400,
    "replay_wall_over_mission": 1.0,
}


def _version_split(versions: list[dict], per_minute: list[dict]) -> list[str]:
    """What a version's CPU is made of, as medians over its versions, in the per-version bar's
    two windows and every 5 minutes between them, for results whose versions record it (points
    encoded, Model's fits)."""
    if not versions or "points_encoded" not in versions[0]:
        return []
    boxes = {m["minute"]: m["boxes"] for m in per_minute}
    ratio = last_over_first([v["minute"] for v in versions], [v["cpu_s"] for v in versions])
    (a, b), (c, d) = ratio.first_minutes, ratio.last_minutes
    spans = [(a, b), *((m, min(m + b - a, c - 1)) for m in range(b + 1, c, b - a + 1)), (c, d)]
    lines = [
        "",
        "Per version, medians over the versions of each window (CPU s; a changed tile is encoded whole; "
        "the first and last rows are the per-version bar's windows):",
        "",
        "| minutes | versions | CPU s | map publish (Model + Plan) | handover version | tiles sent | points encoded | Model fits | boxes at the end |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for lo, hi in spans:
        inside = [v for v in versions if lo <= v["minute"] <= hi]
        if not inside:
            continue

        def med(f, inside=inside) -> float:
            return float(np.median([f(v) for v in inside]))

        lines.append(
            f"| {lo}-{hi} | {len(inside)} | {med(lambda v: v['cpu_s']):.3f} | {med(lambda v: v['model_plan_cpu_s']):.3f} | "
            f"{med(lambda v: v['cpu_s'] - v['model_plan_cpu_s']):.3f} | {med(lambda v: v['delta_tiles']):.0f} | "
            f"{med(lambda v: v['points_encoded']):,.0f} | {med(lambda v: v['model_fits']):.0f} | "
            f"{boxes.get(hi, '-')} |"
        )
    return lines


def _scale_block(result: BenchResult | None) -> str:
    if result is None:
        return f"{NOT_RE_MEASURED.replace(' (earlier figures below)', '')}.\n"
    f = result.figures
    lines = [
        f"From {_provenance(result)}; recording `{f['recording']}` ({f['mission_s']:.0f} s), "
        f"overrides {', '.join(f'`{o}`' for o in f['overrides']) or 'none'}.",
        "",
    ]
    facts = f.get("recording_facts") or {}
    sim = facts.get("sim")
    if sim:
        lines += [
            f"Sensors of the recording: camera {sim['camera_width']}x{sim['camera_height']} at "
            f"{sim['camera_rate_hz']:g} Hz, LiDAR {sim['lidar_beams']}x{sim['lidar_columns']} at {sim['lidar_rate_hz']:g} Hz; "
            f"{facts['bytes_on_disk'] / 1e9:.2f} GB on disk; load average at the start "
            f"{f['load_before'][0]:.1f}, at the end {f['load_after'][0]:.1f} (2 cores).",
            "",
        ]
    off = f.get("offline")
    if off:
        lines += [
            "Offline, per minute of mission (CPU time of this process):",
            "",
            "| minute | scans | scan ms median | p95 | checkpoint B/scan | versions | version CPU s | tiles encoded | voxels | boxes |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for m in off["per_minute"]:
            lines.append(
                f"| {m['minute']} | {m['scans']} | {m['scan_ms_median']:.1f} | {m['scan_ms_p95']:.1f} | "
                f"{m['checkpoint_bytes_per_scan']:,.0f} | {m['versions']} | {m['version_cpu_s']:.2f} | "
                f"{m['tiles_encoded']} | {m['voxels']:,} | {m['boxes']} |"
            )
        reloc = off.get("relocalise")
        if reloc:
            lines += [
                "",
                f"Re-localisation on revisits: {reloc['revisit_scans']:,} revisit scans, {reloc['accepted']} registrations "
                f"accepted, {reloc['rejected']} rejected; {reloc['relocalise_total_s']:.1f} s in all (wall), the longest "
                f"{reloc['relocalise_ms_max']:.0f} ms.",
            ]
        lines += _version_split(off.get("versions") or [], off["per_minute"])
        new_probe = any("no_change_tiles_changed" in p for p in off["probes"])
        lines += [
            "",
            "| minute | voxels | tiles | full encode CPU s | no change CPU s | ratio |"
            + (" still scans | tiles they changed | tiles sent |" if new_probe else ""),
            "|---:|---:|---:|---:|---:|---:|" + ("---:|---:|---:|" if new_probe else ""),
        ]
        for p in off["probes"]:
            lines.append(
                f"| {p['minute']} | {p['voxels']:,} | {p['tiles']} | {p['full_encode_cpu_s']:.2f} | "
                f"{p['no_change_cpu_s']:.3f} | {p['no_change_cpu_s'] / p['full_encode_cpu_s']:.4f} |"
                + (
                    f" {p['no_change_scans']} | {p['no_change_tiles_changed']} | {p['no_change_delta_tiles']} |"
                    if new_probe
                    else ""
                )
            )
        lines.append("")
    proc = f.get("processes")
    if proc and proc.get("per_minute"):
        lines += [
            f"Through the processes at rate {proc.get('rate', 0):g}: serve exit {proc['serve_rc']}, "
            f"{proc['wall_s']:.0f} s of wall time for the {f['mission_s']:.0f} s mission.",
            "",
        ]
        perceive, mapper = (proc.get("final") or {}).get("perceive") or {}, (proc.get("final") or {}).get("map") or {}
        if perceive:
            latency = mapper.get("latency") or {}
            lines += [
                f"Perceive sent {perceive.get('segmented', 0) + perceive.get('geometry_only', 0):,} scans "
                f"({perceive.get('segmented', 0):,} segmented keyframes, {perceive.get('geometry_only', 0):,} geometry only) "
                f"and dropped {(perceive.get('dropped') or {}).get('overflow', 0):,} frames for overflow; one segmentation "
                f"{(perceive.get('segment_s') or {}).get('p50_s', float('nan')):.2f} s (p50). The map integrated "
                f"{mapper.get('frames', 0):,}; arrival at perceive to integrated in the map, last 1,000 scans: p50 "
                f"{latency.get('p50_s', float('nan')):.2f} s, p95 {latency.get('p95_s', float('nan')):.2f} s.",
                "",
            ]
        lines += [
            "| wall minute | scans mapped | lag s | map CPU ms per scan | voxels | map RSS MB |",
            "|---:|---:|---:|---:|---:|---:|",
        ]
        for m in proc["per_minute"]:
            lag = "-" if m["lag_s"] is None or m["lag_s"] != m["lag_s"] else f"{m['lag_s']:.1f}"
            cpu = m["map_cpu_ms_per_scan"]
            cpu = "-" if cpu is None or cpu != cpu else f"{cpu:.1f}"
            lines.append(
                f"| {m['minute']} | {m['scans']:,} | {lag} | {cpu} | {m['voxels']:,} | {m['map_rss_mb']:.0f} |"
            )
        lines.append("")
    elif proc:  # saved before the per-minute rows
        final, hand = proc["final"].get("map", {}), proc["final"].get("handover", {})
        peak: dict[str, float] = {}
        for sample in proc["samples"]:
            for name, mb in sample["rss_mb"].items():
                peak[name] = max(peak.get(name, 0.0), mb)
        lines += [
            f"Processes (`explorer serve --rate 0` + `inspector listen`, loopback Zenoh): serve exited "
            f"{proc['serve_rc']} after {proc['wall_s']:.0f} s of wall time for the {f['mission_s']:.0f} s mission; the map "
            f"node mapped {final.get('frames')} scans into {final.get('map_points', 0) / 1e6:.2f} M voxels; the handover "
            f"node made version {hand.get('bundle_version')}, encoding {hand.get('tiles_encoded')} tiles and re-using "
            f"{hand.get('tiles_reused')}; the Inspector fetched {(proc.get('inspector') or {}).get('fetched')} chunks. "
            "Peak RSS MB: " + ", ".join(f"{name} {mb:.0f}" for name, mb in sorted(peak.items())) + ".",
            "",
        ]
    graded = f.get("graded")
    if graded is None:  # an earlier result: its bars with the limits of the time
        graded = {
            k: {
                "value": v,
                "bar": _OLD_LIMITS.get(k),
                "met": v is not None and k in _OLD_LIMITS and v <= _OLD_LIMITS[k],
            }
            for k, v in f.get("bars", {}).items()
        }
    measured = f.get("measured", {})
    earlier = "graded" not in f
    head = (
        "bar (the limits of the time, before bench/bars.py)" if earlier else "bar (bench/bars.py, fixed before the run)"
    )
    lines += [f"| {head} | measured | windows | bar |", "|---|---:|---|---:|"]
    for key, g in graded.items():
        value, bar = g["value"], g["bar"]
        shown = "n/a" if value is None else (f"{value:.0f}" if key.endswith("per_voxel") else f"{value:.4g}")
        w = measured.get(key, {})
        windows = (
            f"minutes {w['first_minutes'][0]}-{w['first_minutes'][1]} vs {w['last_minutes'][0]}-{w['last_minutes'][1]}"
            if "first_minutes" in w
            else ""
        )
        verdict = "" if bar is None else f" ({'met' if g['met'] else '**missed**'})"
        lines.append(
            f"| {(_EARLIER_LABELS if earlier else {}).get(key) or _SCALE_LABELS.get(key, key)} | {shown} | {windows} | "
            f"{'-' if bar is None else f'<= {bar:g}'}{verdict} |"
        )
    return "\n".join(lines) + "\n"


# --- docs/live.md -------------------------------------------------------------------------------

LIVE_RESULT = "live-default-2min-oracle.json"


def live_table(found: Results) -> str:
    result = found.get(LIVE_RESULT)
    if result is None:
        return f"{NOT_RE_MEASURED.replace(' (earlier figures below)', '')}.\n"
    f = result.figures
    runs = f["summaries"]
    lines = [
        f"From {_provenance(result)}; recording `{f['recording']}` ({f['duration_s']:.0f} s, "
        f"{'looped' if f.get('looped') else 'not looped'}), overrides {', '.join(f'`{o}`' for o in f['overrides']) or 'none'}.",
        "",
        "| | " + " | ".join(s["segmenter"] for s in runs) + " |",
        "|---|" + "---:|" * len(runs),
    ]

    def row(label: str, cell: Callable[[dict], str]) -> None:
        lines.append(f"| {label} | " + " | ".join(cell(s) for s in runs) + " |")

    row(
        "scans in the bag / sent / mapped",
        lambda s: f"{s['scans_in_bag']:,} / {s['frames_sent']:,} / {s['scans_mapped']:,}",
    )
    row("dropped for overflow (perceive)", lambda s: f"{s['dropped'].get('overflow', 0):,}")
    row("segmented keyframes / geometry only", lambda s: f"{s['segmented']:,} / {s['geometry_only']:,}")
    row(
        "one segmentation p50 / p95 s",
        lambda s: f"{s['segment_s'].get('p50_s', float('nan')):.2f} / {s['segment_s'].get('p95_s', float('nan')):.2f}",
    )
    labels = {
        "geometry_latency_p95_s": "geometry-only scans: latency p95 s, worst poll",
        "labelled_latency_p95_s": "labelled keyframes: latency p95 s, worst poll",
        "min_keyframes_per_s": "labelled keyframes per s",
        "map_rss_bytes_per_new_voxel": "map RSS growth per new map voxel, B",
        "other_rss_ratio": "other processes' RSS, last / first window, worst",
    }
    for key, label in labels.items():
        bar = next((s["bars"][key]["bar"] for s in runs if key in (s.get("bars") or {})), None)
        if bar is None:
            continue
        row(
            f"{label} (bar {'>=' if key.startswith('min_') else '<='} {bar:g})",
            lambda s, k=key: (
                _graded_cell(s["bars"][k]).split(" (bar")[0] + (" met" if s["bars"][k]["met"] else " **missed**")
            ),
        )
    procs = sorted({p for s in runs for p in s["memory"]})
    for proc in procs:
        row(
            f"RSS {proc} MiB, first -> last window",
            lambda s, p=proc: (
                f"{s['memory'][p]['first_max_mib']:.0f} -> {s['memory'][p]['last_max_mib']:.0f}"
                if p in s["memory"]
                else "-"
            ),
        )
    row("load average, 1 min, mean", lambda s: f"{s['load1_mean']:.1f}")
    return "\n".join(lines) + "\n"


# The 30-minute offline run before the per-version work (kept as the bench wrote it) and after.
VERSION_BEFORE = "issue25-before/scale-30min-light.json"


def version_before_after(found: Results) -> str:
    """The per-version bar before and after the per-version work: docs/results/VERSION_BEFORE
    against the current scale-30min-light.json."""
    runs = []
    before_path = RESULTS_DIR / VERSION_BEFORE
    if before_path.exists():
        runs.append(("before", load_path(before_path), VERSION_BEFORE))
    if "scale-30min-light.json" in found:
        runs.append(("after", found["scale-30min-light.json"], "scale-30min-light.json"))
    if not runs:
        return f"{NOT_RE_MEASURED.replace(' (earlier figures below)', '')}.\n"
    lines = [
        "| run | result | commit | load at start | version CPU s, median, first window | last window | last / first (bar <= 1.3) |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    for label, result, path in runs:
        versions = result.figures["offline"]["versions"]
        r = last_over_first([v["minute"] for v in versions], [v["cpu_s"] for v in versions])
        load = result.machine.get("load_at_start") or result.machine.get("load") or [float("nan")]
        sha = (result.commit.get("sha") or "unknown")[:7] + ("+" if result.commit.get("dirty") else "")
        (a, b), (c, d) = r.first_minutes, r.last_minutes
        lines.append(
            f"| {label} | [{Path(path).name}](results/{path}) | {sha} | {load[0]:.1f} | "
            f"{r.first:.3f} (minutes {a}-{b}, {r.n_first} versions) | {r.last:.3f} (minutes {c}-{d}, {r.n_last}) | "
            f"{r.value:.2f} |"
        )
    return "\n".join(lines) + "\n"


# --- the main job (docs/benchmarks.md) ----------------------------------------------------------

MAIN_JOB_RESULT = "main_job.json"
_MAIN_JOB_RUNS = (("fresh", "empty cache (simulation included)"), ("cached", "cached recording"))


def _mb(n: float) -> str:
    return f"{n / 1e6:,.1f} MB"


def _main_job_headline(r: BenchResult) -> str:
    f = r.figures
    cells = []
    for key, label in _MAIN_JOB_RUNS:
        if key in f:
            run = f[key]
            cells.append(f"{label} {run['wall_s']:.0f} s wall ({run['cpu_percent']:.0f} % CPU)")
    run = f.get("fresh") or f["cached"]
    o = run["evaluation"]["overall"]
    return (
        "; ".join(cells)
        + f"; procedural seed 0, 40 s, {run['segmenter']}: precision {o['precision']:.3f}, recall {o['recall']:.3f} "
        f"(strict {o['strict_recall']:.3f}), median normal error {o['normal_error_deg']['median']:.2f} deg, "
        f"median IoU {o['iou']['median']:.3f}; raw semantic cloud / bundle {run['bytes']['raw_over_bundle']:,.0f}x"
    )


def main_job_table(found: Results) -> str:
    """Two tables from docs/results/main_job.json (bench/main_job.py): the steps of each run
    (`explorer demo`'s own per-step seconds, the bench's wall, CPU and RSS), then what each run's
    summary.json says of the fidelity and the bytes."""
    result = found.get(MAIN_JOB_RESULT)
    if result is None:
        return f"{NOT_RE_MEASURED.replace(' (earlier figures below)', '')}.\n"
    f = result.figures
    runs = [(key, label, f[key]) for key, label in _MAIN_JOB_RUNS if key in f]
    load_end = (result.machine.get("load") or [float("nan")])[0]
    lines = [
        f"From {_provenance(result)} (at the end {load_end:.1f}); command {f['command']}; {f['mine']}.",
        "",
        "| step | " + " | ".join(label for _, label, _ in runs) + " |",
        "|---|" + "---:|" * len(runs),
    ]

    def row(label: str, cell: Callable[[dict], str]) -> None:
        lines.append(f"| {label} | " + " | ".join(cell(run) for _, _, run in runs) + " |")

    def simulate(run: dict) -> str:
        s = run["seconds"]
        return (
            f"{s['step simulate']:.1f} s"
            if "step simulate" in s
            else f"{s['step simulate (cached)']:.1f} s (cache hit)"
        )

    row("simulate the mine", simulate)
    row(
        "mission: serve (handover, map, perceive) + inspector listen, replay at `--rate 0`",
        lambda run: f"{run['seconds']['step mission']:.1f} s (replay over after {run['seconds']['replay']:.1f} s)",
    )
    row(
        "bundle versions; the Inspector's last completed one",
        lambda run: f"{run['bundle_version']}; {run['link']['inspector']['completed_version']}",
    )
    row("evaluate + PNG plots", lambda run: f"{run['seconds']['step evaluate + plots']:.1f} s")
    row(
        "Rerun file (keyframes re-segmented, map points)",
        lambda run: f"{run['seconds']['step rerun']:.1f} s ({run['counts']['map_points']:,} points)",
    )
    row("**total wall time** (the whole command)", lambda run: f"**{run['wall_s']:.1f} s**")
    row(
        "CPU, user + system, all processes (% of one core)",
        lambda run: f"{run['cpu_user_s'] + run['cpu_system_s']:.1f} s ({run['cpu_percent']:.0f} %)",
    )
    row("peak RSS, largest process", lambda run: _mb(run["peak_rss_largest_bytes"]))
    row(
        "peak RSS, all processes summed (sampled every 0.5 s; shared pages counted in each)",
        lambda run: _mb(run["peak_rss_tree_bytes"]),
    )

    lines += ["", "| quantity | " + " | ".join(label for _, label, _ in runs) + " |", "|---|" + "---|" * len(runs)]

    def medians(score: dict) -> str:
        return (
            f"{score['centroid_error_m']['median']:.3f} m / {score['normal_error_deg']['median']:.2f} deg / "
            f"{score['iou']['median']:.3f}"
        )

    def found_cell(run: dict) -> str:
        o = run["evaluation"]["overall"]
        return (
            f"{o['true_positives']} of {o['n_truth']}, {run['counts']['polygons']} polygons, "
            f"{run['counts']['areas']} areas; received = sent: {'yes' if run['received_equals_sent'] else '**no**'}"
        )

    row("deposits found vs ground truth", found_cell)
    row(
        "precision / recall / strict recall (pieces per found deposit)",
        lambda run: "{precision:.3f} / {recall:.3f} / {strict_recall:.3f} ({pieces_per_found_deposit:.2f})".format(
            **run["evaluation"]["overall"]
        ),
    )
    row("median centroid / normal error, median IoU", lambda run: medians(run["evaluation"]["overall"]))
    for mineral in sorted({m for _, _, run in runs for m in run["evaluation"]["per_mineral"]}):
        row(
            f"... {mineral}",
            lambda run, m=mineral: (
                medians(run["evaluation"]["per_mineral"][m]) if m in run["evaluation"]["per_mineral"] else "-"
            ),
        )
    row(
        "median off-plane offset (from the map surface)",
        lambda run: f"{run['evaluation']['overall']['offset_m']['median']:.4f} m",
    )
    row(
        "raw semantic cloud vs bundle (graph + polygons)",
        lambda run: (
            f"{run['bytes']['raw_semantic_cloud']:,} B ({run['counts']['scans_integrated']} scans) vs "
            f"{run['bytes']['bundle_graph_and_polygons']:,} B: {run['bytes']['raw_over_bundle']:,.0f}x"
        ),
    )
    row(
        "map tiles, compressed vs float32",
        lambda run: (
            f"{run['bytes']['map_tiles_compressed']:,} B in {run['counts']['map_tiles']} tiles vs "
            f"{run['bytes']['map_raw_float32']:,} B: {run['bytes']['map_compression']:.1f}x"
        ),
    )
    row("raw semantic cloud vs bundle + map", lambda run: f"{run['bytes']['raw_over_bundle_and_map']:,.0f}x")
    row(
        "perceive -> map on the wire",
        lambda run: (
            f"{_mb(run['link']['nodes']['perceive']['bytes_out'])} in {run['link']['nodes']['perceive']['sent']:,} messages"
        ),
    )
    row(
        "handover -> Inspector",
        lambda run: (
            f"{_mb(run['link']['inspector']['bytes_in'])} in {run['link']['inspector']['received']} messages, "
            f"{run['link']['inspector']['fetched']} chunks fetched"
        ),
    )
    row("Rerun file", lambda run: _mb(run["rerun_file_bytes"]))
    return "\n".join(lines) + "\n"


# --- docs/security.md ---------------------------------------------------------------------------

# The abuse results docs/security.md quotes: on loopback, and each Inspector on its own radio hop.
ABUSE_RESULTS = ("abuse.json", "abuse-radio-4mbit.json")
_ATTACK_LABELS = {
    "oversized": "oversized (every kind over its bound, on its ack key)",
    "ack_flood": "ack flood",
    "query_flood": "chunk query flood",
    "flap": "liveliness flapping",
}


def _after_open(base: list[dict], row: dict) -> float:
    """The honest time ratio with each session's open (a peer's open may wait Zenoh's
    scouting/delay of 0.5 s, attacked or not) left out of both sides."""
    base_s = float(statistics.median([b["honest"]["seconds"] for b in base]))
    attacked = [r * base_s - o for r, o in zip(row["honest_time_ratio_each"], row["honest_open_s_each"], strict=True)]
    undisturbed = [b["honest"]["seconds"] - b["honest"]["open_s"] for b in base]
    return float(statistics.median(attacked)) / float(statistics.median(undisturbed))


def _too_big(row: dict) -> str:
    n = row.get("kinds_too_big_for_link", 0)
    return f" ({n} kinds too big to cross the hop, not sent)" if n else ""


def abuse_table(found: Results) -> str:
    lines = []
    for name in ABUSE_RESULTS:
        result = found.get(name)
        if result is None:
            lines.append(f"{NOT_RE_MEASURED.replace(' (earlier figures below)', '')}: `{name}`.\n")
            continue
        f = result.figures
        radio = f.get("link") == "radio"
        honest_s = sorted(b["honest"]["seconds"] for b in f["baselines"])
        link = (
            f"each Inspector on its own radio hop (netns veth, `tc tbf`), the honest one's at {f['link_mbit']:g} Mbit/s"
            if radio
            else "every role on loopback"
        )
        lines += [
            f"{_provenance(result)}. {link}; a {f['tiles']}-tile signed bundle over mTLS + ACL, attacks of "
            f"{f['seconds']:g} s, every run {f['repeat']} times, interleaved; the undisturbed handover's median "
            f"{statistics.median(honest_s):.2f} s ({honest_s[0]:.2f}-{honest_s[-1]:.2f}), Explorer peak RSS "
            f"{max(b['explorer']['peak_rss_mb'] for b in f['baselines']):.0f} MB.",
            "",
            "| attack | attacker | honest Inspector completes | its time vs undisturbed, median (each run) (bar 1.5) "
            "| after open | Explorer peak RSS (bar 1.3) | Explorer CPU | sent | counted by the Explorer | dropped by its router |",
            "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for mbit, rows in f["attacks"].items():
            if float(mbit) > 0:
                cap = f"{float(mbit):g} Mbit/s hop" if radio else f"{float(mbit):g} Mbit/s"
            else:
                cap = "unshaped veth" if radio else "uncapped"
            for row in rows:
                each = row["honest_time_ratio_each"]
                done = row["honest_completed"] == 1
                reasons = ", ".join(
                    f"`{k}` {_n(v)}" for k, v in sorted(row["errors"].items(), key=lambda kv: -kv[1])[:2]
                )
                lines.append(
                    f"| {_ATTACK_LABELS.get(row['attack'], row['attack'])} | {cap} | "
                    f"{'yes' if done else '**no**'} ({row['runs']} runs) | "
                    f"{row['honest_time_ratio']:.2f} ({min(each):.2f}-{max(each):.2f}) "
                    f"{_verdict(row['honest_time_ratio'], 1.5)} | {_after_open(f['baselines'], row):.2f} | "
                    f"{row['explorer_peak_rss_ratio']:.2f} {_verdict(row['explorer_peak_rss_ratio'], 1.3)} | "
                    f"{row['explorer_cpu_ratio']:.1f}x | {_n(row['sent'])}{_too_big(row)} | {_n(row['counted'])} ({reasons}) | "
                    f"{_n(row['dropped_by_router'])} |"
                )
        lines.append("")
    return "\n".join(lines)


# --- docs/geometry.md ---------------------------------------------------------------------------


def fidelity_sweep_table(found: Results) -> str:
    """The whole sweep (seeds 20-29 of both mines, the four variants) as bench/fidelity.py prints it."""
    from bench.fidelity import markdown

    result = found.get(FIDELITY_SWEEP)
    if result is None:
        return f"{NOT_RE_MEASURED.replace(' (earlier figures below)', '')}: `{FIDELITY_SWEEP}`.\n"
    f = result.figures
    return (
        f"{_provenance(result)}. Cells: polygons / deposits, precision / recall / median normal error "
        "(degrees, against the surface each polygon covers) / median IoU / strict recall.\n\n"
        + markdown(f["rows"], f["summary"], f["variants"])
        + "\n"
    )


RENDERERS: dict[str, Callable[[Results], str]] = {
    "live": live_table,
    "abuse": abuse_table,
    "fidelity_sweep": fidelity_sweep_table,
    "headline": headline_table,
    "main_job": main_job_table,
    "scale_version_before_after": version_before_after,
    **{block: (lambda found, name=name: _scale_block(found.get(name))) for block, name in SCALE_RESULTS},
}


# --- the pages -----------------------------------------------------------------------------------


def load_results(directory: Path | None = None) -> Results:
    folder = Path(directory if directory is not None else RESULTS_DIR)
    out: Results = {}
    for path in sorted(folder.glob("*.json")):
        out[path.name] = load_path(path)
    return out


def blocks(text: str) -> list[str]:
    """Names of the generated blocks in a page, in order; TableError on a stray or unknown marker."""
    names = [m.group("name") for m in _BLOCK.finditer(text)]
    markers = re.findall(r"<!-- bench\.tables (?:begin|end) [a-z0-9_-]+ -->", text)
    if len(markers) != 2 * len(names):
        raise TableError("a bench.tables begin marker without its end (or the reverse)")
    unknown = [n for n in names if n not in RENDERERS]
    if unknown:
        raise TableError(f"unknown generated blocks {unknown}; known: {sorted(RENDERERS)}")
    return names


def render_page(text: str, found: Results) -> str:
    blocks(text)
    return _BLOCK.sub(lambda m: m.group("begin") + RENDERERS[m.group("name")](found) + m.group("end"), text)


def quoted_sources() -> set[str]:
    """The result files the tables read."""
    return (
        {row.source for row in ROWS if row.source}
        | {name for _, name in SCALE_RESULTS}
        | {LIVE_RESULT}
        | set(ABUSE_RESULTS)
        | {FIDELITY_SWEEP}
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a page's generated blocks are stale")
    ap.add_argument("--results", type=Path, default=RESULTS_DIR)
    args = ap.parse_args(argv)
    try:
        found = load_results(args.results)
        stale = []
        for page in PAGES:
            text = page.read_text()
            new = render_page(text, found)
            if new != text:
                stale.append(page)
                if not args.check:
                    page.write_text(new)
    except (ResultError, TableError, KeyError) as error:
        print(f"bench.tables: {error}", file=sys.stderr)
        return 2
    for page in stale:
        print(f"{page.relative_to(ROOT)}: {'stale' if args.check else 'regenerated'}")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
