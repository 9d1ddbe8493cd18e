"""Track per frame and one Model pass on a simulated recording with the oracle segmenter and an
over-labelling one (the oracle with `see.oracle.over_label_fraction`, most of every image
labelled, as random-weight CLIPSeg does), each with the cost bounds off (the old code path) and
on, side by side as ratios (issue 13 part 1; docs/geometry.md, "Bounded cost").

The recording (procedural mine, seed 0, 10 s) is simulated once and cached under runs/ (a few
minutes). CPU time, not wall time: on a shared machine the wall clock swings several-fold.

    PYTHONPATH=. python bench/overlabel.py [--recording DIR] [--recording-frames 100] [--over-label-fraction 0.6]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script: bench.results

from bench import results  # noqa: E402
from explorer.config import MissionConfig, load_config  # noqa: E402
from explorer.track import DepositMap  # noqa: E402

# The cost bounds switched off: the code path before them (docs/geometry.md, "Bounded cost").
UNBOUNDED = ["track.cluster_voxel_m=0", "track.max_instances_per_frame=0", "model.ransac_max_points=0"]


class RebinningMap(DepositMap):
    """The map as it merged before the bounds: every merge re-bins the whole box (a sort of all
    its voxels) instead of merging the new voxels into its sorted set."""

    def _merge_points(self, box, points, weights, confidence):
        from explorer.track.mapper import voxel_keys, voxel_merge

        box.points, box.weights, box.confidence = voxel_merge(
            np.r_[box.points, points],
            np.r_[box.weights, weights],
            np.r_[box.confidence, confidence],
            self.config.voxel_m,
        )
        self._keys[box.box_id] = voxel_keys(box.points, self.config.voxel_m)


DEFAULT_RECORDING = Path("runs/bench_geometry_procedural_s0_10s")


def _recording(path: Path) -> Path:
    if not (path / "bag").is_dir():
        from explorer.sim.config import SimConfig
        from explorer.sim.run import simulate

        print(f"simulating the procedural mine (seed 0, 10 s) into {path} once ...", flush=True)
        simulate(SimConfig(world="procedural", seed=0, duration_s=10.0), path, progress=False)
    return path


def _perceived(recording: Path, config: MissionConfig, max_frames: int) -> list:
    """See + Locate of the recording's frames once (their cost is not measured here)."""
    from explorer.datasets.rosbag import open_recording
    from explorer.inputs import make_segmenter, resolve_input
    from explorer.pipeline import Perception, PipelineError

    bag, truth = resolve_input(recording)
    perception = Perception(config, make_segmenter(config, truth))
    scans = []
    with open_recording(bag, config) as dataset:
        for index, frame in enumerate(dataset.frames()):
            if index >= max_frames:
                break
            try:
                scans.append(perception.perceive(frame, index))
            except PipelineError:
                continue
    return scans


def _map_and_model(scans: list, config: MissionConfig, truth: list, bounded: bool) -> dict[str, float]:
    from explorer.evaluate import Deposit, evaluate
    from explorer.pipeline import Mapping

    mapping = Mapping(config, config.nodes.map_voxel_m)
    if not bounded:
        mapping.deposit_map = RebinningMap(config.track)
    # CPU seconds (this process, all threads): wall time on a machine shared by many jobs swings
    # several-fold between frames; CPU time is the cost itself.
    track = []
    for perceived in scans:
        t0 = time.process_time()
        mapping.integrate(perceived)
        track.append(time.process_time() - t0)
    t0 = time.process_time()
    polygons = mapping.polygons()
    model = time.process_time() - t0
    track = np.asarray(track)
    metrics = evaluate([Deposit.from_polygon(p, mapping.mineral_of(p.label)) for p in polygons], truth, 1.0)["overall"]
    stats = mapping.deposit_map.cluster_stats
    return {
        "track_median": float(np.median(track)),
        "track_p95": float(np.percentile(track, 95)),
        "model": model,
        "boxes": len(mapping.deposit_map),
        "box_points": max((b.n_points for b in mapping.deposit_map.iter_boxes()), default=0),
        "polygons": len(polygons),
        "recall": metrics["recall"],
        "precision": metrics["precision"],
        "instances": stats.instances / len(scans),
        "capped": stats.instances_capped / len(scans),
        "dbscan_points": stats.dbscan_points / len(scans),
        "downsampled": stats.points_downsampled / len(scans),
    }


def overlabel_costs(recording: Path, max_frames: int, fraction: float) -> dict:
    """Track per frame and one Model pass, oracle vs over-labelling, bounds off vs on: printed,
    and returned as {segmenter: {"off": row, "on": row}} (CPU seconds)."""
    from explorer.report import truth_deposits

    truth = truth_deposits(recording / "ground_truth.json")
    segmenters = {"oracle": [], f"over-label {fraction:.2f}": [f"see.oracle.over_label_fraction={fraction}"]}
    print(
        f"\nrecording {recording}: CPU time of Track per frame (median, p95) and of one Model pass over the whole map "
        f"(RANSAC open3d); off = cost bounds off, on = defaults"
    )
    print(
        f"{'segmenter':>17} {'bounds':>6} {'track ms':>9} {'p95 ms':>8} {'model s':>8} {'boxes':>6} {'max pts':>8} {'polys':>6} {'recall':>7} {'prec':>6}"
        f" {'inst/fr':>8} {'capped/fr':>9} {'dbscan pts/fr':>13} {'downsampled/fr':>14}"
    )
    table: dict = {}
    for name, overrides in segmenters.items():
        scans = _perceived(recording, load_config(None, overrides), max_frames)
        rows = table[name] = {}
        for bounds, extra in (("off", UNBOUNDED), ("on", [])):
            r = rows[bounds] = _map_and_model(scans, load_config(None, overrides + extra), truth, bounds == "on")
            print(
                f"{name:>17} {bounds:>6} {1e3 * r['track_median']:>9.1f} {1e3 * r['track_p95']:>8.0f} {r['model']:>8.2f} {r['boxes']:>6} {r['box_points']:>8}"
                f" {r['polygons']:>6} {r['recall']:>7.3f} {r['precision']:>6.3f} {r['instances']:>8.1f} "
                f"{r['capped']:>9.1f} {r['dbscan_points']:>13.0f} {r['downsampled']:>14.0f}",
                flush=True,
            )
        off, on = rows["off"], rows["on"]
        print(
            f"{name:>17} {'off/on':>6} {off['track_median'] / on['track_median']:>9.2f} "
            f"{off['track_p95'] / on['track_p95']:>8.2f} {off['model'] / on['model']:>8.2f}"
        )
        del scans
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--recording",
        type=Path,
        default=DEFAULT_RECORDING,
        help="simulator output folder (simulated and cached there when absent)",
    )
    ap.add_argument("--recording-frames", type=int, default=100, help="frames of the recording to map")
    ap.add_argument(
        "--over-label-fraction",
        type=float,
        default=0.6,
        help="see.oracle.over_label_fraction of the over-labelling segmenter",
    )
    results.add_arguments(ap)
    args = ap.parse_args()
    run = results.start("overlabel")
    import open3d  # noqa: F401  -- imported lazily by the stages; keep its import out of the timings

    recording = _recording(args.recording)
    table = overlabel_costs(recording, args.recording_frames, args.over_label_fraction)
    figures = {
        "recording": str(recording),
        "frames": args.recording_frames,
        "over_label_fraction": args.over_label_fraction,
        "segmenters": table,
    }
    print(f"saved {run.save(figures, directory=args.results)}")


if __name__ == "__main__":
    main()
