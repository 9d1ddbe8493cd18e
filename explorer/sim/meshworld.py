"""Worlds from mine meshes (STL / OBJ / PLY, metres, z up), e.g. the real GM-KUM mine.

The drivable route is found from the mesh alone:
1. a 2D grid of vertical rays from below the mesh; the first entry/exit pair of each column is
   the floor and the roof above it (`list_intersections`);
2. a cell is drivable when the floor faces up (|n_z| > 0.8) and the headroom exceeds
   `min_headroom_m`; cells closer than `clearance_m` to non-drivable ones are dropped;
3. the skeleton of the drivable area (skimage), its largest connected piece as a graph, and its
   longest shortest path (two Dijkstra sweeps) is the route, lifted onto the floor heights.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from explorer.sim.config import SimConfig
from explorer.sim.trajectory import Route
from explorer.sim.world import World, WorldError


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and triangles (T, 3) int32 with duplicate vertices merged (STL
    stores three per face; merged vertices give smooth shading normals)."""
    path = Path(path)
    if not path.exists():
        raise WorldError(f"mesh {path} does not exist")
    if path.suffix.lower() not in (".stl", ".obj", ".ply", ".off", ".glb", ".gltf"):
        raise WorldError(f"mesh {path}: unsupported extension {path.suffix!r} (use STL, OBJ or PLY)")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise WorldError(f"mesh {path} has no triangles")
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices, dtype=np.float64).copy(), np.asarray(mesh.triangles, dtype=np.int32).copy()


def floor_map(
    vertices: np.ndarray, triangles: np.ndarray, cell_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per grid column: floor z (nx, ny; NaN if none), headroom (m), |n_z| of the floor, and the
    grid origin (2,). Column centres are origin + cell_m * (i, j)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    xs = np.arange(lo[0] + cell_m / 2, hi[0], cell_m)
    ys = np.arange(lo[1] + cell_m / 2, hi[1], cell_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    n = gx.size
    rays = np.zeros((n, 6), dtype=np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2] = gx.ravel(), gy.ravel(), lo[2] - 1.0
    rays[:, 5] = 1.0
    ans = scene.list_intersections(o3d.core.Tensor(rays))
    splits = ans["ray_splits"].numpy()
    t = ans["t_hit"].numpy()
    prim = ans["primitive_ids"].numpy()
    counts = np.diff(splits)
    floor = np.full(n, np.nan)
    head = np.zeros(n)
    nz = np.zeros(n)
    tri = vertices[triangles]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    has = np.flatnonzero(counts >= 2)
    for i in has:  # per column, hits are few; order them once
        s = splits[i]
        order = np.argsort(t[s : s + counts[i]])
        t0, t1 = t[s + order[0]], t[s + order[1]]
        floor[i] = lo[2] - 1.0 + t0
        head[i] = t1 - t0
        nz[i] = abs(normals[prim[s + order[0]], 2])
    shape = gx.shape
    return floor.reshape(shape), head.reshape(shape), nz.reshape(shape), np.array([xs[0], ys[0]])


def longest_skeleton_path(mask: np.ndarray) -> np.ndarray:
    """Longest shortest path (K, 2) int cell indices through the skeleton of a boolean mask."""
    from skimage.morphology import skeletonize

    skel = skeletonize(mask)
    cells = np.argwhere(skel)
    if cells.shape[0] < 2:
        raise WorldError("no drivable skeleton found in the mesh")
    index = -np.ones(mask.shape, dtype=np.int64)
    index[cells[:, 0], cells[:, 1]] = np.arange(cells.shape[0])
    rows, cols, w = [], [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if dx == 0 and dy == 0:
                continue
            nb = cells + [dx, dy]
            ok = (nb[:, 0] >= 0) & (nb[:, 0] < mask.shape[0]) & (nb[:, 1] >= 0) & (nb[:, 1] < mask.shape[1])
            j = np.full(cells.shape[0], -1)
            j[ok] = index[nb[ok, 0], nb[ok, 1]]
            good = j >= 0
            rows.append(np.flatnonzero(good))
            cols.append(j[good])
            w.append(np.full(good.sum(), np.hypot(dx, dy)))
    graph = coo_matrix(
        (np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(cells.shape[0],) * 2
    ).tocsr()
    _, comp = connected_components(graph, directed=False)
    big = np.argmax(np.bincount(comp))
    start = int(np.flatnonzero(comp == big)[0])
    d0 = dijkstra(graph, indices=start)
    a = int(np.nanargmax(np.where(np.isfinite(d0), d0, -1)))
    da, pred = dijkstra(graph, indices=a, return_predecessors=True)
    b = int(np.nanargmax(np.where(np.isfinite(da), da, -1)))
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    return cells[path[::-1]]


def load_mesh_world(
    path: Path, config: SimConfig, cell_m: float = 0.25, min_headroom_m: float = 2.0, clearance_m: float = 1.0
) -> World:
    """World of a mine mesh with an automatically found route (see the module docstring)."""
    verts, tris = read_mesh(path)
    floor, head, nz, origin = floor_map(verts, tris, cell_m)
    drivable = np.isfinite(floor) & (head >= min_headroom_m) & (nz > 0.8)
    drivable = ndimage.binary_opening(drivable, iterations=1)
    clear = ndimage.distance_transform_edt(drivable) * cell_m
    mask = clear >= clearance_m
    if mask.sum() < 20:
        raise WorldError(
            f"{path}: no floor with {min_headroom_m} m headroom and {clearance_m} m clearance (is it metres, z up?)"
        )
    cells = longest_skeleton_path(mask)
    # Floor heights along the path, filled where the grid has none, then lifted 0 m (base_link on the floor).
    f = floor.copy()
    nan = ~np.isfinite(f)
    if nan.any():
        idx = ndimage.distance_transform_edt(nan, return_distances=False, return_indices=True)
        f = f[tuple(idx)]
    xyz = np.column_stack(
        [origin[0] + cell_m * cells[:, 0], origin[1] + cell_m * cells[:, 1], f[cells[:, 0], cells[:, 1]]]
    )
    route = Route.from_polyline(xyz, smooth_m=1.0)
    if route.length < 5.0:
        raise WorldError(f"{path}: the longest drivable path is only {route.length:.1f} m")
    name = "gm-kum" if Path(path).stem.upper() == "GM-KUM" else Path(path).stem
    world = World(name, verts, tris, route, config.seed)
    world.drivable = mask
    return world
