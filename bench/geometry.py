"""Geometry stages per frame: Locate, Track, Model on 65k- and 131k-point scans, and Track's
association cost with 100 vs 10,000 boxes in the map (bar: ratio below 1.5).

Scans come from the analytic drift (`explorer.testing.drift`): exact ray casting of a 64- or
128-ring LiDAR and a perfect 640x480 segmentation, so the cost measured is the stages' own.

    PYTHONPATH=. python bench/geometry.py [--frames 8] [--reps 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from explorer.config import LocateConfig, ModelConfig, TrackConfig
from explorer.locate import LidarProjector
from explorer.model import model_boxes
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
    return {"points": n_pts, "locate": float(np.median(t_loc)), "track": float(np.median(t_trk)), "model": float(np.median(t_mod))}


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


def association_cost(n_boxes: int, cls: type[DepositMap], reps: int) -> float:
    rng = np.random.default_rng(1)
    snapshot = _filled_map(n_boxes, rng).to_arrays()
    frame = _frame(np.random.default_rng(2))
    times = []
    for _ in range(reps):
        m = cls.from_arrays(snapshot)
        t0 = time.perf_counter()
        m.integrate(frame)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--backend", default="open3d", choices=["open3d", "numpy"], help="RANSAC back end for Model")
    args = ap.parse_args()
    import open3d  # noqa: F401  -- imported lazily by the stages; keep its import out of the timings

    print(f"per-stage time per frame, median of {args.frames} frames (Model: boxes changed that frame, RANSAC {args.backend})")
    print(f"{'scan':>10} {'locate ms':>10} {'track ms':>10} {'model ms':>10} {'total ms':>10}")
    for rings in (64, 128):
        r = stage_times(rings, args.frames, args.backend)
        total = r["locate"] + r["track"] + r["model"]
        print(f"{r['points']:>10} {1e3 * r['locate']:>10.1f} {1e3 * r['track']:>10.1f} {1e3 * r['model']:>10.1f} {1e3 * total:>10.1f}")

    print(f"\nassociation: one frame of 10 observations integrated into a map of N boxes (median of {args.reps})")
    print(f"{'index':>12} {'N=100 ms':>10} {'N=10000 ms':>11} {'ratio':>7}")
    for name, cls in (("hash grid", DepositMap), ("linear scan", LinearScanMap)):
        small = association_cost(100, cls, args.reps)
        large = association_cost(10_000, cls, args.reps)
        print(f"{name:>12} {1e3 * small:>10.2f} {1e3 * large:>11.2f} {large / small:>7.2f}")
    print("bar: hash-grid ratio below 1.5")


if __name__ == "__main__":
    main()
