"""Saved bench results: one JSON file per bench run that the docs quote, under
docs/results/<bench>[-<variant>].json, written only by the bench itself (never by hand), so that
every figure in docs/benchmarks.md and docs/scale.md can be traced to the run that produced it and
regenerated from it (`python -m bench.tables`).

A result file holds:

    format      "persephone-bench-result/1"
    bench       the bench's name, e.g. "scale" (lowercase letters, digits, "_")
    variant     null or a short name of the configuration, e.g. "short" (same alphabet plus "-")
    commit      {"sha": 40 hex digits or null, "dirty": true when tracked files differed from it}, taken
                when the run started (the code that ran); "at_save" too when HEAD had moved by the end
    command     the argv the bench ran with (argv[0] relative to the repository when inside it)
    started_utc, finished_utc   ISO 8601, seconds
    machine     CPU model, logical and usable cores, memory, load averages at start and at the end,
                Python and platform, plus whatever the bench adds (e.g. onnxruntime's providers)
    figures     the bench's own figures: any JSON (numpy scalars and arrays are converted; NaN and
                infinities are written as null)

Use from a bench:

    from bench import results
    run = results.start("scale", variant="short")   # when the bench starts: start time, load
    ...
    path = run.save({"per_scan_ms": {...}, ...}, directory=args.results)

and `results.load("scale", "short")` or `results.load_path(path)` to read one back.
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "docs" / "results"
FORMAT = "persephone-bench-result/1"

_BENCH_NAME = re.compile(r"^[a-z0-9_]+$")
_VARIANT_NAME = re.compile(r"^[a-z0-9_][a-z0-9_-]*$")
_REQUIRED = ("format", "bench", "variant", "commit", "command", "started_utc", "finished_utc", "machine", "figures")


class ResultError(ValueError):
    """A result that cannot be saved (bad name, figures that are not JSON) or a file that is not a
    bench result of this format."""


def result_name(bench: str, variant: str | None = None) -> str:
    """`<bench>[-<variant>].json`, after checking both names' alphabets."""
    if not _BENCH_NAME.match(bench or ""):
        raise ResultError(f"bench name {bench!r}: lowercase letters, digits and '_' only")
    if variant is not None and not _VARIANT_NAME.match(variant):
        raise ResultError(f"variant {variant!r}: lowercase letters, digits, '_' and '-' only")
    return f"{bench}-{variant}.json" if variant else f"{bench}.json"


def result_path(bench: str, variant: str | None = None, directory: Path | None = None) -> Path:
    return Path(directory if directory is not None else RESULTS_DIR) / result_name(bench, variant)


def git_commit(root: Path = ROOT) -> dict[str, Any]:
    """The checkout's HEAD and whether tracked files differ from it; sha None outside a git checkout."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True, timeout=30
        ).stdout.strip()
        changed = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"sha": None, "dirty": None}
    return {"sha": sha, "dirty": bool(changed)}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_bytes() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _load() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def machine_facts() -> dict[str, Any]:
    """What the figures depend on: CPU, cores (all, and usable by this process), memory, Python,
    platform and the load averages (1, 5, 15 min) now."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "memory_bytes": _memory_bytes(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load": _load(),
    }


def _command(argv: list[str]) -> list[str]:
    if not argv:
        return []
    first = Path(argv[0])
    try:
        first = first.resolve().relative_to(ROOT)
    except (ValueError, OSError):
        pass
    return [str(first), *argv[1:]]


def _jsonable(value: Any, where: str = "figures") -> Any:
    """Plain JSON from the bench's figures: numpy scalars/arrays, tuples, Paths converted; NaN and
    infinities become null (JSON has none; a long run must not be lost at its end for a ratio
    that had no denominator)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        out = {}
        for key, item in value.items():
            if not isinstance(key, (str, int)):
                raise ResultError(f"{where}: key {key!r} is not a string")
            out[str(key)] = _jsonable(item, f"{where}.{key}")
        return out
    if isinstance(value, (list, tuple)):
        return [_jsonable(item, f"{where}[{i}]") for i, item in enumerate(value)]
    tolist = getattr(value, "tolist", None)  # numpy scalars and arrays
    if callable(tolist):
        return _jsonable(tolist(), where)
    raise ResultError(f"{where}: {type(value).__name__} is not JSON")


def _utc(seconds: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(seconds))


@dataclass(frozen=True)
class BenchResult:
    """One saved result, as read back (`figures` and `machine` are plain JSON)."""

    bench: str
    variant: str | None
    commit: dict[str, Any]
    command: list[str]
    started_utc: str
    finished_utc: str
    machine: dict[str, Any]
    figures: Any
    path: Path | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "bench": self.bench,
            "variant": self.variant,
            "commit": self.commit,
            "command": self.command,
            "started_utc": self.started_utc,
            "finished_utc": self.finished_utc,
            "machine": self.machine,
            "figures": self.figures,
        }


@dataclass
class BenchRun:
    """A bench run in progress: made when the bench starts (start time and load then), saved once
    at the end with the figures."""

    bench: str
    variant: str | None = None
    argv: list[str] = field(default_factory=lambda: list(sys.argv))
    started: float = field(default_factory=time.time)
    load_at_start: list[float] | None = field(default_factory=_load)
    commit: dict[str, Any] = field(default_factory=git_commit)

    def __post_init__(self) -> None:
        result_name(self.bench, self.variant)  # fail at the start, not after an hour's run

    def save(self, figures: Any, *, directory: Path | None = None, machine_extra: dict | None = None) -> Path:
        """Write `<directory or docs/results>/<bench>[-<variant>].json` and return its path. The
        file is written whole and renamed into place, so a reader never sees half of it."""
        machine = {**machine_facts(), "load_at_start": self.load_at_start, **_jsonable(machine_extra or {}, "machine")}
        commit = dict(self.commit)
        now = git_commit()
        if now["sha"] != commit["sha"]:
            commit["at_save"] = now
        result = BenchResult(
            bench=self.bench,
            variant=self.variant,
            commit=commit,
            command=_command(self.argv),
            started_utc=_utc(self.started),
            finished_utc=_utc(time.time()),
            machine=machine,
            figures=_jsonable(figures),
        )
        path = result_path(self.bench, self.variant, directory)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.name + ".partial")
        partial.write_text(json.dumps(result.as_dict(), indent=1, allow_nan=False) + "\n")
        os.replace(partial, path)
        return path


def start(bench: str, variant: str | None = None, argv: list[str] | None = None) -> BenchRun:
    """Begin a bench run (see the module docstring)."""
    return BenchRun(bench, variant, list(sys.argv if argv is None else argv))


def save(
    bench: str,
    figures: Any,
    *,
    variant: str | None = None,
    directory: Path | None = None,
    argv: list[str] | None = None,
    machine_extra: dict | None = None,
) -> Path:
    """Save in one call when the start time does not matter (started = finished)."""
    return start(bench, variant, argv).save(figures, directory=directory, machine_extra=machine_extra)


def load_path(path: Path) -> BenchResult:
    """Read one result file; ResultError naming the file when it is not one of this format."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ResultError(f"{path}: {error}") from error
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ResultError(f"{path}: not a bench result (format {FORMAT!r} expected)")
    missing = [key for key in _REQUIRED if key not in data]
    if missing:
        raise ResultError(f"{path}: missing {', '.join(missing)}")
    if path.name != result_name(data["bench"], data["variant"]):
        raise ResultError(f"{path}: holds {result_name(data['bench'], data['variant'])}, file name differs")
    return BenchResult(**{key: data[key] for key in _REQUIRED if key != "format"}, path=path)


def load(bench: str, variant: str | None = None, directory: Path | None = None) -> BenchResult:
    return load_path(result_path(bench, variant, directory))


def load_all(directory: Path | None = None) -> list[BenchResult]:
    """Every result under the folder, sorted by file name."""
    folder = Path(directory if directory is not None else RESULTS_DIR)
    return [load_path(p) for p in sorted(folder.glob("*.json"))]


def add_arguments(parser) -> None:
    """`--results DIR` (default docs/results) for a bench's argparse parser."""
    parser.add_argument(
        "--results",
        type=Path,
        default=RESULTS_DIR,
        help="folder for the saved result <bench>[-<variant>].json (default docs/results, the runs the docs quote)",
    )
