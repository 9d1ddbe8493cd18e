"""Schema codec: bytes and speed of the msgpack wire form (raw little-endian arrays) against the
JSON rendering (arrays as lists) for one 131k-point augmented cloud, side by side.

    python bench/schema_codec.py [--points 131072] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script: bench.results

from bench import results  # noqa: E402
from schema import codec  # noqa: E402
from schema.messages import AugmentedCloud  # noqa: E402


def best_of(repeats: int, fn) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=131072)
    parser.add_argument("--repeats", type=int, default=5)
    results.add_arguments(parser)
    args = parser.parse_args()
    run = results.start("schema_codec")
    rng = np.random.default_rng(0)
    n = args.points
    cloud = AugmentedCloud(
        stamp_ns=time.time_ns(),
        xyz=rng.normal(0, 10, (n, 3)).astype(np.float32),
        confidence=rng.random(n, dtype=np.float32),
        label=rng.integers(0, 3, n, dtype=np.int32),
        instance=rng.integers(0, 9, n, dtype=np.int32),
        rgb=rng.integers(0, 2**24, n, dtype=np.uint32),
        in_image=rng.random(n) < 0.3,
    )
    raw_bytes = sum(getattr(cloud, f).nbytes for f in ("xyz", "confidence", "label", "instance", "rgb", "in_image"))
    blob = codec.encode(cloud, mission_id="bench", sender="bench", seq=0, stamp_ns=0)
    text = cloud.model_dump_json()
    t_enc = best_of(args.repeats, lambda: codec.encode(cloud, mission_id="bench", sender="bench", seq=0, stamp_ns=0))
    t_dec = best_of(args.repeats, lambda: codec.decode(blob))
    t_jenc = best_of(max(1, args.repeats // 2), cloud.model_dump_json)
    t_jdec = best_of(max(1, args.repeats // 2), lambda: AugmentedCloud.model_validate(json.loads(text)))
    print(f"augmented cloud, {n} points, raw arrays {raw_bytes / 1e6:.2f} MB")
    print(f"{'form':<10}{'bytes':>14}{'vs raw':>9}{'encode ms':>12}{'decode ms':>12}")
    print(f"{'msgpack':<10}{len(blob):>14,}{len(blob) / raw_bytes:>9.3f}{t_enc * 1e3:>12.1f}{t_dec * 1e3:>12.1f}")
    print(f"{'json':<10}{len(text):>14,}{len(text) / raw_bytes:>9.3f}{t_jenc * 1e3:>12.1f}{t_jdec * 1e3:>12.1f}")
    print(
        f"ratios json/msgpack: bytes {len(text) / len(blob):.1f}x, encode {t_jenc / t_enc:.1f}x, decode {t_jdec / t_dec:.1f}x"
    )
    figures = {
        "points": n,
        "repeats": args.repeats,
        "raw_bytes": raw_bytes,
        "msgpack": {"bytes": len(blob), "encode_ms": t_enc * 1e3, "decode_ms": t_dec * 1e3},
        "json": {"bytes": len(text), "encode_ms": t_jenc * 1e3, "decode_ms": t_jdec * 1e3},
    }
    print(f"saved {run.save(figures, directory=args.results)}")


if __name__ == "__main__":
    main()
