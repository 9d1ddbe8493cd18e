"""The main job (`make run` = scripts/main-job.sh = `explorer demo`) measured end to end, twice:

1. **fresh**: with an empty `--cache` folder, so the default mine (procedural, seed 0, 40 s) is
   simulated first, then the mission, the scoring, the plots and the Rerun file;
2. **cached**: the same command again on that cache (the recording is a cache hit).

Each run is `python -m explorer demo --quiet --cache CACHE --out OUT` as a child process (its own
`--out` folder), with the default config (oracle segmenter, plain TCP on loopback, replay at
`--rate 0`). Per run it records:

- wall_s: the child's wall time, seconds (time.monotonic around it);
- cpu_user_s, cpu_system_s, cpu_percent: CPU of the child and every process it waited for
  (`explorer serve`, its nodes, `inspector listen`), from os.wait4's rusage; cpu_percent =
  100 * (user + system) / wall, so 200 is both cores of a 2-core machine;
- peak_rss_largest_bytes: the largest resident set of any one of those processes (wait4's
  ru_maxrss, kB -> bytes);
- peak_rss_tree_bytes: the largest sum of the resident sets of the whole process tree, sampled
  with psutil every 0.5 s (a sampled peak: a shorter spike can be missed);
- from the run's summary.json (explorer/mainjob/summary.py, written by the job itself):
  "seconds" (per step: simulate, mission, evaluate + plots, rerun; the mission's replay),
  "evaluation" (lenient and strict scores, overall and per mineral), "counts", "bytes",
  the link counters per node and the Inspector's, bundle_version, received_equals_sent, the
  segmenter; plus rerun_file_bytes (the size of mission.rrd).

The result is saved as docs/results/main_job.json (bench/results.py) and rendered into
docs/benchmarks.md by `python -m bench.tables` (block `main_job`).

    PYTHONPATH=. python bench/main_job.py [--keep DIR] [--only fresh|cached] [--results DIR]

With `--only cached` the cache is `--keep DIR`/cache (so a fresh run must have filled it before);
the outputs go to a temporary folder unless `--keep DIR` is given.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script from anywhere: bench.results

from bench import results  # noqa: E402


def _tree_rss(pid: int) -> int:
    """Sum of the resident sets (bytes) of pid and its descendants now; 0 once it is gone."""
    import psutil

    try:
        parent = psutil.Process(pid)
        procs = [parent, *parent.children(recursive=True)]
    except psutil.Error:
        return 0
    total = 0
    for proc in procs:
        try:
            total += proc.memory_info().rss
        except psutil.Error:
            pass
    return total


def measure(command: list[str], log: Path, env: dict[str, str]) -> dict[str, Any]:
    """Run command to its end (stdout and stderr to log); its wall time, its CPU and that of every
    process it waited for (wait4), the largest single RSS and the sampled peak of the tree's RSS."""
    peak = {"tree": 0}
    done = threading.Event()
    with log.open("wb") as sink:
        t0 = time.monotonic()
        proc = subprocess.Popen(command, cwd=ROOT, env=env, stdout=sink, stderr=subprocess.STDOUT)

        def sample() -> None:
            while not done.wait(0.5):
                peak["tree"] = max(peak["tree"], _tree_rss(proc.pid))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.monotonic() - t0
        done.set()
        sampler.join()
        proc.returncode = os.waitstatus_to_exitcode(status)
    cpu = usage.ru_utime + usage.ru_stime
    return {
        "returncode": proc.returncode,
        "wall_s": wall,
        "cpu_user_s": usage.ru_utime,
        "cpu_system_s": usage.ru_stime,
        "cpu_percent": 100.0 * cpu / wall if wall > 0 else None,
        "peak_rss_largest_bytes": usage.ru_maxrss * 1024,
        "peak_rss_tree_bytes": peak["tree"],
    }


def from_summary(out: Path) -> dict[str, Any]:
    """What the job's own summary.json says (fields as explorer/mainjob/summary.py writes them)."""
    summary = json.loads((out / "summary.json").read_text())
    link = summary["link"]
    inspector = link.get("inspector", {})
    rrd = out / summary.get("outputs", {}).get("rerun", "mission.rrd")
    return {
        "segmenter": summary["segmenter"].split(":")[0],
        "bundle_version": summary["bundle_version"],
        "received_equals_sent": summary["received_equals_sent"],
        "seconds": summary["seconds"],
        "evaluation": summary["evaluation"],
        "counts": summary["counts"],
        "bytes": summary["bytes"],
        "link": {
            "security": link.get("security"),
            "nodes": {
                name: {key: node.get(key) for key in ("received", "sent", "bytes_in", "bytes_out")}
                for name, node in link.get("nodes", {}).items()
            },
            "inspector": {
                key: inspector.get(key)
                for key in ("received", "sent", "bytes_in", "bytes_out", "fetched", "completed_version")
            },
        },
        "rerun_file_bytes": rrd.stat().st_size if rrd.exists() else None,
    }


def run_once(name: str, cache: Path, out: Path, env: dict[str, str]) -> dict[str, Any]:
    command = [sys.executable, "-m", "explorer", "demo", "--quiet", "--cache", str(cache), "--out", str(out)]
    out.mkdir(parents=True, exist_ok=True)
    log = out.parent / f"{name}.log"
    print(f"[main_job] {name}: {' '.join(command[1:])}", flush=True)
    figures = measure(command, log, env)
    if figures["returncode"] != 0:
        tail = log.read_text(errors="replace")[-3000:]
        raise SystemExit(f"[main_job] {name} run failed (exit {figures['returncode']}); end of {log}:\n{tail}")
    figures.update(from_summary(out))
    print(
        f"[main_job] {name}: {figures['wall_s']:.1f} s wall, {figures['cpu_percent']:.0f}% CPU, "
        f"peak RSS {figures['peak_rss_largest_bytes'] / 1e6:.0f} MB (tree {figures['peak_rss_tree_bytes'] / 1e6:.0f} MB)",
        flush=True,
    )
    return figures


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--keep", type=Path, help="keep the cache, the run folders and logs here (default: a temp dir)")
    parser.add_argument("--only", choices=("fresh", "cached"), help="run one of the two (cached needs --keep's cache)")
    results.add_arguments(parser)
    args = parser.parse_args(argv)
    run = results.start("main_job")
    if args.only == "cached" and args.keep is None:
        parser.error("--only cached needs --keep DIR with a filled DIR/cache")
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-main-job-"))
    work.mkdir(parents=True, exist_ok=True)
    cache = work / "cache"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    figures: dict[str, Any] = {
        "command": "explorer demo --quiet --cache CACHE --out OUT (scripts/main-job.sh, make run)",
        "mine": "procedural, seed 0, 40 s (the default)",
    }
    try:
        if args.only in (None, "fresh"):
            if cache.exists():
                shutil.rmtree(cache)  # fresh means an empty cache: the simulation is part of it
            figures["fresh"] = run_once("fresh", cache, work / "fresh", env)
        if args.only in (None, "cached"):
            if not any(cache.glob("*")):
                raise SystemExit(f"[main_job] {cache} holds no recording: run the fresh one first")
            figures["cached"] = run_once("cached", cache, work / "cached", env)
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    path = run.save(figures, directory=args.results)
    print(f"[main_job] saved {path}", flush=True)


if __name__ == "__main__":
    main()
