"""Why a deposit's normal is off (issue 25 part 2): for every ground-truth deposit of a
`bench/fidelity.py` run whose matched polygon is more than --threshold degrees off, the figures
that tell the candidate causes apart, and the cause they name.

Per such deposit, from the recording (its mesh, through the simulator's own `deposit_surface`),
the run (bundle polygons, map.pcd, semantic_map.pcd) and its metrics.json:

- `seen`: the area-weighted mean mesh normal of the deposit's surface under the polygon (the
  part of the deposit the polygon covers), against the ground truth's normal (the mean over the
  whole deposit) and against the polygon's;
- `spread`: the area-weighted mean angle of the deposit's mesh faces from its ground-truth
  normal (how curved the face under it is), with the ground truth's own plane RMS;
- Model's path for the deposit's points (semantic_map.pcd, that deposit's id): strip (oriented
  by the map surface), curved (too curved for one RANSAC plane, oriented by the surface) or
  RANSAC, with the RANSAC plane's and the map surface's normals against `seen`;
- the polygon's normal against the free-space side (the ground truth's normal: >= 90 degrees
  is a flipped orientation).

Causes, first that applies:

- *free-space orientation*: the polygon's normal is >= 90 degrees from the truth's and from `seen`;
- *ground truth's definition*: the polygon is within --agree degrees of the surface it covers
  (`seen`), which is itself more than --agree from the deposit's mean normal: the deposit's face
  curves and the polygon covers a part of it;
- *seen from one side*: the polygon is within --agree of the part of the deposit its points
  reach (mesh samples within 5 cm of a map point of the deposit, the points moved onto the mesh
  against the drift), which is more than --agree
  from the surface it covers: the route saw one face of a patch over a crease;
- *split into faces*: Model split the deposit (sequential RANSAC) and the polygon is one face;
- *RANSAC facet of a patch thick as a fold*: the RANSAC plane is off `seen`, more than --agree
  from the points' least-squares plane, and the patch's flatness is at least 0.35 (taken for a fold);
- *RANSAC plane on a curved patch*: Model took the RANSAC plane, which is off `seen` and more than
  --agree from the least-squares plane of all the deposit's points, while the map surface under the
  same points is within --agree of `seen`;
- *RANSAC plane of a vein fragment*: the same on a piece of a vein too short to count as a strip,
  its plane undetermined about its axis (and its least-squares plane with it);
- *surface orientation*: Model oriented it by the map surface, and that surface's normal is off
  `seen` (the map around the deposit is not the face under it);
- *map*: neither Model normal is near `seen` (the map itself is off: drift, a wrong box);
- otherwise *unexplained*.

    PYTHONPATH=. python bench/normal_causes.py --work runs/fidelity --seeds 0-2,20-29 [--mine gm-kum]
        [--variant drift] [--after VARIANT] [--threshold 10] [--all] [--out causes.json]
    PYTHONPATH=. python bench/normal_causes.py --work runs/fidelity --compare BEFORE.json AFTER.json

The result is saved through `bench/results.py` as docs/results/normal_causes-<mine>-<variant>
[-<after>].json (`--results DIR` elsewhere).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import results  # noqa: E402
from explorer.config import ModelConfig  # noqa: E402
from explorer.evaluate import normal_error_deg  # noqa: E402
from explorer.model.plane import PlaneFitError, fit_plane, orient_normal  # noqa: E402
from explorer.model.polygon import is_strip, min_area_rectangle, plane_basis  # noqa: E402
from explorer.model.surface import flatness, surface_normal  # noqa: E402
from explorer.pcd import read_pcd  # noqa: E402


def sim_deposit(shape: dict, deposit_id: int, mineral: str):
    """The simulator's Deposit from a ground_truth.json deposit's "shape"."""
    from explorer.sim.deposits import Deposit

    common = {k: np.asarray(shape[k], dtype=np.float64) for k in ("center", "normal", "t1", "t2")}
    if shape["kind"] == "vein":
        return Deposit(
            deposit_id,
            mineral,
            **common,
            length=shape["length_m"],
            width=shape["width_m"],
            bend=shape["bend_per_m"],
            wiggle=tuple(shape["wiggle"]),
            ripple=tuple(shape["ripple"]),
            depth_tol=shape["depth_tol_m"],
        )
    return Deposit(
        deposit_id,
        mineral,
        **common,
        radius=shape["radius_m"],
        aspect=shape["aspect"],
        harmonics=np.asarray(shape["harmonics"], dtype=np.float64).reshape(-1, 2),
        depth_tol=shape["depth_tol_m"],
    )


def _mean_normal(normals: np.ndarray, weights: np.ndarray) -> np.ndarray | None:
    if normals.shape[0] == 0 or weights.sum() <= 0:
        return None
    m = (weights[:, None] * normals).sum(axis=0)
    return m / np.linalg.norm(m)


def _under(points: np.ndarray, corners: np.ndarray, margin: float = 0.05) -> np.ndarray:
    """(N,) bool: points whose projection on the rectangle's plane lies within it (+ margin)."""
    u, v = corners[1] - corners[0], corners[3] - corners[0]
    lu, lv = np.linalg.norm(u), np.linalg.norm(v)
    rel = points - corners[0]
    a, b = rel @ (u / lu), rel @ (v / lv)
    return (a >= -margin) & (a <= lu + margin) & (b >= -margin) & (b <= lv + margin)


def diagnose(
    rec: Path, variant: str, threshold: float, agree: float, world_cache: dict, every: bool = False
) -> list[dict]:
    from explorer.sim.config import SimConfig
    from explorer.sim.run import build_world

    run = rec / f"run_{variant}"
    metrics = json.loads((run / "metrics.json").read_text())
    truth = json.loads((rec / "ground_truth.json").read_text())["deposits"]
    polys = json.loads((run / "handover.json").read_text())["polygons"]
    # off against the deposit's mean normal (the figure the issue names); the error against the
    # surface the polygon covers is reported beside it
    flagged = [
        m for m in metrics["matches"] if every or m.get("whole_normal_error_deg", m["normal_error_deg"]) > threshold
    ]
    if not flagged:
        return []
    config = SimConfig(**yaml.safe_load((rec / "sim_config.yaml").read_text()))
    key = (config.world, config.seed)
    if key not in world_cache:
        world_cache.clear()
        world_cache[key] = build_world(config)
    world = world_cache[key]
    m = read_pcd(run / "map.pcd")
    surface = np.stack([m["x"], m["y"], m["z"]], axis=1).astype(np.float64)
    sem = read_pcd(run / "semantic_map.pcd")
    sem_xyz = np.stack([sem["x"], sem["y"], sem["z"]], axis=1).astype(np.float64)
    model = ModelConfig()
    rows = []
    for match in flagged:
        t, p = truth[match["truth"]], polys[match["pred"]]
        dep = sim_deposit(t["shape"], int(t["id"]), t["mineral"])
        pts, _, tris, weights = world.deposit_surface(
            dep, np.random.default_rng([config.seed, 31, dep.id]), return_triangles=True
        )
        fn = world.tri_normals[tris]
        fn = np.where((fn @ dep.normal)[:, None] < 0, -fn, fn)
        gt_n = np.asarray(t["normal"], dtype=np.float64)
        pn = np.asarray(p["normal"], dtype=np.float64)
        corners = np.asarray(p["corners"], dtype=np.float64)
        under = _under(pts, corners) & (np.abs((pts - np.asarray(p["centroid"])) @ pn) <= 0.5)
        seen = _mean_normal(fn[under], weights[under])
        spread = float(np.average(np.degrees(np.arccos(np.clip(fn @ gt_n, -1, 1))), weights=weights))
        box = sem_xyz[sem["deposit"] == int(p["deposit_id"])]
        viewpoint = np.asarray(p["centroid"]) + 2.0 * pn  # the free-space side, as Model oriented it
        path, ransac_n, surface_n, inlier_ratio, flat, tls_n = "none", None, None, None, None, None
        if box.shape[0] >= model.min_points:
            pad = model.surface_radius_m + 0.1
            lo, hi = box.min(axis=0) - pad, box.max(axis=0) + pad
            around = surface[np.all((surface >= lo) & (surface <= hi), axis=1)]
            surface_n = surface_normal(box, around, model.surface_radius_m, viewpoint, model.surface_min_neighbours)
            try:
                plane = fit_plane(box, model.ransac_delta_m, model.ransac_iterations, "numpy", 0, max_points=5000)
                ransac_n, _ = orient_normal(plane.normal, plane.d, viewpoint)
                inlier_ratio = plane.inliers.size / box.shape[0]
            except PlaneFitError:
                pass
            flat = flatness(box)
            _, _, vt = np.linalg.svd(box - box.mean(axis=0), full_matrices=False)
            tls_n = vt[2] if vt[2] @ (viewpoint - box.mean(axis=0)) >= 0 else -vt[2]
            if is_strip(box, model):
                path = "strip"
            elif inlier_ratio is not None and inlier_ratio < model.split_inlier_ratio:
                e1, e2 = plane_basis(ransac_n)
                rel = box - box.mean(axis=0)
                _, length, width = min_area_rectangle(np.stack([rel @ e1, rel @ e2], 1))
                small = length * width <= model.split_min_area_m2
                path = "curved" if small or flat < model.split_min_flatness else "split"
            else:
                path = "ransac"

        def ang(a, b):
            return None if a is None or b is None else normal_error_deg(np.asarray(a), np.asarray(b))

        # the mesh under the deposit's own points (nearest triangle of each; a coarse mesh
        # triangle's centroid can be nearer another one, which the median over points absorbs)
        points_mesh_n, off_deposit = None, None
        if box.shape[0]:
            _, tri_of = world._tri_tree.query(box, k=1)
            pn_faces = world.tri_normals[tri_of]
            pn_faces = np.where((pn_faces @ gt_n)[:, None] < 0, -pn_faces, pn_faces)
            points_mesh_n = _mean_normal(pn_faces, world.tri_areas[tri_of])
            off_deposit = float(1.0 - dep.contains(box).mean())
        # the part of the deposit's surface the map's points reach: a sample within 5 cm of one,
        # after translating the points onto the mesh (the drifting odometry moves the map up to
        # 0.15 m off it in 30 m; three steps of the mean offset to the nearest sample)
        observed_n, observed_fraction = None, 0.0
        if box.shape[0] and pts.shape[0]:
            from scipy.spatial import cKDTree

            tree = cKDTree(pts)
            moved = box.copy()
            for _ in range(3):
                _, nearest = tree.query(moved, k=1)
                moved += (pts[nearest] - moved).mean(axis=0)
            near = np.isfinite(cKDTree(moved).query(pts, k=1, distance_upper_bound=0.05)[0])
            observed_fraction = float(weights[near].sum() / weights.sum())
            observed_n = _mean_normal(fn[near], weights[near])
        row = {
            "recording": rec.name,
            "truth_id": t["id"],
            "mineral": t["mineral"],
            "kind": t["shape"]["kind"],
            "size_m": [round(v, 2) for v in t["rectangle_size_m"]],
            "plane_rms_m": t["plane_rms_m"],
            "pca_normal_deg": t["pca_normal_deg"],
            "normal_error_deg": match.get("whole_normal_error_deg", match["normal_error_deg"]),
            "covered_normal_error_deg": match["normal_error_deg"],
            "iou": match["iou"],
            "polygon_size_m": [
                round(float(np.linalg.norm(corners[1] - corners[0])), 2),
                round(float(np.linalg.norm(corners[3] - corners[0])), 2),
            ],
            "covered_fraction": float(weights[under].sum() / weights.sum()) if weights.sum() else 0.0,
            "face_spread_deg": spread,
            "gt_vs_seen_deg": ang(gt_n, seen),
            "pred_vs_seen_deg": ang(pn, seen),
            "path": path,
            "inlier_ratio": inlier_ratio,
            "flatness": flat,
            "ransac_vs_seen_deg": ang(ransac_n, seen),
            "surface_vs_seen_deg": ang(surface_n, seen),
            "ransac_vs_surface_deg": ang(ransac_n, surface_n),
            "ransac_vs_tls_deg": ang(ransac_n, tls_n),
            "box_points": int(box.shape[0]),
            "points_mesh_vs_seen_deg": ang(points_mesh_n, seen),
            "pred_vs_points_mesh_deg": ang(pn, points_mesh_n),
            "points_off_deposit": off_deposit,
            "observed_fraction": observed_fraction,
            "pred_vs_observed_deg": ang(pn, observed_n),
            "observed_vs_seen_deg": ang(observed_n, seen),
        }
        row["cause"] = cause(row, threshold, agree)
        rows.append(row)
    return rows


def cause(r: dict, threshold: float, agree: float) -> str:
    """The first cause (module docstring) the row's figures name."""
    if r["normal_error_deg"] >= 90 and r["pred_vs_seen_deg"] is not None and r["pred_vs_seen_deg"] >= 90:
        return "free-space orientation"
    if r["pred_vs_seen_deg"] is not None and r["pred_vs_seen_deg"] <= agree and (r["gt_vs_seen_deg"] or 0) > agree:
        return "ground truth's definition"
    obs, obs_seen = r.get("pred_vs_observed_deg"), r.get("observed_vs_seen_deg")
    if obs is not None and obs <= agree and (obs_seen or 0) > agree:
        return "seen from one side"
    ransac, surf, tilt = r["ransac_vs_seen_deg"], r["surface_vs_seen_deg"], r.get("ransac_vs_tls_deg") or 0.0
    if r["path"] == "split":
        return "split into faces"
    if r["path"] == "ransac" and ransac is not None and ransac > agree:
        if (r["flatness"] or 0) >= 0.35 and tilt > agree:
            return "RANSAC facet of a patch thick as a fold"
        if tilt > agree and surf is not None and surf <= agree:
            return "RANSAC plane on a curved patch"
        if r["kind"] == "vein" and surf is not None and surf <= agree:
            return "RANSAC plane of a vein fragment"
    if r["path"] in ("strip", "curved") and surf is not None and surf > agree:
        return "surface orientation"
    if (ransac is None or ransac > agree) and (surf is None or surf > agree):
        return "map"
    return "unexplained"


def compare(before: dict, after: dict) -> str:
    """Per seed, a markdown table of two bench/fidelity.py results (fidelity.json or a saved
    result's figures) of the same recordings: median normal against the deposits' means and against
    the surface each polygon covers, lenient and strict recall, median IoU."""

    def f(v, fmt=".2f"):
        return "-" if v is None else format(v, fmt)

    b = {(r["mine"], r["seed"], r["variant"]): r for r in before["rows"]}
    lines = [
        "| mine | seed | median normal vs mean, before -> after | vs covered surface, before -> after "
        "| recall | strict recall, before -> after | median IoU, before -> after |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in sorted(after["rows"], key=lambda r: (r["mine"], r["seed"])):
        o = b.get((r["mine"], r["seed"], r["variant"]))
        if o is None:
            continue
        lines.append(
            f"| {r['mine']} | {r['seed']} | {f(o.get('whole_normal_deg'))} -> {f(r.get('whole_normal_deg'))} | "
            f"{f(o['normal_deg'])} -> {f(r['normal_deg'])} | {f(o['recall'], '.3f')} -> {f(r['recall'], '.3f')} | "
            f"{f(o.get('strict_recall'), '.3f')} -> {f(r.get('strict_recall'), '.3f')} | "
            f"{f(o['iou'], '.3f')} -> {f(r['iou'], '.3f')} |"
        )
    return "\n".join(lines)


def main() -> None:
    from fidelity import _seeds

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--seeds", default="0-2,20-29")
    ap.add_argument("--mine", default="gm-kum")
    ap.add_argument("--variant", default="drift")
    ap.add_argument("--threshold", type=float, default=10.0)
    ap.add_argument("--agree", type=float, default=5.0, help="degrees within which two normals agree")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--all", action="store_true", help="every matched deposit, not only those over --threshold")
    ap.add_argument("--after", help="a second variant of the same recordings whose figures per deposit join each row")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"), help="per-seed before/after table")
    results.add_arguments(ap)
    args = ap.parse_args()
    if args.compare:
        before, after = (json.loads(p.read_text()) for p in args.compare)
        print(compare(before.get("figures", before), after.get("figures", after)))
        return
    run = results.start(
        "normal_causes", variant=f"{args.mine}-{args.variant}" + (f"-{args.after}" if args.after else "")
    )
    cache: dict = {}
    rows = []
    for seed in _seeds(args.seeds):
        rec = args.work / f"{args.mine}-s{seed}-y0"
        if not (rec / f"run_{args.variant}" / "metrics.json").exists():
            print(f"{rec.name}: no {args.variant} run", file=sys.stderr)
            continue
        rows += diagnose(rec, args.variant, args.threshold, args.agree, cache, args.all)
    if args.after:
        for r in rows:
            m = json.loads((args.work / r["recording"] / f"run_{args.after}" / "metrics.json").read_text())
            got = [x for x in m["matches"] if x["truth_id"] == r["truth_id"]]
            r["after_normal_error_deg"] = got[0]["normal_error_deg"] if got else None
            r["after_whole_normal_error_deg"] = got[0].get("whole_normal_error_deg") if got else None
        print(
            "| recording | deposit | kind, size m | before: vs mean | path, RANSAC vs LSQ plane | cause "
            "| after: vs covered surface (vs mean) |"
        )
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            a, w = r["after_normal_error_deg"], r["after_whole_normal_error_deg"]
            after = "no match" if a is None else f"{a:.1f} ({w:.1f})"
            tilt = "-" if r["ransac_vs_tls_deg"] is None else f"{r['ransac_vs_tls_deg']:.1f}"
            print(
                f"| {r['recording'].split('-y')[0]} | {r['truth_id']} | {r['kind']}, {r['size_m'][0]:.2f} x "
                f"{r['size_m'][1]:.2f} | {r['normal_error_deg']:.1f} | {r['path']}, {tilt} | {r['cause']} | {after} |"
            )
        if args.out:
            args.out.write_text(json.dumps(rows, indent=1))
        print(f"saved {run.save(_figures(args, rows), directory=args.results)}")
        return
    cols = [
        "recording",
        "truth_id",
        "kind",
        "size_m",
        "normal_error_deg",
        "covered_normal_error_deg",
        "iou",
        "covered_fraction",
        "face_spread_deg",
        "gt_vs_seen_deg",
        "pred_vs_seen_deg",
        "path",
        "inlier_ratio",
        "flatness",
        "ransac_vs_seen_deg",
        "surface_vs_seen_deg",
        "ransac_vs_surface_deg",
        "ransac_vs_tls_deg",
        "cause",
    ]

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.2f}"
        if isinstance(v, list):
            return " x ".join(f"{x:.2f}" for x in v)
        return "-" if v is None else str(v)

    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(fmt(r[c]) for c in cols) + " |")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1))
    print(f"saved {run.save(_figures(args, rows), directory=args.results)}")


def _figures(args, rows: list[dict]) -> dict:
    return {
        "mine": args.mine,
        "seeds": args.seeds,
        "variant": args.variant,
        "after": args.after,
        "threshold_deg": args.threshold,
        "agree_deg": args.agree,
        "rows": rows,
    }


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
