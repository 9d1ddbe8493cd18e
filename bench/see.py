"""See benchmark: reference single-graph usage vs the three-graph backend, fp32 vs int8, in one run.

Reference usage = the single CLIPSeg graph with the image repeated once per prompt (what
`CLIPSegProcessor(text=prompts, images=[image] * P)` + one forward does). Three-graph = one image
encoding + one decode batched over P, prompt embeddings cached (prompts are fixed per mission).

    python bench/see.py --model /tmp/clipseg-random            # exports the full-size random model if absent
    python bench/see.py --model DIR --sizes 640x480 --prompts 1,4 --repeats 2

Latency = median of `--repeats` timed calls of `segment()` (preprocessing, inference, resize to the
image size and sigmoid all included) after one warm-up call. Peak memory = the process RSS sampled
every 2 ms during those calls, minus the RSS before them (working memory, sessions excluded), and
the RSS with all sessions loaded.
"""

from __future__ import annotations

import argparse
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


def timed(fn, repeats: int) -> tuple[float, float]:
    """(median seconds, peak extra RSS MiB) over `repeats` calls after one warm-up."""
    fn()
    times = []
    with PeakRss() as mem:
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return statistics.median(times), (mem.peak - mem.base) / 2**20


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

    rss0 = psutil.Process().memory_info().rss
    results: dict[tuple[str, str, tuple[int, int], int], tuple[float, float]] = {}
    for precision, folder in (("fp32", fp32_dir), ("int8", int8_dir)):
        three = ClipSegOnnx(
            folder, intra_op_threads=args.threads, providers=["CPUExecutionProvider"]
        )
        single = ClipSegOnnxSingle(
            folder, intra_op_threads=args.threads, providers=["CPUExecutionProvider"]
        )
        loaded = (psutil.Process().memory_info().rss - rss0) / 2**20
        print(
            f"\n[{precision}] {folder}: sessions loaded, +{loaded:.0f} MiB RSS; threads={args.threads}",
            flush=True,
        )
        three.embed_prompts(PROMPTS)  # the mission's prompts are embedded once, at start-up
        for w, h in sizes:
            img = image(w, h)
            for p in counts:
                prompts = PROMPTS[:p]
                t3, m3 = timed(lambda s=three, i=img, q=prompts: s.segment(i, q), args.repeats)
                t1, m1 = timed(lambda s=single, i=img, q=prompts: s.segment(i, q), args.repeats)
                results[(precision, "three", (w, h), p)] = (t3, m3)
                results[(precision, "single", (w, h), p)] = (t1, m1)
                bar = "" if p < 2 else (" ok" if t1 / t3 >= 0.7 * p else " BELOW BAR")
                print(
                    f"  {w}x{h} P={p}: reference {t1 * 1e3:7.0f} ms (+{m1:5.0f} MiB)  three-graph {t3 * 1e3:6.0f} ms "
                    f"(+{m3:4.0f} MiB)  speed-up {t1 / t3:5.2f}x  (bar {0.7 * p:.1f}x){bar}",
                    flush=True,
                )
        del three, single

    print("\nint8 vs fp32 (fp32 latency / int8 latency; bar 1.8x)")
    for backend in ("three", "single"):
        for w, h in sizes:
            row = []
            for p in counts:
                r = (
                    results[("fp32", backend, (w, h), p)][0]
                    / results[("int8", backend, (w, h), p)][0]
                )
                row.append(f"P={p}: {r:4.2f}x")
            print(f"  {backend:6s} {w}x{h}  " + "  ".join(row))


if __name__ == "__main__":
    main()
