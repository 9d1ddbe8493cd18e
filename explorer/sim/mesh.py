"""Drift network -> rough, closed triangle mesh, by marching cubes on an implicit function.

The free space is {F < 0} with F = max(profile(D, z) - wall_noise, floor_noise - z), where D is
the horizontal distance to the nearest centreline and `profile` the arched cross-section:
vertical walls up to wall_height, then a half-ellipse roof reaching drift_height. The union of
drifts is the minimum over drifts, and since every drift shares the profile it is the profile
of the minimum distance, so junctions come out watertight without any CSG.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from explorer.sim.config import SimConfig
from explorer.sim.noise import fbm


def arch_profile(d: np.ndarray, z: np.ndarray, half_width: float, wall_height: float, height: float) -> np.ndarray:
    """Signed-ish distance (metres, < 0 inside) of (lateral distance d, height z) to the arch."""
    rise = height - wall_height
    upper = half_width * (np.sqrt((d / half_width) ** 2 + ((z - wall_height) / rise) ** 2) - 1.0)
    return np.where(z <= wall_height, d - half_width, upper)


def _resample(poly: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / step)) + 1, 2)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, poly[:, 0]), np.interp(t, s, poly[:, 1])], axis=1)


def build_drift_mesh(
    config: SimConfig, drifts: list[np.ndarray], seed: int, tile_m: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes mesh of the network.

    Returns vertices (V, 3) float64 metres (world frame, floor near z = 0) and triangles (T, 3)
    int32. Wall displacement is a 5-octave fractal (wavelengths 4 m .. 0.25 m).

    tile_m: None grids the whole bounding box at once (the default small mine). Otherwise the
    plan is cut into square tiles of about tile_m metres that share their border voxel plane;
    only tiles within reach of a drift are meshed, so memory follows the drifts' length rather
    than the bounding box's area (a 1.2 km network spans ~600 x 60 m). Every voxel's value
    depends only on its global grid index, so neighbouring tiles agree on the shared plane and
    the union is watertight (seam vertices are duplicated, not merged).
    """
    from skimage.measure import marching_cubes

    h = config.voxel_m
    half_w = config.drift_width_m / 2.0
    margin = half_w + config.wall_roughness_m * 2 + 3 * h
    pts2d = np.vstack([_resample(p, h / 4.0) for p in drifts])
    lo = pts2d.min(axis=0) - margin
    hi = pts2d.max(axis=0) + margin
    nx, ny = (np.ceil((hi - lo) / h).astype(int) + 1).tolist()
    z0 = -0.3 - 3 * h
    nz = int(np.ceil((config.drift_height_m + config.wall_roughness_m * 2 + 0.3 + 3 * h - z0) / h)) + 1
    zs = z0 + h * np.arange(nz)
    tree = cKDTree(pts2d)
    if tile_m is None:
        spans = [((0, nx), (0, ny))]
    else:
        step = max(int(round(tile_m / h)), 8)
        spans = []
        for i0 in range(0, nx - 1, step):
            for j0 in range(0, ny - 1, step):
                i1, j1 = min(i0 + step, nx - 1) + 1, min(j0 + step, ny - 1) + 1
                centre = lo + h * np.array([(i0 + i1 - 1) / 2, (j0 + j1 - 1) / 2])
                reach = h * np.hypot(i1 - i0, j1 - j0) / 2 + margin
                if tree.query(centre, distance_upper_bound=reach)[0] < np.inf:
                    spans.append(((i0, i1), (j0, j1)))
    all_v, all_f, offset = [], [], 0
    for (i0, i1), (j0, j1) in spans:
        F = _field(config, tree, pts2d, lo, h, (i0, i1), (j0, j1), zs, margin, seed)
        if F.min() >= 0.0 or F.max() <= 0.0:
            continue  # no surface in this tile
        verts, faces, _, _ = marching_cubes(F, level=0.0, spacing=(h, h, h))
        all_v.append(verts + np.array([lo[0] + h * i0, lo[1] + h * j0, z0]))
        all_f.append(faces + offset)
        offset += verts.shape[0]
    return np.vstack(all_v).astype(np.float64), np.vstack(all_f).astype(np.int32)


def _field(
    config: SimConfig,
    tree: cKDTree,
    pts2d: np.ndarray,
    lo: np.ndarray,
    h: float,
    span_x: tuple[int, int],
    span_y: tuple[int, int],
    zs: np.ndarray,
    margin: float,
    seed: int,
) -> np.ndarray:
    """Implicit function F (nx, ny, nz) float32 on the voxel columns [i0, i1) x [j0, j1) of the
    global grid (origin lo, spacing h), < 0 in the free space."""
    half_w = config.drift_width_m / 2.0
    xs = lo[0] + h * np.arange(*span_x)
    ys = lo[1] + h * np.arange(*span_y)
    nx, ny, nz = xs.size, ys.size, zs.size
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    cols = np.stack([gx.ravel(), gy.ravel()], axis=1)
    dist, _ = tree.query(cols, distance_upper_bound=margin)
    near = np.isfinite(dist)
    F = np.full((nx * ny, nz), 1.0, dtype=np.float32)
    idx = np.flatnonzero(near)
    if idx.size == 0:
        return F.reshape(nx, ny, nz)
    d = dist[idx]
    # Evaluate in column blocks to bound memory of the noise temporaries.
    amp = config.wall_roughness_m
    famp = config.floor_roughness_m
    floor_noise = fbm(np.column_stack([cols[idx], np.zeros(idx.size)]), 0.5, 4, seed + 101)[:, None] * famp
    prof = arch_profile(d[:, None], zs[None, :], half_w, config.wall_height_m, config.drift_height_m)
    # Noise only matters where it can flip the sign: a shell of +-amplitude about the surface.
    shell = np.abs(prof) <= amp + 1e-6
    ci, zi = np.nonzero(shell)
    wall_noise = np.zeros_like(prof)
    block = 400000
    for b in range(0, ci.size, block):
        p3 = np.column_stack([cols[idx[ci[b : b + block]]], zs[zi[b : b + block]]])
        wall_noise[ci[b : b + block], zi[b : b + block]] = fbm(p3, 0.25, 5, seed, gain=0.55) * amp
    F[idx] = np.maximum(prof - wall_noise, floor_noise - zs[None, :]).astype(np.float32)
    return F.reshape(nx, ny, nz)
