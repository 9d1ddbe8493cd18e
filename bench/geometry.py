"""Geometry stages per frame: Locate, Track, Model on 65k- and 131k-point scans, Track's
association cost with 100 vs 10,000 boxes in the map (bar: ratio below 1.5), the cost per
box of Model's fragment grouping (`collinear_groups`) with 250 vs 4,000 boxes in the map, and
Track per frame and one Model pass on a simulated recording with the oracle segmenter and an
over-labelling one (the oracle with `see.oracle.over_label_fraction`, most of every image
labelled, as random-weight CLIPSeg does), each with the cost bounds off (the old code path)
and on, side by side as ratios.

Scans of the first parts come from the analytic drift (`explorer.testing.drift`): exact ray
casting of a 64- or 128-ring LiDAR and a perfect 640x480 segmentation, so the cost measured is
the stages' own. The recording (procedural mine, seed 0, 10 s) is simulated once and cached
under runs/ (a few minutes).

    PYTHONPATH=. python bench/geometry.py [--frames 8] [--reps 5] [--recording DIR] [--no-recording]
"""

from __future__ import annotations

import argparse
import gc
import time
from pathlib import Path

import numpy as np

from explorer.config import LocateConfig, MissionConfig, ModelConfig, TrackConfig, load_config
from explorer.locate import LidarProjector
from explorer.model import collinear_groups, model_boxes
from explorer.testing.drift import (
    T_CAMERA_LIDAR,
    DriftScene,
    camera,
    lidar_directions,
    pose,
    scan,
    segment,
)
from explorer.track import DepositMap, Observation


def stage_times(rings: int, frames: int, backend: str) -> dict[str, float]:
    scene = DriftScene()
    cam = camera(640, 480, 320.0)
    projector = LidarProjector(cam, T_CAMERA_LIDAR, LocateConfig())
    dirs = lidar_directions(rings, 1024)
    rng = np.random.default_rng(0)
    dm = DepositMap(TrackConfig())
    model_cfg = ModelConfig(ransac_backend=backend)
    t_loc, t_trk, t_mod, n_pts = [], [], [], 0
    for k in range(frames):
        T = pose(1.5 * k, 0.0, 1.2, 55.0 if k % 2 == 0 else -55.0)
        points = scan(scene, T, dirs, rng=rng)
        n_pts = points.shape[0]
        conf, labels, inst, rgb = segment(scene, cam, T)
        t0 = time.perf_counter()
        cloud = projector.augment(points, conf, labels, inst, rgb)
        t1 = time.perf_counter()
        result = dm.add_cloud(cloud, T, k)
        t2 = time.perf_counter()
        # Model refits only the boxes this frame created or changed.
        changed = [dm.boxes[i] for i in result.created + result.updated]
        model_boxes(changed, model_cfg)
        t3 = time.perf_counter()
        t_loc.append(t1 - t0)
        t_trk.append(t2 - t1)
        t_mod.append(t3 - t2)
    boxes = list(dm.iter_boxes())
    t0 = time.perf_counter()
    model_boxes(boxes, model_cfg)
    per_box = (time.perf_counter() - t0) / max(len(boxes), 1)
    return {
        "points": n_pts,
        "locate": float(np.median(t_loc)),
        "track": float(np.median(t_trk)),
        "model": float(np.median(t_mod)),
        "model_per_box": per_box,
        "box_points": float(np.mean([b.n_points for b in boxes])) if boxes else 0.0,
    }


class LinearScanMap(DepositMap):
    """The same map without the spatial index: every same-class box is a candidate."""

    def candidates(self, label, lo, hi):
        return {i for i, b in self.boxes.items() if b.label == label}


def _filled_map(n_boxes: int, rng: np.random.Generator) -> DepositMap:
    """n_boxes patches of 0.3 m x 0.3 m, 2 classes, one every 0.5 m along both walls of a long
    drift: the local density is the same whatever n_boxes, only the map's length changes."""
    cfg = TrackConfig()
    m = DepositMap(cfg)
    obs = []
    for i in range(n_boxes):
        x, side = 0.5 * (i // 2), 1.0 if i % 2 == 0 else -1.0
        pts = np.c_[rng.uniform(x, x + 0.3, 40), np.full(40, 2.0 * side) + rng.normal(0, 0.005, 40), rng.uniform(1, 1.3, 40)]
        obs.append(Observation(1 + i % 2, i, pts.astype(np.float32), np.full(40, 0.6, np.float32), np.array([x, 0.0, 1.2])))
    m.integrate(obs)
    assert len(m) == n_boxes, "bench construction: the seeded boxes must not overlap"
    return m


def _frame(rng: np.random.Generator) -> list[Observation]:
    """One frame's observations: 10 patches near the start of the drift, half re-observing a
    seeded box (merge), half on empty wall (insert)."""
    obs = []
    for j in range(10):
        x = 0.5 * j + (0.05 if j % 2 == 0 else 0.36)
        pts = np.c_[rng.uniform(x, x + 0.12, 60), np.full(60, 2.0) + rng.normal(0, 0.005, 60), rng.uniform(1.05, 1.25, 60)]
        obs.append(Observation(1, 1000 + j, pts.astype(np.float32), np.full(60, 0.6, np.float32), np.array([x, 0.0, 1.2])))
    return obs


def association_costs(cls: type[DepositMap], reps: int, sizes: tuple[int, ...] = (100, 10_000)) -> list[float]:
    """Median time of integrating the same frame into maps of each size. Sizes are timed in
    turn within every repetition, so load changes on a shared machine hit all of them alike."""
    snapshots = [_filled_map(n, np.random.default_rng(1)).to_arrays() for n in sizes]
    frame = _frame(np.random.default_rng(2))
    times: list[list[float]] = [[] for _ in sizes]
    for _ in range(reps):
        for k, snap in enumerate(snapshots):
            m = cls.from_arrays(snap)
            # Building a 10k-box map leaves garbage; a collection inside the timed call would be
            # charged to whichever size happens to come next.
            gc.collect()
            gc.disable()
            t0 = time.perf_counter()
            m.integrate(frame)
            times[k].append(time.perf_counter() - t0)
            gc.enable()
    return [float(np.median(t)) for t in times]


def _fragment_boxes(n: int, rng: np.random.Generator) -> list:
    """n deposit boxes along a 1 m-per-box drift wall: half vein pieces (0.2-1.2 m long, some
    collinear with a neighbour), half round patches, two classes."""
    from types import SimpleNamespace

    boxes = []
    for i in range(n):
        centre = np.array([rng.uniform(0, n), 0.0, rng.uniform(0, 3)])
        length, width = (rng.uniform(0.2, 1.2), rng.uniform(0.05, 0.3)) if i % 2 else (rng.uniform(0.3, 1.0),) * 2
        pts = centre + np.c_[rng.uniform(-length / 2, length / 2, 120), rng.normal(0, 0.01, 120), rng.uniform(-width / 2, width / 2, 120)]
        boxes.append(SimpleNamespace(box_id=i, label=1 + i % 2, points=pts, weights=np.ones(120)))
    return boxes


def grouping_costs(reps: int, sizes: tuple[int, ...] = (250, 4000)) -> list[float]:
    """Median CPU seconds per box of `collinear_groups` on maps of each size."""
    config = ModelConfig()
    maps = [_fragment_boxes(n, np.random.default_rng(3)) for n in sizes]
    times: list[list[float]] = [[] for _ in sizes]
    for _ in range(reps):
        for k, boxes in enumerate(maps):
            t0 = time.process_time()
            collinear_groups(boxes, config)
            times[k].append((time.process_time() - t0) / len(boxes))
    return [float(np.median(t)) for t in times]


# The cost bounds switched off: the code path before them (docs/geometry.md, "Bounded cost").
UNBOUNDED = ["track.cluster_voxel_m=0", "track.max_instances_per_frame=0", "model.ransac_max_points=0"]


class RebinningMap(DepositMap):
    """The map as it merged before the bounds: every merge re-bins the whole box (a sort of all
    its voxels) instead of merging the new voxels into its sorted set."""

    def _merge_points(self, box, points, weights, confidence):
        from explorer.track.mapper import voxel_keys, voxel_merge

        box.points, box.weights, box.confidence = voxel_merge(
            np.r_[box.points, points], np.r_[box.weights, weights], np.r_[box.confidence, confidence], self.config.voxel_m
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
    from explorer.pipeline import Perception, PipelineError
    from explorer.run import make_segmenter, resolve_input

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
        "track_median": float(np.median(track)), "track_p95": float(np.percentile(track, 95)), "model": model,
        "boxes": len(mapping.deposit_map), "box_points": max((b.n_points for b in mapping.deposit_map.iter_boxes()), default=0),
        "polygons": len(polygons), "recall": metrics["recall"], "precision": metrics["precision"],
        "instances": stats.instances / len(scans), "capped": stats.instances_capped / len(scans),
        "dbscan_points": stats.dbscan_points / len(scans), "downsampled": stats.points_downsampled / len(scans),
    }


def overlabel_costs(recording: Path, max_frames: int, fraction: float) -> None:
    """Track per frame and one Model pass, oracle vs over-labelling, bounds off vs on."""
    from explorer.report import truth_deposits

    truth = truth_deposits(recording / "ground_truth.json")
    segmenters = {"oracle": [], f"over-label {fraction:.2f}": [f"see.oracle.over_label_fraction={fraction}"]}
    print(f"\nrecording {recording}: CPU time of Track per frame (median, p95) and of one Model pass over the whole map (RANSAC open3d); off = cost bounds off, on = defaults")
    print(f"{'segmenter':>17} {'bounds':>6} {'track ms':>9} {'p95 ms':>8} {'model s':>8} {'boxes':>6} {'max pts':>8} {'polys':>6} {'recall':>7} {'prec':>6}"
          f" {'inst/fr':>8} {'capped/fr':>9} {'dbscan pts/fr':>13} {'downsampled/fr':>14}")
    for name, overrides in segmenters.items():
        scans = _perceived(recording, load_config(None, overrides), max_frames)
        rows = {}
        for bounds, extra in (("off", UNBOUNDED), ("on", [])):
            r = rows[bounds] = _map_and_model(scans, load_config(None, overrides + extra), truth, bounds == "on")
            print(f"{name:>17} {bounds:>6} {1e3 * r['track_median']:>9.1f} {1e3 * r['track_p95']:>8.0f} {r['model']:>8.2f} {r['boxes']:>6} {r['box_points']:>8}"
                  f" {r['polygons']:>6} {r['recall']:>7.3f} {r['precision']:>6.3f} {r['instances']:>8.1f} {r['capped']:>9.1f} {r['dbscan_points']:>13.0f} {r['downsampled']:>14.0f}", flush=True)
        off, on = rows["off"], rows["on"]
        print(f"{name:>17} {'off/on':>6} {off['track_median'] / on['track_median']:>9.2f} {off['track_p95'] / on['track_p95']:>8.2f} {off['model'] / on['model']:>8.2f}")
        del scans


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--backend", default="open3d", choices=["open3d", "numpy"], help="RANSAC back end for Model")
    ap.add_argument("--recording", type=Path, default=DEFAULT_RECORDING, help="simulator output folder (simulated and cached there when absent)")
    ap.add_argument("--recording-frames", type=int, default=100, help="frames of the recording to map")
    ap.add_argument("--over-label-fraction", type=float, default=0.6, help="see.oracle.over_label_fraction of the over-labelling segmenter")
    ap.add_argument("--no-recording", action="store_true", help="skip the recording case")
    ap.add_argument("--only-recording", action="store_true", help="run only the recording case")
    args = ap.parse_args()
    import open3d  # noqa: F401  -- imported lazily by the stages; keep its import out of the timings

    if args.only_recording:
        overlabel_costs(_recording(args.recording), args.recording_frames, args.over_label_fraction)
        return

    print(f"per-stage time per frame, median of {args.frames} frames (Model: boxes changed that frame, RANSAC {args.backend})")
    print(f"{'scan':>10} {'locate ms':>10} {'track ms':>10} {'model ms':>10} {'total ms':>10} {'refit ms/box':>13} {'pts/box':>8}")
    for rings in (64, 128):
        r = stage_times(rings, args.frames, args.backend)
        total = r["locate"] + r["track"] + r["model"]
        print(
            f"{r['points']:>10} {1e3 * r['locate']:>10.1f} {1e3 * r['track']:>10.1f} {1e3 * r['model']:>10.1f} {1e3 * total:>10.1f}"
            f" {1e3 * r['model_per_box']:>13.1f} {r['box_points']:>8.0f}"
        )

    print("\nassociation: one frame of 10 observations integrated into a map of N boxes (median of reps)")
    print(f"{'index':>12} {'reps':>5} {'N=100 ms':>10} {'N=10000 ms':>11} {'ratio':>7}")
    for name, cls in (("hash grid", DepositMap), ("linear scan", LinearScanMap)):
        reps = args.reps if cls is DepositMap else max(1, args.reps // 3)
        small, large = association_costs(cls, reps)
        print(f"{name:>12} {reps:>5} {1e3 * small:>10.2f} {1e3 * large:>11.2f} {large / small:>7.2f}")
    print("bar: hash-grid ratio below 1.5")

    small, large = grouping_costs(max(1, args.reps // 5))
    print("\nModel's fragment grouping (collinear_groups), CPU time per box")
    print(f"{'N=250 ms':>10} {'N=4000 ms':>10} {'ratio':>7}")
    print(f"{1e3 * small:>10.3f} {1e3 * large:>10.3f} {large / small:>7.2f}")

    if not args.no_recording:
        overlabel_costs(_recording(args.recording), args.recording_frames, args.over_label_fraction)


if __name__ == "__main__":
    main()
