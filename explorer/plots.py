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
