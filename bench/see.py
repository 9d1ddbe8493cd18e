"""See benchmark: reference single-graph usage vs the three-graph backend, fp32 vs int8, in one run.

Reference usage = the single CLIPSeg graph with the image repeated once per prompt (what
`CLIPSegProcessor(text=prompts, images=[image] * P)` + one forward does). Three-graph = one image
encoding + one decode batched over P, prompt embeddings cached (prompts are fixed per mission).

    python bench/see.py --model /tmp/clipseg-random            # exports the full-size random model if absent
    python bench/see.py --model DIR --sizes 640x480 --prompts 1,4 --repeats 2
    python bench/see.py --model DIR --graph model.onnx          # the community single graph in DIR

Latency of one `segment()` call (preprocessing, inference, resize to the image size and sigmoid all
included) after one warm-up; both backends in one process with their calls interleaved, and the
ratios taken on the minimum of `--repeats` (the least-disturbed run on a shared machine; medians
printed beside), and on the process CPU time of the calls (all threads, spinning off), which other
processes' load does not inflate. Memory: each backend alone in a fresh process at the largest case: RSS once
loaded, peak RSS (VmHWM: sessions + working memory), and the growth during one call.
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script: bench.results

from bench import results  # noqa: E402
from explorer.config import SeeConfig  # noqa: E402
from explorer.see.bundle import SINGLE, read_bundle  # noqa: E402
from explorer.see.clipseg import ClipSegOnnx, ClipSegOnnxSingle  # noqa: E402

PROMPTS = [
    "white mineral",
    "iron vein",
    "magnesite",
    "iron ore",
    "quartz vein",
    "wet rock",
    "timber",
    "cable",
]


class PeakRss:
    """Samples this process's RSS in a thread; `peak` is the highest seen since `__enter__`."""

    def __init__(self, period_s: float = 0.002):
        self.proc = psutil.Process()
        self.period_s = period_s

    def __enter__(self):
        self.base = self.peak = self.proc.memory_info().rss
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.proc.memory_info().rss)
            time.sleep(self.period_s)

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.proc.memory_info().rss)


def image(width: int, height: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:height, 0:width]
    img = np.stack([xx * 200 / width, yy * 180 / height, (xx + yy) * 120 / (width + height)], axis=-1)
    return np.clip(img + rng.normal(0, 25, img.shape), 0, 255).astype(np.uint8)


def ensure_bundles(model: Path, int8_model: Path | None, graph: str = SINGLE) -> tuple[Path, Path]:
    if not (model / "model.json").is_file():
        from explorer_tools.clipseg_export import export

        print(
            f"exporting the full-size random-init CLIPSeg (+ single graph) to {model} ...",
            flush=True,
        )
        export(model, random_init=True, single=True)
    info = read_bundle(model, (graph,))
    if info.precision != "fp32":
        raise SystemExit(f"{model} is {info.precision}; give the fp32 bundle")
    int8_model = int8_model or model.with_name(model.name + "-int8")
    if not (int8_model / "model.json").is_file():
        from explorer_tools.clipseg_export import quantize_bundle

        print(f"quantising to {int8_model} ...", flush=True)
        quantize_bundle(model, int8_model)
    return model, int8_model


def vm_hwm_mib() -> float:
    """This process's peak resident set (VmHWM), MiB; reset by exec, unlike ru_maxrss."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def make(folder: str, backend: str, threads: int, graph: str = SINGLE):
    # no spinning: idle worker threads would burn the shared cores and inflate the CPU times
    cfg = SeeConfig(intra_op_threads=threads, providers=["CPUExecutionProvider"], allow_spinning=False)
    if backend == "single":
        return ClipSegOnnxSingle(Path(folder), cfg, graph=graph)
    seg = ClipSegOnnx(Path(folder), cfg)
    seg.embed_prompts(PROMPTS)  # the mission's prompts are embedded once, at start-up
    return seg


def time_both(folder: str, sizes, counts, repeats: int, threads: int, graph: str = SINGLE) -> dict:
    """Both backends in one process, calls interleaved (ref, three, ref, three, ...) so that load
    from other processes on a shared machine hits both alike. -> {(backend, w, h, P): [seconds]}."""
    segs = {b: make(folder, b, threads, graph) for b in ("single", "three")}
    times: dict = {}
    for w, h in sizes:
        img = image(w, h)
        for p in counts:
            for seg in segs.values():
                seg.segment(img, PROMPTS[:p])  # warm-up: arena growth, lazy weight pages
            for _ in range(repeats):
                for b, seg in segs.items():
                    c0, t0 = time.process_time(), time.perf_counter()
                    seg.segment(img, PROMPTS[:p])
                    times.setdefault((b, w, h, p), []).append(time.perf_counter() - t0)
                    times.setdefault(("cpu", b, w, h, p), []).append(time.process_time() - c0)
    return times


def memory_of(folder: str, backend: str, size, p: int, threads: int, graph: str = SINGLE) -> dict:
    """A fresh process with one backend: RSS after loading, peak RSS over one warm call and one call
    at the largest case (sessions + working memory), and the growth sampled during the second."""
    seg = make(folder, backend, threads, graph)
    img = image(*size)
    seg.segment(img, PROMPTS[:1])
    loaded = psutil.Process().memory_info().rss / 2**20
    seg.segment(img, PROMPTS[:p])
    with PeakRss() as mem:
        seg.segment(img, PROMPTS[:p])
    return {"loaded": loaded, "peak": vm_hwm_mib(), "call": (mem.peak - mem.base) / 2**20}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--model",
        type=Path,
        default=Path("/tmp/clipseg-random"),
        help="fp32 bundle with the single graph",
    )
    ap.add_argument(
        "--int8-model",
        type=Path,
        default=None,
        help="int8 bundle (default: MODEL-int8, quantised if absent)",
    )
    ap.add_argument(
        "--graph",
        default=SINGLE,
        help="file name of the single graph in the bundle (the community export: model.onnx)",
    )
    ap.add_argument("--sizes", default="640x480,1280x720")
    ap.add_argument("--prompts", default="1,2,4,8")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    results.add_arguments(ap)
    args = ap.parse_args()
    run = results.start("see")
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    counts = [int(p) for p in args.prompts.split(",")]
    if max(counts) > len(PROMPTS):
        raise SystemExit(f"at most {len(PROMPTS)} prompts")
    fp32_dir, int8_dir = ensure_bundles(args.model, args.int8_model, args.graph)
    print(
        f"CPU: {psutil.cpu_count()} logical cores, onnxruntime intra-op threads = {args.threads}, repeats = {args.repeats}"
    )
    print(
        "latency of one segment() call: preprocess + inference + resize + sigmoid",
        flush=True,
    )

    ctx = multiprocessing.get_context("spawn")
    times, mem = {}, {}
    big = max(sizes, key=lambda wh: wh[0] * wh[1])
    for precision, folder in (("fp32", fp32_dir), ("int8", int8_dir)):
        with ctx.Pool(1) as pool:
            times[precision] = pool.apply(
                time_both, (str(folder), sizes, counts, args.repeats, args.threads, args.graph)
            )
        for backend in ("single", "three"):
            with ctx.Pool(1) as pool:
                mem[(precision, backend)] = pool.apply(
                    memory_of, (str(folder), backend, big, max(counts), args.threads, args.graph)
                )
        t = times[precision]
        print(
            f"\n[{precision}] reference (single graph, image repeated P times) vs three-graph; ms = min (median) of {args.repeats}"
        )
        for w, h in sizes:
            for p in counts:
                r, n = t[("single", w, h, p)], t[("three", w, h, p)]
                cr, cn = min(t[("cpu", "single", w, h, p)]), min(t[("cpu", "three", w, h, p)])
                ratio = min(r) / min(n)
                bar = "   -" if p < 2 else ("  ok" if ratio >= 0.7 * p else "  BELOW BAR")
                print(
                    f"  {w:4d}x{h:<4d} P={p}: reference {min(r) * 1e3:6.0f} ({statistics.median(r) * 1e3:6.0f}) ms"
                    f"  three-graph {min(n) * 1e3:5.0f} ({statistics.median(n) * 1e3:5.0f}) ms"
                    f"  speed-up {ratio:5.2f}x (median {statistics.median(r) / statistics.median(n):5.2f}x,"
                    f" CPU time {cr:5.1f}/{cn:4.1f} s = {cr / cn:5.2f}x)  bar {0.7 * p:3.1f}x{bar}",
                    flush=True,
                )
        for backend in ("single", "three"):
            m = mem[(precision, backend)]
            print(
                f"  memory {backend:6s} at {big[0]}x{big[1]} P={max(counts)}: RSS loaded {m['loaded']:5.0f} MiB, "
                f"peak {m['peak']:5.0f} MiB, +{m['call']:4.0f} MiB during one call",
                flush=True,
            )

    print("\nint8 speed-up over fp32 (fp32 latency / int8 latency; bar 1.8x)")
    for backend in ("three", "single"):
        for w, h in sizes:
            cells = []
            for p in counts:
                r = min(times["fp32"][(backend, w, h, p)]) / min(times["int8"][(backend, w, h, p)])
                c = min(times["fp32"][("cpu", backend, w, h, p)]) / min(times["int8"][("cpu", backend, w, h, p)])
                cells.append(f"P={p} {r:4.2f}x (CPU {c:4.2f}x)")
            print(f"  {backend:6s} {w:4d}x{h:<4d} " + "  ".join(cells))
    figures = {
        "threads": args.threads,
        "repeats": args.repeats,
        "latency": [  # seconds of every repeat: wall (latency_s) and process CPU (cpu_s)
            {
                "precision": precision,
                "backend": backend,
                "width": w,
                "height": h,
                "prompts": p,
                "latency_s": times[precision][(backend, w, h, p)],
                "cpu_s": times[precision][("cpu", backend, w, h, p)],
            }
            for precision in times
            for backend in ("single", "three")
            for w, h in sizes
            for p in counts
        ],
        "memory_mib": [{"precision": pr, "backend": b, **m} for (pr, b), m in mem.items()],
    }
    print(f"saved {run.save(figures, directory=args.results)}")


if __name__ == "__main__":
    main()
