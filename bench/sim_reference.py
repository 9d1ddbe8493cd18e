"""The camera renderer as it was before the speed-up (commit 4a94224), kept callable so that
bench/sim.py measures old and new side by side in one run and reports how far their images
differ. Not used by the simulator itself.

`reference_render(world, camera, config, T_world_camera, light_pos, light_axis, rng)` is the
old `CameraRenderer.render`, with the old `World.cast`, `World.occluded`, `World.albedo` and
`World.specular` inlined as the functions below (same arithmetic, float64 where it was).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from explorer.sim.noise import _hash01
from explorer.sim.sensors import CameraRender
from explorer.sim.world import IRON_RGB, MAGNESITE_RGB, ROCK_RGB, Hits


def reference_cast(world, origins: np.ndarray, directions: np.ndarray) -> Hits:
    d = np.asarray(directions, dtype=np.float32)
    o = np.broadcast_to(np.asarray(origins, dtype=np.float32), d.shape)
    ans = world.scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(np.concatenate([o, d], axis=1))))
    t = ans["t_hit"].numpy()
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    valid = np.isfinite(t)
    prim[~valid] = -1
    uv = ans["primitive_uvs"].numpy()
    normal = np.zeros((t.size, 3), dtype=np.float32)
    vi = np.flatnonzero(valid)
    tv = world.triangles[prim[vi]]
    u, v = uv[vi, 0:1], uv[vi, 1:2]
    w0 = 1 - u - v
    vn = world.vertex_normals
    n = w0 * vn[tv[:, 0]] + u * vn[tv[:, 1]] + v * vn[tv[:, 2]]
    va = world.vertex_attr
    attr = np.zeros((t.size, 3), dtype=np.float32)
    attr[vi] = w0 * va[tv[:, 0]] + u * va[tv[:, 1]] + v * va[tv[:, 2]]
    n /= np.maximum(np.sqrt(np.einsum("ij,ij->i", n, n)), 1e-12)[:, None]
    flip = np.einsum("ij,ij->i", n, d[vi]) > 0
    n[flip] *= -1
    normal[vi] = n
    pts = np.full((t.size, 3), np.nan)
    pts[vi] = o[vi].astype(np.float64) + t[vi, None].astype(np.float64) * d[vi]
    t = t.astype(np.float64)
    return Hits(t=t, prim=prim, normal=normal, points=pts, uv=uv, attr=attr)


def reference_occluded(world, origins, directions, tfar) -> np.ndarray:
    rays = np.concatenate([np.asarray(origins, dtype=np.float32), np.asarray(directions, dtype=np.float32)], axis=1)
    rays[:, 3:] *= np.asarray(tfar, dtype=np.float32)[:, None]
    return (
        world.scene.test_occlusions(o3d.core.Tensor(np.ascontiguousarray(rays)), tnear=1e-4, tfar=1.0)
        .numpy()
        .astype(bool)
    )


def reference_albedo(world, points, ids, attr) -> np.ndarray:
    n = points.shape[0]
    out = np.empty((n, 3), dtype=np.float32)
    if n == 0:
        return out
    tone, mottle, shade = attr[:, 0], attr[:, 1], attr[:, 2]
    cell = np.floor(points / 0.015).astype(np.int64)
    grain = _hash01(cell[:, 0], cell[:, 1], cell[:, 2], world.seed + 501) * 2.0 - 1.0
    rock = ids == 0
    if rock.any():
        tr = tone[rock]
        strata = np.sin(points[rock, 2] * 3.1 + 2.0 * tr)
        f = 1.0 + 0.32 * tr + 0.10 * strata + 0.12 * mottle[rock] + 0.12 * grain[rock]
        tint = np.stack([1.0 + 0.05 * tr, np.ones_like(tr), 1.0 - 0.06 * tr], axis=1)
        out[rock] = ROCK_RGB[None, :] * (f * shade[rock])[:, None] * tint
    if world.deposits and (~rock).any():
        kind = world._minerals[ids]
        iron, mag = kind == 1, kind == 2
        if iron.any():
            out[iron] = IRON_RGB[None, :] * (1.0 + 0.18 * mottle[iron] + 0.08 * grain[iron])[:, None]
        if mag.any():
            out[mag] = MAGNESITE_RGB[None, :] * (1.0 - 0.06 * np.abs(mottle[mag]) + 0.03 * grain[mag])[:, None]
    return np.clip(out, 0.0, 1.0)


def reference_specular(world, ids):
    ks = np.full(ids.shape[0], 0.06)
    ex = np.full(ids.shape[0], 18.0)
    if world.deposits:
        kind = world._minerals[ids]
        ks[kind == 2], ex[kind == 2] = 0.18, 30.0
        ks[kind == 1], ex[kind == 1] = 0.12, 40.0
    return ks, ex


def reference_render(world, camera, config, T_world_camera, light_pos, light_axis, rng, rays_cam=None) -> CameraRender:
    """The old CameraRenderer.render. rays_cam: (H*W, 3) float32 pixel rays, solved once by the caller."""
    c = config
    H, W = camera.height, camera.width
    if rays_cam is None:
        rays_cam = camera.pixel_rays().reshape(-1, 3).astype(np.float32)
    R, o = T_world_camera[:3, :3].astype(np.float32), T_world_camera[:3, 3]
    dirs = rays_cam @ R.T
    hits = reference_cast(world, o[None, :], dirs)
    valid = hits.valid
    ids = np.zeros(H * W, dtype=np.int32)
    haze_rgb = np.array([0.95, 0.92, 0.86], dtype=np.float32)
    glow = np.float32(0.05 * c.headlight_power / 6.0)
    radiance = np.empty((H * W, 3), dtype=np.float32)
    radiance[:] = glow * (1 - np.exp(-c.haze_per_m * 8.0)) * haze_rgb
    idx = np.flatnonzero(valid)
    if idx.size:
        p = hits.points[idx]
        n = hits.normal[idx]
        ids[idx] = world.deposit_ids(p, hits.prim[idx])
        alb = reference_albedo(world, p, ids[idx], hits.attr[idx])
        to_l = (light_pos[None, :] - p).astype(np.float32)
        dist_l = np.sqrt(np.einsum("ij,ij->i", to_l, to_l))
        ldir = to_l / dist_l[:, None]
        cos_i = np.clip(np.einsum("ij,ij->i", n, ldir), 0.0, 1.0)
        cone = np.clip(-(ldir @ light_axis.astype(np.float32)), 0.0, 1.0) ** np.float32(c.headlight_cone_exponent)
        lit = np.flatnonzero(cos_i > 0)
        shadow = np.zeros(idx.size, dtype=bool)
        shadow[lit] = reference_occluded(world, p[lit] + n[lit] * 0.01, ldir[lit], dist_l[lit] - 0.02)
        irr = np.float32(c.headlight_power) * cone * cos_i / np.maximum(dist_l, 0.2) ** 2
        irr[shadow] = 0.0
        half = ldir - dirs[idx]
        half /= np.maximum(np.sqrt(np.einsum("ij,ij->i", half, half)), 1e-9)[:, None]
        ks, ex = reference_specular(world, ids[idx])
        nh = np.einsum("ij,ij->i", n, half)
        spec = np.zeros(idx.size, dtype=np.float32)
        sel = np.flatnonzero(nh > 0.8)
        spec[sel] = ks[sel] * nh[sel] ** ex[sel] * irr[sel]
        rad = alb * irr[:, None] + spec[:, None]
        t_cam = hits.t[idx].astype(np.float32)
        trans = np.exp(-np.float32(c.haze_per_m) * t_cam)
        airlight = glow * (1 - np.exp(-np.float32(c.haze_per_m) * np.minimum(t_cam, 8.0)))
        radiance[idx] = rad * trans[:, None] + airlight[:, None] * haze_rgb
    x = radiance * np.float32(c.exposure)
    tone = (1.0 - np.exp(-x)) ** np.float32(1 / 2.2)
    noise = rng.standard_normal(size=tone.shape, dtype=np.float32) * (np.float32(c.pixel_noise) * (0.5 + np.sqrt(tone)))
    img = np.clip((tone + noise) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return CameraRender(image=img.reshape(H, W, 3), labels=ids.reshape(H, W))


def reference_scan(world, config, dirs_lidar: np.ndarray, T_world_lidar: np.ndarray, rng):
    """The old `LidarScanner.scan` for an instantaneous scan: (points (N, 3) float32, intensity,
    labels). dirs_lidar: (beams * columns, 3) float64 unit beam directions, lidar frame."""
    c = config
    T = np.asarray(T_world_lidar, dtype=np.float64)
    dirs = dirs_lidar @ T[:3, :3].T
    origins = np.broadcast_to(T[:3, 3], dirs.shape)
    hits = reference_cast(world, np.ascontiguousarray(origins), dirs)
    t = hits.t
    cos_inc = np.abs(np.sum(hits.normal * dirs, axis=1))
    keep = np.isfinite(t) & (t >= c.lidar_min_range_m) & (t <= c.lidar_max_range_m)
    keep &= rng.random(t.size) >= c.lidar_dropout
    keep &= rng.random(t.size) < np.clip(cos_inc / 0.17, 0.0, 1.0)
    idx = np.flatnonzero(keep)
    labels = world.deposit_ids(hits.points[idx], hits.prim[idx])
    alb = reference_albedo(world, hits.points[idx], labels, hits.attr[idx]).mean(axis=1)
    rng_noisy = t[idx] + rng.normal(0.0, c.lidar_range_noise_m, size=idx.size)
    pts = dirs_lidar[idx] * rng_noisy[:, None]
    inten = np.clip(
        255.0 * alb * (0.35 + 0.65 * cos_inc[idx]) * np.exp(-0.01 * t[idx]) + rng.normal(0, 2.0, idx.size), 0, 255
    )
    return pts.astype(np.float32), inten.astype(np.float32), labels
