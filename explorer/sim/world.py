"""A simulated mine: triangle mesh + raycasting scene + drivable route + wall deposits.

`World` answers the questions the sensors ask: where does a ray hit (`cast`), is a segment
blocked (`occluded`), which deposit owns a surface point (`deposit_ids`) and what is its albedo
(`albedo`). Ground truth geometry of each deposit is measured on dense samples of the same
surface with the same lookup (`deposit_surface`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from explorer.sim.deposits import Deposit, random_deposit
from explorer.sim.noise import _hash01, fbm, value_noise
from explorer.sim.trajectory import Route

ROCK_RGB = np.array([0.36, 0.335, 0.30])
IRON_RGB = np.array([0.30, 0.105, 0.06])
MAGNESITE_RGB = np.array([0.90, 0.89, 0.85])
SHARED = -2  # tri_deposit of a triangle that more than one deposit may cover (World._shared_triangles)


class WorldError(ValueError):
    """The mesh or its route cannot be used as a world."""


@dataclass
class Hits:
    """Ray hits. t: (N,) metres (inf = miss); prim: (N,) int64 triangle index (-1 = miss);
    normal: (N, 3) unit, facing the ray origin; points: (N, 3) world metres (NaN = miss)."""

    t: np.ndarray
    prim: np.ndarray
    normal: np.ndarray
    points: np.ndarray
    uv: np.ndarray  # (N, 2) barycentric coordinates of the hit in its triangle
    attr: np.ndarray  # (N, 3) interpolated surface attributes (tone, mottle, shade), for `albedo`

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.t)


class World:
    def __init__(self, name: str, vertices: np.ndarray, triangles: np.ndarray, route: Route, seed: int):
        self.name = name
        self.seed = seed
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.triangles = np.asarray(triangles, dtype=np.int32)
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3 or self.triangles.shape[0] == 0:
            raise WorldError(f"world {name!r}: needs a non-empty (T, 3) triangle array, got {self.triangles.shape}")
        self.route = route
        legacy = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices), o3d.utility.Vector3iVector(self.triangles)
        )
        legacy.compute_vertex_normals()
        self.vertex_normals = np.asarray(legacy.vertex_normals).astype(np.float32)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(self.vertices.astype(np.float32)), o3d.core.Tensor(self.triangles.astype(np.uint32))
        )
        tri = self.vertices[self.triangles]
        self.tri_centroids = tri.mean(axis=1)
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.tri_areas = 0.5 * np.linalg.norm(cross, axis=1)
        self.tri_normals = cross / np.maximum(2 * self.tri_areas[:, None], 1e-12)
        self._tri_tree = cKDTree(self.tri_centroids)
        # Texture lives on the vertices (about 10 cm apart) and is interpolated at each hit;
        # only the fine grain is evaluated per hit, so shading does not pay for fractal noise.
        self.vertex_tone = fbm(self.vertices, 0.6, 3, seed + 401).astype(np.float32)
        self.vertex_mottle = value_noise(self.vertices, 3.0, seed + 601).astype(np.float32)
        # Floors are dust- and mud-covered: darker than the walls.
        self.vertex_shade = np.where(np.abs(self.vertex_normals[:, 2]) > 0.75, 0.72, 1.0).astype(np.float32)
        # Blast-scarred rock: a bumpy shading normal at the vertex scale, on top of the
        # geometric roughness, so that the headlight reveals texture.
        bump = np.stack([value_noise(self.vertices, 4.0, seed + 801 + k) for k in range(3)], axis=1)
        amp = np.where(self.vertex_shade < 1.0, 0.08, 0.3).astype(np.float32)[:, None]  # floors are smoother
        vn = self.vertex_normals + amp * bump.astype(np.float32)
        self.vertex_normals = (vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-9)).astype(np.float32)
        self.vertex_attr = np.stack([self.vertex_tone, self.vertex_mottle, self.vertex_shade], axis=1)
        self._max_tri_radius = float(np.linalg.norm(tri - self.tri_centroids[:, None, :], axis=2).max())
        self.deposits: list[Deposit] = []
        self._minerals = np.zeros(1, dtype=np.int8)
        self.tri_deposit = np.full(self.triangles.shape[0], -1, dtype=np.int64)
        self._shared_triangles: dict[int, np.ndarray] = {}  # deposit index -> sorted SHARED triangles it may cover

    # ---- geometry queries -------------------------------------------------------------
    def _corner_table(self) -> np.ndarray:
        """(T, 3, 6) float32: per triangle corner, the shading normal (3) and surface attributes
        (3) of its vertex, so a hit gathers everything it interpolates in one indexing. Rebuilt
        when `vertex_normals` or `vertex_attr` is replaced (tests swap in flat normals)."""
        key = (id(self.vertex_normals), id(self.vertex_attr))
        if getattr(self, "_corner_key", None) != key:
            per_vertex = np.concatenate([self.vertex_normals, self.vertex_attr], axis=1).astype(np.float32)
            self._corner = np.ascontiguousarray(per_vertex[self.triangles])
            self._corner_key = key
        return self._corner

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Rays (N, 3) origins and unit directions in world -> first hits."""
        d = np.asarray(directions, dtype=np.float32)
        rays = np.empty((d.shape[0], 6), dtype=np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = d
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t32 = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        uv = ans["primitive_uvs"].numpy()
        valid = np.isfinite(t32)
        all_hit = bool(valid.all())  # inside a closed mine every ray hits: no compaction
        vi = slice(None) if all_hit else np.flatnonzero(valid)
        if not all_hit:
            prim[~valid] = -1
        corner = self._corner_table()[prim[vi]]  # (M, 3, 6)
        u, v = uv[vi, 0:1], uv[vi, 1:2]
        w0 = 1 - u - v
        interp = w0 * corner[:, 0] + u * corner[:, 1] + v * corner[:, 2]  # (M, 6)
        n = interp[:, :3]
        dv = d[vi]
        nx, ny, nz = n[:, 0], n[:, 1], n[:, 2]
        norm = np.sqrt(nx * nx + ny * ny + nz * nz)
        # One scale per hit: 1 / |n|, negated where the normal faces away from the ray.
        scale = np.where(nx * dv[:, 0] + ny * dv[:, 1] + nz * dv[:, 2] > 0, np.float32(-1), np.float32(1)) / np.maximum(
            norm, np.float32(1e-12)
        )
        n = n * scale[:, None]
        # Hit points in float64: world coordinates reach ~1 km, where float32 keeps ~0.1 mm.
        if all_hit:
            normal, attr = n, np.ascontiguousarray(interp[:, 3:])
            pts = t32.astype(np.float64)[:, None] * dv
            pts += np.asarray(origins, dtype=np.float32).astype(np.float64)
        else:
            normal = np.zeros((t32.size, 3), dtype=np.float32)
            attr = np.zeros((t32.size, 3), dtype=np.float32)
            normal[vi], attr[vi] = n, interp[:, 3:]
            pts = np.full((t32.size, 3), np.nan)
            o = np.broadcast_to(np.asarray(origins, dtype=np.float32), d.shape)
            pts[vi] = o[vi].astype(np.float64) + t32[vi, None].astype(np.float64) * dv
        return Hits(t=t32.astype(np.float64), prim=prim, normal=normal, points=pts, uv=uv, attr=attr)

    def occluded(self, origins: np.ndarray, directions: np.ndarray, tfar: np.ndarray) -> np.ndarray:
        """(N,) bool: something lies on origin + t * direction for 0 < t < tfar."""
        rays = np.empty((np.shape(directions)[0], 6), dtype=np.float32)
        rays[:, :3] = origins
        # Open3D takes a scalar tfar; rays are rescaled so that tfar = 1 for every ray.
        np.multiply(directions, np.asarray(tfar, dtype=np.float32)[:, None], out=rays[:, 3:], casting="unsafe")
        occ = self.scene.test_occlusions(o3d.core.Tensor(rays), tnear=1e-4, tfar=1.0)
        return occ.numpy().astype(bool)

    # ---- deposits ---------------------------------------------------------------------
    def set_deposits(self, deposits: list[Deposit]) -> None:
        """Install deposits and index which triangles may carry each (ids must be 1..N)."""
        self.deposits = list(deposits)
        if sorted(d.id for d in self.deposits) != list(range(1, len(self.deposits) + 1)):
            raise ValueError("deposit ids must be 1..N")
        # id -> mineral code (0 rock, 1 iron, 2 magnesite) for vectorised shading.
        self._minerals = np.zeros(len(self.deposits) + 1, dtype=np.int8)
        for d in self.deposits:
            self._minerals[d.id] = 1 if d.mineral == "iron" else 2
        # A large triangle (a flat face of a real mesh) may carry two deposits side by side: such
        # a triangle is marked SHARED and each of its deposits keeps it in its own list. Before,
        # the deposit installed last owned it, and the other's part on it rendered as rock while
        # its ground truth (sampled from the shape) kept it: on GM-KUM, 10 of the 13 seeds 0-2 and
        # 20-29 had such a deposit, up to 73 % of its area (seed 21's deposit 6).
        self.tri_deposit[:] = -1
        self._shared_triangles = {}
        candidates = []
        for dep in self.deposits:
            cand = np.asarray(
                self._tri_tree.query_ball_point(dep.center, dep.bound_radius + self._max_tri_radius), dtype=np.int64
            )
            keep = np.abs((self.tri_centroids[cand] - dep.center) @ dep.normal) <= dep.depth_tol + self._max_tri_radius
            candidates.append(cand[keep])
        claims = np.bincount(np.concatenate(candidates or [np.zeros(0, np.int64)]), minlength=self.triangles.shape[0])
        for index, tris in enumerate(candidates):
            alone = tris[claims[tris] == 1]
            self.tri_deposit[alone] = index
            shared = np.sort(tris[claims[tris] > 1])
            if shared.size:
                self._shared_triangles[index] = shared
        self.tri_deposit[claims > 1] = SHARED

    def deposit_ids(self, points: np.ndarray, prim: np.ndarray) -> np.ndarray:
        """Surface points (N, 3) with their triangle indices (N,) -> deposit ids (N,) int32, 0 = rock."""
        out = np.zeros(points.shape[0], dtype=np.int32)
        ok = prim >= 0
        cand = np.full(points.shape[0], -1, dtype=np.int64)
        cand[ok] = self.tri_deposit[prim[ok]]
        for index in np.unique(cand[cand >= 0]):
            sel = np.flatnonzero(cand == index)
            dep = self.deposits[index]
            out[sel[dep.contains(points[sel])]] = dep.id
        on_shared = np.flatnonzero(cand == SHARED)
        for index, tris in self._shared_triangles.items() if on_shared.size else ():
            sel = on_shared[np.isin(prim[on_shared], tris)]
            sel = sel[out[sel] == 0]  # deposits do not overlap: the first that contains a point has it
            out[sel[self.deposits[index].contains(points[sel])]] = self.deposits[index].id
        return out

    def albedo(self, points: np.ndarray, ids: np.ndarray, attr: np.ndarray) -> np.ndarray:
        """Diffuse RGB albedo (N, 3) float32 in [0, 1] of surface hits: points (N, 3) world
        metres, deposit ids (N,) and the hits' interpolated attributes (N, 3) from `cast`."""
        n = points.shape[0]
        if n == 0:
            return np.empty((0, 3), dtype=np.float32)
        f32 = np.float32
        attr = np.asarray(attr, dtype=np.float32)
        tone, mottle, shade = attr[:, 0], attr[:, 1], attr[:, 2]
        # Grain: one hash per 1.5 cm cell, no interpolation (crystals are sharp-edged).
        cell = np.floor(points * (1.0 / 0.015)).astype(np.int64)
        grain = (_hash01(cell[:, 0], cell[:, 1], cell[:, 2], self.seed + 501) * 2.0 - 1.0).astype(np.float32)
        # Rock everywhere first (nearly every pixel is rock), then the few deposit hits overwrite.
        strata = np.sin(points[:, 2].astype(np.float32) * f32(3.1) + f32(2.0) * tone)
        f = (f32(1.0) + f32(0.32) * tone + f32(0.10) * strata + f32(0.12) * mottle + f32(0.12) * grain) * shade
        out = np.empty((n, 3), dtype=np.float32)
        rock = ROCK_RGB.astype(np.float32)
        out[:, 0] = f * (f32(1.0) + f32(0.05) * tone) * rock[0]
        out[:, 1] = f * rock[1]
        out[:, 2] = f * (f32(1.0) - f32(0.06) * tone) * rock[2]
        if self.deposits:
            on = np.flatnonzero(ids != 0)
            if on.size:
                kind = self._minerals[ids[on]]
                iron, mag = on[kind == 1], on[kind == 2]
                out[iron] = IRON_RGB[None, :] * (1.0 + 0.18 * mottle[iron] + 0.08 * grain[iron])[:, None]
                out[mag] = MAGNESITE_RGB[None, :] * (1.0 - 0.06 * np.abs(mottle[mag]) + 0.03 * grain[mag])[:, None]
        return np.clip(out, 0.0, 1.0, out=out)

    def specular(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-point Blinn-Phong (strength, exponent), (N,) float32 each: damp rock is slightly
        glossy, magnesite more."""
        ks = np.full(ids.shape[0], 0.06, dtype=np.float32)
        ex = np.full(ids.shape[0], 18.0, dtype=np.float32)
        if self.deposits:
            on = np.flatnonzero(ids != 0)
            kind = self._minerals[ids[on]]
            ks[on[kind == 2]], ex[on[kind == 2]] = 0.18, 30.0
            ks[on[kind == 1]], ex[on[kind == 1]] = 0.12, 40.0
        return ks, ex

    def deposit_surface(
        self, dep: Deposit, rng: np.random.Generator, spacing: float = 0.015, return_triangles: bool = False
    ):
        """Uniform samples of the deposit's surface: points (M, 3) world metres and its area m^2
        (Monte Carlo over the candidate triangles, about one sample per spacing^2); with
        `return_triangles` also the (M,) int64 mesh triangle of each sample and its (M,) area
        weight, m^2 (they sum to the area)."""
        cand = np.asarray(
            self._tri_tree.query_ball_point(dep.center, dep.bound_radius + self._max_tri_radius), dtype=np.int64
        )
        if cand.size == 0:
            return (
                (np.zeros((0, 3)), 0.0, np.zeros(0, np.int64), np.zeros(0))
                if return_triangles
                else (np.zeros((0, 3)), 0.0)
            )
        areas = self.tri_areas[cand]
        counts = np.maximum(np.ceil(areas / spacing**2).astype(np.int64), 1)
        tri_idx = np.repeat(cand, counts)
        r1 = np.sqrt(rng.random(tri_idx.size))
        r2 = rng.random(tri_idx.size)
        tri = self.vertices[self.triangles[tri_idx]]
        pts = (1 - r1)[:, None] * tri[:, 0] + (r1 * (1 - r2))[:, None] * tri[:, 1] + (r1 * r2)[:, None] * tri[:, 2]
        inside = dep.contains(pts)
        weight = np.repeat(areas / counts, counts)
        if return_triangles:
            return pts[inside], float(weight[inside].sum()), tri_idx[inside], weight[inside]
        return pts[inside], float(weight[inside].sum())


def place_deposits(
    world: World,
    s_range: tuple[float, float] | list[tuple[float, float]],
    camera_poses: np.ndarray,
    camera,
    config,
    rng: np.random.Generator,
    up: np.ndarray | None = None,
    tries: int = 3,
) -> list[Deposit]:
    """Deposits on the walls beside the driven part of the route.

    Candidates are spread along arc lengths s_range (+4 m ahead, which the camera sees at the
    end), except where the route drives again through a drift it drove before (a loop); each is
    the wall hit of a sideways ray at a random height. A candidate is kept when it
    overlaps no other, covers at least 40 % of its nominal area on the real wall (junction
    openings and corners reject it), and some camera pose (T_world_camera, (F, 4, 4)) sees its
    centre unoccluded within `deposit_max_view_m`. Ids are 1..N in route order.

    s_range may be a list of (start, end) arc lengths (a fleet: one per robot's part of the
    route), placed one after another from the same random stream; a single range places exactly
    what it always did.
    """
    ranges_s = [s_range] if isinstance(s_range, tuple) else list(s_range)
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=np.float64)
    accepted: list[Deposit] = []
    for one in ranges_s:
        _place_along(world, one, camera_poses, camera, config, rng, up, tries, accepted)
    for k, dep in enumerate(accepted, start=1):
        dep.id = k
    return accepted


def _place_along(world, s_range, camera_poses, camera, config, rng, up, tries, accepted: list[Deposit]) -> None:
    """Appends to `accepted` the deposits of one range of arc lengths (see place_deposits)."""
    route = world.route
    # The camera looks ahead: a deposit beside the start is never in view, one up to ~6 m
    # beyond the end of the drive is.
    s0 = max(s_range[0] + 2.5, 0.5)
    s1 = min(s_range[1] + 6.0, route.length - 0.5)
    if s1 <= s0:
        return
    n_cand = max(int(np.ceil((s1 - s0) / 10.0 * config.deposits_per_10m)), 1)
    base = np.linspace(s0, s1, n_cand + 2)[1:-1]
    jitter = rng.uniform(-0.35, 0.35, size=n_cand) * (s1 - s0) / (n_cand + 1)
    ranges = {
        "vein_length_m": config.vein_length_m,
        "vein_width_m": config.vein_width_m,
        "patch_size_m": config.patch_size_m,
    }
    cam_R = camera_poses[:, :3, :3]
    cam_t = camera_poses[:, :3, 3]
    route_tree = cKDTree(route.xyz[:, :2])
    for s in np.sort(base + jitter):
        if _revisited(route, route_tree, s, config.drift_width_m):
            continue  # a second pass through a drift: its walls already got their deposits
        for _ in range(tries):
            dep = _candidate(world, s, accepted, cam_R, cam_t, camera, config, rng, up, ranges)
            if dep is not None:
                accepted.append(dep)
                break


def _revisited(route, route_tree: cKDTree, s: float, width: float) -> bool:
    """True when the route at arc length s runs through a drift it drove earlier (closer
    than `width` to a route point at least 3 widths of arc length before s, in plan view)."""
    here = route.at(np.array([s]))[0, :2]
    near = np.asarray(route_tree.query_ball_point(here, width), dtype=np.int64)
    return bool(near.size and (route.s[near] < s - 3 * width).any())


def _candidate(world, s, accepted, cam_R, cam_t, camera, config, rng, up, ranges):
    """One random deposit at arc length s, or None when it fails a placement rule."""
    route = world.route
    mineral = "iron" if rng.random() < config.iron_fraction else "magnesite"
    side = 1.0 if rng.random() < 0.5 else -1.0
    if mineral == "iron":
        height = rng.uniform(0.8, min(2.0, config.wall_height_m))
    else:
        height = rng.uniform(0.6, min(2.0, config.wall_height_m))
    tang = route.tangent(np.array([s]))[0]
    left = np.cross(up, tang)
    left /= np.linalg.norm(left)
    origin = route.at(np.array([s]))[0] + up * height
    hit = world.cast(origin[None, :], (side * left)[None, :])
    if not hit.valid[0] or not (0.6 <= hit.t[0] <= config.drift_width_m * 1.5):
        return None
    centre = hit.points[0]
    near = world._tri_tree.query_ball_point(centre, 0.4)
    n = world.tri_normals[near].mean(axis=0) if near else hit.normal[0]
    n = n / max(np.linalg.norm(n), 1e-9)
    if n @ (-side * left) < 0:
        n = -n
    if abs(n @ up) > 0.5:  # a floor or roof hit: not a wall
        return None
    ranges["max_dip"] = float(np.arcsin(np.clip((height - 0.35) / (config.vein_length_m[1] / 2), 0.0, 1.0)))
    dep = random_deposit(rng, mineral, centre, n, up, tang, ranges)
    if mineral == "iron":
        # Keep the whole vein between floor and roof: shorten it if its dip would leave the wall.
        vert = abs(dep.t1 @ up) * dep.length / 2
        room = min(height - 0.3, config.wall_height_m + 0.6 - height)
        if vert > room:
            dep.length = max(config.vein_length_m[0], 2 * room / max(abs(dep.t1 @ up), 1e-6))
            if abs(dep.t1 @ up) * dep.length / 2 > room:
                return None
    else:
        dep.radius = min(dep.radius, max((height - 0.3) / 1.5, 0.15))
    if any(np.linalg.norm(dep.center - o.center) < dep.bound_radius + o.bound_radius + 0.15 for o in accepted):
        return None
    if not camera_sees(world, dep, cam_R, cam_t, camera, config.deposit_max_view_m):
        return None
    nominal = dep.length * dep.width if mineral == "iron" else np.pi * dep.radius**2 * dep.aspect
    _, area = world.deposit_surface(dep, np.random.default_rng([world.seed, 99, len(accepted)]), spacing=0.03)
    if area < 0.4 * nominal:
        return None
    return dep


def camera_sees(world: World, dep: Deposit, cam_R: np.ndarray, cam_t: np.ndarray, camera, max_view: float) -> bool:
    """Some camera pose sees the deposit centre: in front, inside the image, close, unoccluded."""
    rel = dep.center[None, :] - cam_t
    dist = np.linalg.norm(rel, axis=1)
    pc = np.einsum("fji,fj->fi", cam_R, rel)  # R^T (c - t): centre in each camera frame
    uv, front = camera.project(pc)
    ok = front & (dist < max_view) & (dist > 0.5)
    ok &= (uv[:, 0] > 8) & (uv[:, 0] < camera.width - 8) & (uv[:, 1] > 8) & (uv[:, 1] < camera.height - 8)
    # The view must not be at grazing incidence: a wall seen edge-on shows no deposit.
    ok &= (-(rel / np.maximum(dist[:, None], 1e-9)) @ dep.normal) > 0.25
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return False
    d = rel[idx] / dist[idx, None]
    blocked = world.occluded(cam_t[idx], d, dist[idx] - 0.05)
    return bool((~blocked).any())
