"""See benchmark: reference single-graph usage vs the three-graph backend, fp32 vs int8, in one run.

Reference usage = the single CLIPSeg graph with the image repeated once per prompt (what
`CLIPSegProcessor(text=prompts, images=[image] * P)` + one forward does). Three-graph = one image
encoding + one decode batched over P, prompt embeddings cached (prompts are fixed per mission).

    python bench/see.py --model /tmp/clipseg-random            # exports the full-size random model if absent
    python bench/see.py --model DIR --sizes 640x480 --prompts 1,4 --repeats 2

Latency = median of `--repeats` timed calls of `segment()` (preprocessing, inference, resize to the
image size and sigmoid all included) after one warm-up call. Each backend runs in its own process;
memory = that process's peak RSS (ru_maxrss: sessions + working memory), and per row the RSS
growth sampled every 2 ms during the timed calls.
"""

from __future__ import annotations

import argparse
import multiprocessing
import resource
import statistics
import threading
import time
from pathlib import Path

import numpy as np
import psutil

from explorer.see.bundle import SINGLE, read_bundle
from explorer.see.clipseg import ClipSegOnnx, ClipSegOnnxSingle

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
    img = np.stack(
        [xx * 200 / width, yy * 180 / height, (xx + yy) * 120 / (width + height)], axis=-1
    )
    return np.clip(img + rng.normal(0, 25, img.shape), 0, 255).astype(np.uint8)


def ensure_bundles(model: Path, int8_model: Path | None) -> tuple[Path, Path]:
    if not (model / "model.json").is_file():
        from explorer.see.export import export

        print(
            f"exporting the full-size random-init CLIPSeg (+ single graph) to {model} ...",
            flush=True,
        )
        export(model, random_init=True, single=True)
    info = read_bundle(model, (SINGLE,))
    if info.precision != "fp32":
        raise SystemExit(f"{model} is {info.precision}; give the fp32 bundle")
    int8_model = int8_model or model.with_name(model.name + "-int8")
    if not (int8_model / "model.json").is_file():
        from explorer.see.export import quantize_bundle

        print(f"quantising to {int8_model} ...", flush=True)
        quantize_bundle(model, int8_model)
    return model, int8_model


def run_backend(folder: str, backend: str, sizes, counts, repeats: int, threads: int) -> dict:
    """In a fresh process: load one backend, time every (size, P); report its own memory.

    One process per backend so that each peak RSS is that backend's alone (sessions + working
    memory), not whatever an earlier backend left in the allocator.
    """
    cls = ClipSegOnnx if backend == "three" else ClipSegOnnxSingle
    seg = cls(Path(folder), intra_op_threads=threads, providers=["CPUExecutionProvider"])
    if backend == "three":
        seg.embed_prompts(PROMPTS)  # the mission's prompts are embedded once, at start-up
    out = {"times": {}, "extra_mib": {}}
    for w, h in sizes:
        img = image(w, h)
        for p in counts:
            seg.segment(img, PROMPTS[:p])  # warm-up: arena growth, lazy weight pages
            times = []
            with PeakRss() as mem:
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    seg.segment(img, PROMPTS[:p])
                    times.append(time.perf_counter() - t0)
            out["times"][(w, h, p)] = statistics.median(times)
            out["extra_mib"][(w, h, p)] = (mem.peak - mem.base) / 2**20
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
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
    ap.add_argument("--sizes", default="640x480,1280x720")
    ap.add_argument("--prompts", default="1,2,4,8")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    args = ap.parse_args()
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    counts = [int(p) for p in args.prompts.split(",")]
    if max(counts) > len(PROMPTS):
        raise SystemExit(f"at most {len(PROMPTS)} prompts")
    fp32_dir, int8_dir = ensure_bundles(args.model, args.int8_model)
    print(
        f"CPU: {psutil.cpu_count()} logical cores, onnxruntime intra-op threads = {args.threads}, repeats = {args.repeats}"
    )
    print(
        "latency = median per segment() call (preprocess + inference + resize + sigmoid)",
        flush=True,
    )

    ctx = multiprocessing.get_context("spawn")
    res = {}
    for precision, folder in (("fp32", fp32_dir), ("int8", int8_dir)):
        for backend in ("single", "three"):
            with ctx.Pool(1) as pool:
                res[(precision, backend)] = pool.apply(
                    run_backend, (str(folder), backend, sizes, counts, args.repeats, args.threads)
                )
        ref, new = res[(precision, "single")], res[(precision, "three")]
        print(
            f"\n[{precision}] reference (single graph, image x P) vs three-graph; peak RSS {ref['peak_rss_mib']:.0f} vs {new['peak_rss_mib']:.0f} MiB"
        )
        for w, h in sizes:
            for p in counts:
                t1, t3 = ref["times"][(w, h, p)], new["times"][(w, h, p)]
                m1, m3 = ref["extra_mib"][(w, h, p)], new["extra_mib"][(w, h, p)]
                bar = "   -" if p < 2 else ("  ok" if t1 / t3 >= 0.7 * p else "  BELOW BAR")
                print(
                    f"  {w:4d}x{h:<4d} P={p}: reference {t1 * 1e3:6.0f} ms (+{m1:4.0f} MiB)  three-graph {t3 * 1e3:5.0f} ms "
                    f"(+{m3:4.0f} MiB)  speed-up {t1 / t3:5.2f}x  bar {0.7 * p:3.1f}x{bar}",
                    flush=True,
                )

    print("\nint8 speed-up over fp32 (fp32 latency / int8 latency; bar 1.8x)")
    for backend in ("three", "single"):
        for w, h in sizes:
            cells = []
            for p in counts:
                r = (
                    res[("fp32", backend)]["times"][(w, h, p)]
                    / res[("int8", backend)]["times"][(w, h, p)]
                )
                cells.append(f"P={p} {r:4.2f}x")
            print(f"  {backend:6s} {w:4d}x{h:<4d} " + "  ".join(cells))


if __name__ == "__main__":
    main()
