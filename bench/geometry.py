"""Geometry stages per frame: Locate, Track, Model on 65k- and 131k-point scans, Track's
association cost with 100 vs 10,000 boxes in the map (bar: ratio below 1.5), the cost per
box of Model's fragment grouping (`collinear_groups`) with 250 vs 4,000 boxes in the map, and
Model + Plan per publish on a map of 300 and 3,000 boxes: a full refit (today's whole-map
surface lookup, and with the per-box map lookup) against the incremental Model that refits only
what the publish's scans changed, and Plan's k-d tree area grouping against the dense distance
matrix it replaced.

Scans come from the analytic drift (`explorer.testing.drift`): exact ray casting of a 64- or
128-ring LiDAR and a perfect 640x480 segmentation, so the cost measured is the stages' own.

    PYTHONPATH=. python bench/geometry.py [--frames 8] [--reps 5] [--only publish]
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script: bench.results

from bench import results  # noqa: E402
from explorer.config import LocateConfig, ModelConfig, TrackConfig  # noqa: E402
from explorer.locate import LidarProjector  # noqa: E402
from explorer.model import collinear_groups, model_boxes  # noqa: E402
from explorer.testing.drift import (  # noqa: E402
    T_CAMERA_LIDAR,
    DriftScene,
    camera,
    lidar_directions,
    pose,
    scan,
    segment,
)
from explorer.track import DepositMap, Observation  # noqa: E402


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
        pts = np.c_[
            rng.uniform(x, x + 0.3, 40), np.full(40, 2.0 * side) + rng.normal(0, 0.005, 40), rng.uniform(1, 1.3, 40)
        ]
        obs.append(
            Observation(1 + i % 2, i, pts.astype(np.float32), np.full(40, 0.6, np.float32), np.array([x, 0.0, 1.2]))
        )
    m.integrate(obs)
    assert len(m) == n_boxes, "bench construction: the seeded boxes must not overlap"
    return m


def _frame(rng: np.random.Generator) -> list[Observation]:
    """One frame's observations: 10 patches near the start of the drift, half re-observing a
    seeded box (merge), half on empty wall (insert)."""
    obs = []
    for j in range(10):
        x = 0.5 * j + (0.05 if j % 2 == 0 else 0.36)
        pts = np.c_[
            rng.uniform(x, x + 0.12, 60), np.full(60, 2.0) + rng.normal(0, 0.005, 60), rng.uniform(1.05, 1.25, 60)
        ]
        obs.append(
            Observation(1, 1000 + j, pts.astype(np.float32), np.full(60, 0.6, np.float32), np.array([x, 0.0, 1.2]))
        )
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
        pts = (
            centre
            + np.c_[
                rng.uniform(-length / 2, length / 2, 120),
                rng.normal(0, 0.01, 120),
                rng.uniform(-width / 2, width / 2, 120),
            ]
        )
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


def _publish_map(n_boxes: int, rng: np.random.Generator):
    """A Mapping holding n_boxes deposits along both walls of a straight drift, one every 0.5 m
    per wall (a third of them veins, 0.8 m x 6 cm strips, which Model orients by the map around
    them; the rest 0.3 m patches), and the walls in its world map (z 0.7 .. 1.7 m)."""
    from explorer.config import MissionConfig
    from explorer.pipeline import Mapping

    mapping = Mapping(MissionConfig())
    obs = [_wall_deposit(i, rng) for i in range(n_boxes)]
    mapping.deposit_map.integrate(obs)
    assert len(mapping.deposit_map) == n_boxes, "bench construction: the seeded boxes must not overlap"
    _add_wall(mapping, 0.0, 0.25 * n_boxes + 1.0)
    return mapping


def _wall_deposit(i: int, rng: np.random.Generator, x: float | None = None) -> Observation:
    x = 0.5 * (i // 2) if x is None else x
    side = 1.0 if i % 2 == 0 else -1.0
    if i % 3 == 0:  # a vein
        pts = np.c_[
            rng.uniform(x, x + 0.45, 150),
            np.full(150, 2.0 * side) + rng.normal(0, 0.004, 150),
            rng.uniform(1.5, 1.56, 150),
        ]
    else:
        pts = np.c_[
            rng.uniform(x, x + 0.3, 150),
            np.full(150, 2.0 * side) + rng.normal(0, 0.004, 150),
            rng.uniform(0.9, 1.2, 150),
        ]
    return Observation(1 + i % 2, i, pts.astype(np.float32), np.full(150, 0.6, np.float32), np.array([x, 0.0, 1.2]))


def _add_wall(mapping, x0: float, x1: float) -> None:
    x, z = (g.ravel() for g in np.meshgrid(np.arange(x0, x1, 0.05), np.arange(0.7, 1.7, 0.05)))
    for side in (1.0, -1.0):
        mapping.world_map.add(np.c_[x, np.full(x.size, 2.0 * side) + 0.01, z])


def _dense_group_areas(centroids: np.ndarray, linkage_m: float) -> np.ndarray:
    """The former Plan grouping: scipy single linkage on the dense distance matrix."""
    from scipy.cluster.hierarchy import fcluster, linkage

    return fcluster(linkage(centroids, method="single"), t=linkage_m, criterion="distance")


def publish_costs(sizes: tuple[int, ...] = (300, 3000), publishes: int = 3) -> list[dict[str, float]]:
    """Per map size: CPU seconds of one publish's Model + Plan, full refit vs incremental.

    Each publish follows what 50 scans at the drift's far end do: 2 new deposits and 2 m of new
    wall beyond the end, 8 deposits near the end re-observed. The incremental Model has seen the
    previous publish; the full refits fit every deposit from scratch on the same state."""
    from explorer.model.incremental import IncrementalModel
    from explorer.plan import build_scene_graph, group_areas

    rows = []
    for n in sizes:
        rng = np.random.default_rng(5)
        mapping = _publish_map(n, rng)
        cfg = mapping.config
        mapping.polygons()  # the first publish fits everything
        world = mapping.world_map.points()
        pad = cfg.model.surface_radius_m + mapping.world_map.voxel_m
        end = 0.25 * n
        inc, full, full_mask, plan, plan_dense, refits = [], [], [], [], [], []
        for k in range(publishes):
            x = end + 2.0 * k
            _add_wall(mapping, x + 1.0, x + 3.0)
            mapping.deposit_map.integrate([_wall_deposit(n + 2 * k + j, rng, x + 1.2 + 0.6 * j) for j in range(2)])
            near = [b for b in mapping.deposit_map.iter_boxes() if x - 3.0 < b.aabb_min[0] < x + 1.0][:8]
            mapping.deposit_map.integrate(
                [
                    Observation(b.label, 0, b.points[:40] + np.float32(0.01), np.full(40, 0.6, np.float32), b.viewpoint)
                    for b in near
                ]
            )
            t0 = time.process_time()
            polys = mapping.polygons()
            inc.append(time.process_time() - t0)
            refits.append(mapping.model.last_fits)
            t0 = time.process_time()
            IncrementalModel(cfg.model).polygons(
                mapping.deposit_map.iter_boxes(min_points=cfg.model.min_points),
                surface_of=lambda b: mapping.world_map.points_in_aabb(b.aabb_min - pad, b.aabb_max + pad),  # noqa: B023
            )
            full.append(time.process_time() - t0)
            if k == 0:  # today's whole-map mask per box: once, it is slow
                world = mapping.world_map.points()
                t0 = time.process_time()
                model_boxes(
                    mapping.deposit_map.iter_boxes(min_points=cfg.model.min_points),
                    cfg.model,
                    surface_of=lambda b: world[  # noqa: B023
                        np.all((world >= b.aabb_min - pad) & (world <= b.aabb_max + pad), axis=1)  # noqa: B023
                    ],
                )
                full_mask.append(time.process_time() - t0)
            centroids = np.array([p.centroid for p in polys])
            t0 = time.process_time()
            build_scene_graph(polys, cfg.plan)
            plan.append(time.process_time() - t0)
            t0 = time.process_time()
            group_areas(centroids, cfg.plan.area_linkage_m)
            t_kd = time.process_time() - t0
            t0 = time.process_time()
            _dense_group_areas(centroids, cfg.plan.area_linkage_m)
            plan_dense.append((time.process_time() - t0, t_kd))
        rows.append(
            {
                "boxes": n,
                "deposits": len(polys),
                "map_points": len(world),
                "refits": float(np.mean(refits)),
                "full_mask": full_mask[0],
                "full": float(np.median(full)),
                "incremental": float(np.median(inc)),
                "plan": float(np.median(plan)),
                "group_dense": float(np.median([d for d, _ in plan_dense])),
                "group_kd": float(np.median([g for _, g in plan_dense])),
            }
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--backend", default="open3d", choices=["open3d", "numpy"], help="RANSAC back end for Model")
    ap.add_argument("--only", choices=["publish"], help="run only the Model + Plan per publish case")
    results.add_arguments(ap)
    args = ap.parse_args()
    run = results.start("geometry", variant="publish" if args.only == "publish" else None)
    import open3d  # noqa: F401  -- imported lazily by the stages; keep its import out of the timings

    figures: dict = {"frames": args.frames, "reps": args.reps, "backend": args.backend}
    if args.only != "publish":
        figures.update(stage_benchmarks(args))
    print(
        "\nModel + Plan per publish (CPU s; 2 new deposits, 8 re-observed, 2 m of new wall per publish; median of 3 publishes)"
    )
    print(
        f"{'boxes':>6} {'map pts':>8} {'refits':>6} {'full, map mask':>15} {'full':>8} {'incremental':>12} {'full/inc':>9} {'plan':>7} "
        f"{'areas dense':>12} {'areas kd':>9} {'dense/kd':>9}"
    )
    figures["publish"] = publish_costs()
    for r in figures["publish"]:
        print(
            f"{r['boxes']:>6} {r['map_points']:>8} {r['refits']:>6.1f} {r['full_mask']:>15.3f} {r['full']:>8.3f} {r['incremental']:>12.3f}"
            f" {r['full'] / r['incremental']:>9.1f} {r['plan']:>7.3f} {r['group_dense']:>12.4f} {r['group_kd']:>9.4f} {r['group_dense'] / r['group_kd']:>9.1f}"
        )
    print(f"saved {run.save(figures, directory=args.results)}")


def stage_benchmarks(args) -> dict:
    """Per-stage times, association and grouping costs: printed, and returned (seconds) for the saved result."""
    out: dict = {"stages": [], "association": {}}
    print(
        f"per-stage time per frame, median of {args.frames} frames (Model: boxes changed that frame, RANSAC {args.backend})"
    )
    print(
        f"{'scan':>10} {'locate ms':>10} {'track ms':>10} {'model ms':>10} {'total ms':>10} {'refit ms/box':>13} {'pts/box':>8}"
    )
    for rings in (64, 128):
        r = stage_times(rings, args.frames, args.backend)
        out["stages"].append({"rings": rings, **r})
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
        out["association"][name] = {"reps": reps, "n100_s": small, "n10000_s": large}
        print(f"{name:>12} {reps:>5} {1e3 * small:>10.2f} {1e3 * large:>11.2f} {large / small:>7.2f}")
    print("bar: hash-grid ratio below 1.5")

    small, large = grouping_costs(max(1, args.reps // 5))
    print("\nModel's fragment grouping (collinear_groups), CPU time per box")
    print(f"{'N=250 ms':>10} {'N=4000 ms':>10} {'ratio':>7}")
    print(f"{1e3 * small:>10.3f} {1e3 * large:>10.3f} {large / small:>7.2f}")
    out["grouping_per_box_s"] = {"n250": small, "n4000": large}
    return out


if __name__ == "__main__":
    main()
