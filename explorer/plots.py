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


def plot_top_view(
    map_xyz: np.ndarray,
    bundle,
    plan,
    truth=(),
    out_path: Path = Path("top_view.png"),
    dpi: int = 130,
    max_points: int = 200_000,
) -> Path:
    """Top view (x right, y up, world frame, metres) of the mine, whole and zoomed onto the
    deposits: map points from above (grey, darker = higher), the bundle's polygons by mineral,
    the ground-truth rectangles dashed (if given: objects with corners and mineral), each area's
    footprint box with its priority rank, and the Inspector's stand-off poses as arrows along
    the heading, numbered in visit order.

    map_xyz: (N, 3) float; bundle: schema HandoverBundle; plan: schema StandoffPlan."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = np.asarray(map_xyz, dtype=np.float64).reshape(-1, 3)
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(0).choice(len(pts), max_points, replace=False)]
    pts = pts[np.argsort(pts[:, 2])]  # higher points drawn last: the roof hides the floor, as from above
    targets = sorted(plan.targets, key=lambda t: t.order)
    focus = [np.asarray(p.corners)[:, :2] for p in bundle.polygons] + [np.asarray(d.corners)[:, :2] for d in truth]
    focus += [np.asarray([t.position[:2] for t in targets])] if targets else []
    fig, axes = plt.subplots(2, 1, figsize=(11, 9.5), gridspec_kw={"height_ratios": [1, 1.4]})
    _top_view_axes(axes[0], pts, bundle, targets, truth, labels=False, point_size=0.3)
    axes[0].set_title(
        f"Top view: {len(bundle.polygons)} polygons, {len(bundle.scene_graph.areas)} areas, "
        f"{len(targets)} stand-off poses (bundle v{bundle.bundle_version})"
    )
    _top_view_axes(axes[1], pts, bundle, targets, truth, labels=True, point_size=1.0)
    if focus:
        lo, hi = np.concatenate(focus).min(0) - 2.0, np.concatenate(focus).max(0) + 2.0
        axes[1].set_xlim(lo[0], hi[0])
        axes[1].set_ylim(lo[1], hi[1])
        axes[0].add_patch(matplotlib.patches.Rectangle(lo, *(hi - lo), fill=False, ec="k", ls=":", lw=0.8))
    axes[1].set_title("zoom on the deposits: areas (priority 1 = inspect first), poses in visit order")
    fig.tight_layout()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=dpi)
    plt.close(fig)
    return out_path


def _top_view_axes(ax, pts: np.ndarray, bundle, targets, truth, labels: bool, point_size: float) -> None:
    from matplotlib.patches import Polygon as PolygonPatch
    from matplotlib.patches import Rectangle

    if len(pts):
        ax.scatter(
            pts[:, 0],
            pts[:, 1],
            c=pts[:, 2],
            cmap="Greys",
            vmin=pts[:, 2].min() - 2.0,
            s=point_size,
            alpha=0.35,
            linewidths=0,
            rasterized=True,
        )
    for d in truth:
        ax.add_patch(
            PolygonPatch(
                np.asarray(d.corners)[:, :2],
                closed=True,
                fill=False,
                ls="--",
                lw=0.9,
                ec=MINERAL_COLOURS.get(d.mineral, "k"),
            )
        )
    for p in bundle.polygons:
        colour = MINERAL_COLOURS.get(p.mineral, "tab:purple")
        ax.add_patch(PolygonPatch(np.asarray(p.corners)[:, :2], closed=True, fc=colour, ec=colour, lw=2.0, alpha=0.9))
    for a in bundle.scene_graph.areas:
        c, e = np.asarray(a.centroid), np.maximum(np.asarray(a.extent), 0.5) + 1.0
        ax.add_patch(Rectangle((c[0] - e[0] / 2, c[1] - e[1] / 2), e[0], e[1], fill=False, ec="tab:green", lw=1.2))
        if labels:
            ax.annotate(
                f"area {a.area_id}: priority {a.priority_rank + 1}, {len(a.deposit_ids)} deposits",
                (c[0] - e[0] / 2, c[1] + e[1] / 2),
                fontsize=8,
                color="darkgreen",
                va="bottom",
                xytext=(0, 2),
                textcoords="offset points",
            )
    if targets:
        pos = np.array([t.position for t in targets])
        head = np.array([t.heading for t in targets])
        ax.plot(pos[:, 0], pos[:, 1], "-", color="tab:blue", lw=0.8, alpha=0.7, label="Inspector tour")
        ax.quiver(
            pos[:, 0],
            pos[:, 1],
            head[:, 0],
            head[:, 1],
            color="tab:blue",
            angles="xy",
            scale_units="xy",
            scale=1.2,
            width=0.003,
            label="stand-off pose (heading)",
        )
        if labels:
            for t, p in zip(targets, pos, strict=True):
                ax.annotate(str(t.order), p[:2], fontsize=7, color="navy", xytext=(3, 3), textcoords="offset points")
    if labels:
        handles = [
            PolygonPatch(np.zeros((3, 2)), fc=c, ec="k", label=f"{m} polygon") for m, c in MINERAL_COLOURS.items()
        ]
        handles.append(PolygonPatch(np.zeros((3, 2)), fill=False, ls="--", ec="k", label="ground truth"))
        ax.legend(handles=handles + ax.get_legend_handles_labels()[0], loc="best", fontsize=7)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
