"""Per-scan cost of the two ways a scan enters the map (issue 24, part 3), side by side, and
whether it stays flat as the mission goes on.

With the camera slower than the LiDAR (the 30-minute mission's 1 Hz camera and 2 Hz LiDAR), a
scan either comes with a paired image (labelled: See + Locate + Track, `Perception.perceive` +
`Mapping.integrate`) or without one (geometry only: `Perception.geometry_only` +
`Mapping.integrate`, the map's voxels, no labels). This bench simulates such a recording (or
reads one), runs every scan through the offline pipeline's stages as `explorer run` does, and
prints per kind: scans, median and p95 CPU per scan (ms), and the ratio of the median in the
last quarter of the mission over the first (flat: <= 1.3, the scale bar of docs/scale.md).

    PYTHONPATH=. python bench/scan_cost.py                      # 150 s, procedural seed 20
    PYTHONPATH=. python bench/scan_cost.py --recording runs/mine1200 --set locate.sync_slop_s=0.25 --variant mine1200

The result is saved through bench/results.py (docs/results/scan_cost.json).

Figures: docs/benchmarks.md. The 30-minute mission of bench/scale.py is the long check; this one
is minutes (a 4.6 GB-per-5-minutes recording does not fit every machine).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench import results  # noqa: E402

FLAT_BAR = 1.3


def simulate_recording(out: Path, seed: int, duration_s: float) -> Path:
    """Camera 1 Hz, LiDAR 2 Hz at the default sensors (64 x 1024 LiDAR, 640 x 480 camera)."""
    from explorer.sim.config import SimConfig
    from explorer.sim.run import simulate

    cfg = SimConfig(seed=seed, duration_s=duration_s, camera_rate_hz=1.0, lidar_rate_hz=2.0, total_length_m=250.0)
    simulate(cfg, out, progress=False)
    return out


def measure(recording: Path, overrides: list[str] | None = None) -> dict:
    from explorer.config import load_config
    from explorer.datasets.rosbag import open_recording
    from explorer.inputs import make_segmenter, resolve_input
    from explorer.pipeline import Mapping, Perception

    config = load_config(None, overrides or [])
    bag, truth = resolve_input(recording)
    perception = Perception(config, make_segmenter(config, truth))
    mapping = Mapping(config, config.nodes.map_voxel_m)
    rows: dict[str, list[tuple[float, float]]] = {"labelled": [], "geometry": []}  # (mission s, CPU s)
    t0 = None
    image_index = -1
    with open_recording(bag, config) as dataset:
        for index, frame in enumerate(dataset.frames(unpaired=True)):
            t0 = t0 if t0 is not None else frame.cloud.stamp_ns
            cpu = time.process_time()
            if frame.image is None:
                mapping.integrate(perception.geometry_only(frame, index))
                kind = "geometry"
            else:
                image_index += 1
                scan = perception.perceive(frame, image_index)
                scan.index = index
                mapping.integrate(scan)
                kind = "labelled"
            rows[kind].append(((frame.cloud.stamp_ns - t0) * 1e-9, time.process_time() - cpu))
    mission_s = max(t for r in rows.values() for t, _ in r)
    result = {
        "recording": str(recording),
        "overrides": list(overrides or []),
        "mission_s": mission_s,
        "map_points": len(mapping.world_map),
    }
    for kind, samples in rows.items():
        t = np.array([s[0] for s in samples])
        cpu = np.array([s[1] for s in samples]) * 1e3
        first, last = cpu[t < mission_s / 4], cpu[t >= 3 * mission_s / 4]
        result[kind] = {
            "scans": len(cpu),
            "median_ms": float(np.median(cpu)),
            "p95_ms": float(np.percentile(cpu, 95)),
            "first_quarter_median_ms": float(np.median(first)),
            "last_quarter_median_ms": float(np.median(last)),
            "last_over_first": float(np.median(last) / np.median(first)),
        }
    result["labelled_over_geometry"] = result["labelled"]["median_ms"] / result["geometry"]["median_ms"]
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recording", type=Path, help="simulator output folder (default: simulate one)")
    ap.add_argument("--seed", type=int, default=20)
    ap.add_argument("--duration", type=float, default=150.0, help="simulated seconds (without --recording)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override section.field=value")
    ap.add_argument("--variant", help="name of the saved result's variant (scan_cost-<variant>.json)")
    results.add_arguments(ap)
    args = ap.parse_args()
    run = results.start("scan_cost", variant=args.variant)
    with tempfile.TemporaryDirectory(prefix="scan_cost_") as tmp:
        recording = args.recording or simulate_recording(Path(tmp) / "mine", args.seed, args.duration)
        result = measure(recording, args.overrides)
    print(f"{result['mission_s']:.0f} s mission, {result['map_points']:,} map voxels; CPU per scan:")
    for kind in ("geometry", "labelled"):
        r = result[kind]
        flat = "flat" if r["last_over_first"] <= FLAT_BAR else "NOT flat"
        print(
            f"  {kind:<9} {r['scans']:4d} scans  median {r['median_ms']:7.1f} ms  p95 {r['p95_ms']:7.1f} ms  "
            f"last/first quarter {r['last_over_first']:.2f} ({flat}, bar {FLAT_BAR})"
        )
    print(f"  labelled / geometry-only: {result['labelled_over_geometry']:.1f}x")
    print(f"saved {run.save(result, directory=args.results)}")


if __name__ == "__main__":
    main()
