"""PNG plots of the paper's Fig. 5 panels from `explorer.evaluate.Fig5Data` (I/O edge).

Uses matplotlib's Agg back end, so it runs headless.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from explorer.evaluate import Fig5Data


def plot_fig5(data: Fig5Data, out_dir: Path, dpi: int = 120) -> list[Path]:
    """Write confidence_histogram.png, condensation.png, polygon_area.png and
    inlier_ratio_vs_size.png into out_dir; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        paths.append(path)

    h = data.confidence
    edges = np.asarray(h["bin_edges"])
    centres = 0.5 * (edges[1:] + edges[:-1])
    width = edges[1] - edges[0]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.bar(centres, h["rock"], width=width, alpha=0.6, label="rock", color="tab:gray")
    ax.bar(centres, h["mineral"], width=width, alpha=0.6, label="mineral", color="tab:orange")
    ax.axvline(h["tau"], color="k", linestyle="--", label=f"tau = {h['tau']:.2f}")
    ax.set_yscale("log")
    ax.set_xlabel("confidence c")
    ax.set_ylabel("points")
    ax.set_title("(a) confidence of mineral vs rock points")
    ax.legend()
    save(fig, "confidence_histogram.png")

    c = data.condensation.as_arrays()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(c["frame"], c["raw_mineral_points"], label="raw mineral points")
    ax.plot(c["frame"], c["deposits"], label="persistent deposits")
    ax.plot(c["frame"], c["polygons"], label="polygons")
    ax.set_yscale("symlog")
    ax.set_xlabel("frame")
    ax.set_ylabel("count")
    ax.set_title("(b) condensation over time")
    ax.legend()
    save(fig, "condensation.png")

    fig, ax = plt.subplots(figsize=(5, 3.5))
    if data.polygon_area.size:
        ax.hist(data.polygon_area, bins=min(30, max(5, data.polygon_area.size)), color="tab:blue")
    ax.set_xlabel("polygon area (m$^2$)")
    ax.set_ylabel("polygons")
    ax.set_title("(c) polygon area distribution")
    save(fig, "polygon_area.png")

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.scatter(data.deposit_points, data.inlier_ratio, s=12)
    if data.deposit_points.size and data.deposit_points.min() > 0:
        ax.set_xscale("log")
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("deposit size (points)")
    ax.set_ylabel("RANSAC inlier ratio")
    ax.set_title("(d) inlier ratio vs deposit size")
    save(fig, "inlier_ratio_vs_size.png")
    return paths


MINERAL_COLOURS = {"iron": "tab:red", "magnesite": "tab:cyan"}


def plot_top_view(map_xyz: np.ndarray, bundle, plan, truth=(), out_path: Path = Path("top_view.png"), dpi: int = 130,
                  max_points: int = 200_000) -> Path:
    """Top view (x right, y up, world frame, metres) of the mine: map points from above
    (grey, darker = higher), the bundle's polygons filled by mineral, the ground-truth
    rectangles dashed (if given: objects with corners and mineral), each area's footprint box
    with its priority rank, and the Inspector's stand-off poses as arrows along the heading,
    numbered in visit order.

    map_xyz: (N, 3) float; bundle: schema HandoverBundle; plan: schema StandoffPlan."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon as PolygonPatch
    from matplotlib.patches import Rectangle

    pts = np.asarray(map_xyz, dtype=np.float64).reshape(-1, 3)
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(0).choice(len(pts), max_points, replace=False)]
    span = np.ptp(pts[:, :2], axis=0) if len(pts) else np.array([10.0, 10.0])
    aspect = float(np.clip(span[1] / max(span[0], 1e-6), 0.3, 2.0))
    fig, ax = plt.subplots(figsize=(11, max(4.0, 11 * aspect)))
    if len(pts):
        order = np.argsort(pts[:, 2])  # higher points drawn last: the roof hides the floor, as from above
        ax.scatter(pts[order, 0], pts[order, 1], c=pts[order, 2], cmap="Greys", s=0.5, alpha=0.6, linewidths=0, rasterized=True)
    for d in truth:
        c = np.asarray(d.corners)[:, :2]
        ax.add_patch(PolygonPatch(c, closed=True, fill=False, ls="--", lw=0.8, ec=MINERAL_COLOURS.get(d.mineral, "k")))
    for p in bundle.polygons:
        colour = MINERAL_COLOURS.get(p.mineral, "tab:purple")
        ax.add_patch(PolygonPatch(np.asarray(p.corners)[:, :2], closed=True, fc=colour, ec=colour, lw=2.0, alpha=0.9))
    for a in bundle.scene_graph.areas:
        c, e = np.asarray(a.centroid), np.maximum(np.asarray(a.extent), 0.5) + 1.0
        ax.add_patch(Rectangle((c[0] - e[0] / 2, c[1] - e[1] / 2), e[0], e[1], fill=False, ec="tab:green", lw=1.2))
        ax.annotate(f"area {a.area_id}: priority {a.priority_rank + 1}\n{len(a.deposit_ids)} deposits", (c[0] - e[0] / 2, c[1] + e[1] / 2),
                    fontsize=7, color="darkgreen", va="bottom")
    targets = sorted(plan.targets, key=lambda t: t.order)
    if targets:
        pos = np.array([t.position for t in targets])
        head = np.array([t.heading for t in targets])
        ax.plot(pos[:, 0], pos[:, 1], "-", color="tab:blue", lw=0.7, alpha=0.6, label="Inspector tour")
        ax.quiver(pos[:, 0], pos[:, 1], head[:, 0], head[:, 1], color="tab:blue", angles="xy", scale_units="xy", scale=1.2, width=0.003,
                  label="stand-off pose (heading)")
        for t, p in zip(targets, pos, strict=True):
            ax.annotate(str(t.order), p[:2], fontsize=6, color="navy", xytext=(2, 2), textcoords="offset points")
    handles = [PolygonPatch(np.zeros((3, 2)), fc=c, ec="k", label=f"{m} polygon") for m, c in MINERAL_COLOURS.items()]
    handles.append(PolygonPatch(np.zeros((3, 2)), fill=False, ls="--", ec="k", label="ground truth"))
    ax.legend(handles=handles + ax.get_legend_handles_labels()[0], loc="best", fontsize=7)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Top view: {len(bundle.polygons)} polygons, {len(bundle.scene_graph.areas)} areas, {len(targets)} stand-off poses (bundle v{bundle.bundle_version})")
    fig.tight_layout()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=dpi)
    plt.close(fig)
    return out_path
