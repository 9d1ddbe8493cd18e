"""Camera and LiDAR rendering by ray casting (Open3D RaycastingScene).

Camera: one ray per pixel through the lens model (`CameraModel.pixel_rays`, so the image is
rendered *through* the distortion); shading is the headlight only: inverse-square fall-off,
cos incidence, a cos^k beam cone, Blinn-Phong specular, shadow rays to the lamp (it sits above
the camera, so shadows show), dust extinction and back-scatter, then exposure, a gamma tone
curve, noise and 8-bit quantisation.

LiDAR: a spinning multi-beam head; returns carry 1-3 cm range noise, random dropouts and
grazing-angle losses, min/max range; intensity follows albedo and incidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from explorer.camera import CameraModel
from explorer.sim.config import SimConfig
from explorer.sim.world import World


def camera_model(config: SimConfig) -> CameraModel:
    """The simulated camera: square pixels, principal point slightly off centre (as calibrated lenses are)."""
    w, h = config.camera_width, config.camera_height
    fx = (w / 2) / np.tan(np.deg2rad(config.camera_hfov_deg) / 2)
    K = np.array([[fx, 0.0, w / 2 - 0.5 + 0.013 * w], [0.0, fx, h / 2 - 0.5 - 0.009 * h], [0.0, 0.0, 1.0]])
    return CameraModel(
        width=w,
        height=h,
        K=K,
        distortion_model=config.camera_distortion_model,
        distortion=np.asarray(config.camera_distortion),
    )


@dataclass
class CameraRender:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    labels: np.ndarray  # (H, W) int32 deposit ids, 0 = rock / nothing


def _rotate(vectors: np.ndarray, R: np.ndarray) -> np.ndarray:
    """vectors (N, 3) float32 -> (N, 3) float32 rows R @ v, as three broadcast products: a
    (N, 3) x (3, 3) matmul goes through multi-threaded BLAS, which on a shared 2-core machine
    spends more time in thread hand-offs than in the 9 multiplies per row."""
    R = np.asarray(R, dtype=np.float32)
    out = vectors[:, 0:1] * R[:, 0]
    out += vectors[:, 1:2] * R[:, 1]
    out += vectors[:, 2:3] * R[:, 2]
    return out


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (N, 3) arrays (or (3,) broadcast), (N,)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


class CameraRenderer:
    """Renders camera frames of a world. Everything that depends only on the camera (the
    per-pixel ray directions through the lens, solved once) is kept between frames; each frame
    then costs one primary ray per pixel, one shadow ray per lit pixel and a few float32 passes
    over the hits (docs/simulator.md, Speed)."""

    def __init__(self, world: World, camera: CameraModel, config: SimConfig):
        self.world = world
        self.camera = camera
        self.config = config
        self.rays_cam = camera.pixel_rays().reshape(-1, 3).astype(np.float32)  # (H*W, 3), solved once

    def render(
        self, T_world_camera: np.ndarray, light_pos: np.ndarray, light_axis: np.ndarray, rng: np.random.Generator
    ) -> CameraRender:
        """Render one frame. T_world_camera: (4, 4) optical-frame pose; light_pos (3,) and unit
        light_axis (3,) in world. rng drives the sensor noise."""
        c = self.config
        f32 = np.float32
        H, W = self.camera.height, self.camera.width
        dirs = _rotate(self.rays_cam, T_world_camera[:3, :3])
        hits = self.world.cast(T_world_camera[None, :3, 3], dirs)
        valid = hits.valid
        all_hit = bool(valid.all())
        idx = slice(None) if all_hit else np.flatnonzero(valid)
        ids = np.zeros(H * W, dtype=np.int32)
        haze_rgb = np.array([0.95, 0.92, 0.86], dtype=np.float32)
        glow = f32(0.05 * c.headlight_power / 6.0)
        haze = f32(c.haze_per_m)
        exposure = f32(c.exposure)
        # x = exposure * radiance, kept negated so that the tone curve's exp needs no extra pass.
        neg_x = np.empty((H * W, 3), dtype=np.float32)
        if not all_hit:
            neg_x[:] = -exposure * glow * (1 - np.exp(-haze * f32(8.0))) * haze_rgb
        p = hits.points[idx]
        if p.shape[0]:
            n = hits.normal[idx]
            d = dirs[idx]
            ids_hit = self.world.deposit_ids(p, hits.prim[idx])
            ids[idx] = ids_hit
            alb = self.world.albedo(p, ids_hit, hits.attr[idx])
            to_l = (np.asarray(light_pos, dtype=np.float64) - p).astype(np.float32)
            dist_l = np.sqrt(_dot3(to_l, to_l))
            ldir = to_l / dist_l[:, None]
            n_dot_l = _dot3(n, ldir)
            cos_i = np.clip(n_dot_l, 0.0, 1.0)
            cone = _power(
                np.clip(-_dot3(ldir, np.asarray(light_axis, dtype=np.float32)), 0.0, 1.0), c.headlight_cone_exponent
            )
            irr = f32(c.headlight_power) * cone * cos_i / np.square(np.maximum(dist_l, f32(0.2)))
            lit = np.flatnonzero(cos_i > 0)
            # Shadow rays start off the surface so they do not hit their own triangle.
            shadowed = self.world.occluded(p[lit] + n[lit] * 0.01, ldir[lit], dist_l[lit] - 0.02)
            irr[lit[shadowed]] = 0.0
            # Blinn-Phong n.h with h = (l - d) / |l - d| for unit l and d: |l - d|^2 = 2 - 2 l.d.
            n_dot_h = (n_dot_l - _dot3(n, d)) / np.sqrt(np.maximum(f32(2.0) - f32(2.0) * _dot3(ldir, d), f32(1e-18)))
            # Highlights are negligible below n.h = 0.8 for these exponents: skip the pow there.
            sel = np.flatnonzero(n_dot_h > 0.8)
            ks, ex = self.world.specular(ids_hit[sel])
            # Dust: extinction along the view ray, and back-scattered headlight that grows
            # with path length but saturates (the beam is lost deep into the haze).
            t_cam = hits.t[idx].astype(np.float32)
            trans = np.exp(-haze * t_cam)
            airlight = (-exposure * glow) * (1 - np.exp(-haze * np.minimum(t_cam, f32(8.0))))
            diffuse = irr * trans
            diffuse *= -exposure
            spec_term = np.zeros_like(diffuse)
            spec_term[sel] = (
                (np.asarray(ks, dtype=np.float32) * np.power(n_dot_h[sel], np.asarray(ex, dtype=np.float32)) * irr[sel])
                * trans[sel]
                * -exposure
            )
            # -x = -exposure ((alb irr + spec) trans + airlight haze_rgb), per channel.
            hit_x = alb * diffuse[:, None]
            hit_x += spec_term[:, None]
            hit_x += airlight[:, None] * haze_rgb
            neg_x[idx] = hit_x
        # Soft shoulder, then display gamma: tone = (1 - exp(-x))^(1/2.2).
        tone = np.expm1(neg_x, out=neg_x)
        np.negative(tone, out=tone)
        tone = np.power(tone, f32(1 / 2.2), out=tone)
        # Signal-dependent noise, 8-bit: v = 255 (tone + noise (0.5 + sqrt(tone)) sigma) + 0.5.
        scale = np.sqrt(tone)
        scale += f32(0.5)
        scale *= gaussian_noise(rng, tone.shape)
        scale *= f32(c.pixel_noise)
        scale += tone
        scale *= f32(255.0)
        scale += f32(0.5)
        img = np.clip(scale, 0, 255, out=scale).astype(np.uint8)
        return CameraRender(image=img.reshape(H, W, 3), labels=ids.reshape(H, W))


def _power(x: np.ndarray, exponent: float) -> np.ndarray:
    """x ** exponent for float32 x >= 0; the default cone exponent 3 as two products."""
    if float(exponent) == 3.0:
        return x * x * x
    return np.power(x, np.float32(exponent))


_NORMAL_QUANTILES: np.ndarray | None = None


def gaussian_noise(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Standard normal float32 samples of `shape`, by inverse-transform sampling through a
    65,536-entry table of normal quantiles indexed by 16 random bits each (four per 64-bit
    draw of rng's bit generator). Five times cheaper than `rng.standard_normal` here, and as
    good for 8-bit sensor noise: the quantiles reach +-4.3 sigma and their spacing (< 0.001
    sigma near the centre) is far below one digital number."""
    global _NORMAL_QUANTILES
    if _NORMAL_QUANTILES is None:
        from scipy.special import ndtri

        _NORMAL_QUANTILES = ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)
    count = int(np.prod(shape))
    bits = rng.bit_generator.random_raw((count + 3) // 4).astype("<u8").view("<u2")[:count]
    return _NORMAL_QUANTILES[bits].reshape(shape)


@dataclass
class LidarScan:
    points: np.ndarray  # (N, 3) float32, lidar frame (at the scan stamp unless rolling)
    intensity: np.ndarray  # (N,) float32, 0..255
    labels: np.ndarray  # (N,) int32 deposit id of the surface each return came from
    column: np.ndarray | None = None  # (N,) int64 firing column of each return (0 fires first)


class LidarScanner:
    def __init__(self, world: World, config: SimConfig):
        self.world = world
        self.config = config
        c = config
        elev = np.deg2rad(np.linspace(-c.lidar_vfov_deg / 2, c.lidar_vfov_deg / 2, c.lidar_beams))
        # Column 0 fires facing backwards and the head spins counter-clockwise, like common units.
        az = np.pi - 2 * np.pi * np.arange(c.lidar_columns) / c.lidar_columns
        E, A = np.meshgrid(elev, az, indexing="ij")  # (beams, columns)
        self.dirs_lidar = (
            np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1)
            .reshape(-1, 3)
            .astype(np.float32)
        )
        self.column = np.tile(np.arange(c.lidar_columns), c.lidar_beams)

    def scan(self, T_world_lidar: np.ndarray | list, rng: np.random.Generator) -> LidarScan:
        """One revolution. T_world_lidar: (4, 4) pose at the stamp, or for a rolling scan a
        (columns, 4, 4) pose per column; points are returned in the frame of the stamp pose
        (index 0) when instantaneous, else each in its own column's frame (un-deskewed)."""
        c = self.config
        T = np.asarray(T_world_lidar, dtype=np.float64)
        if T.ndim == 2:
            dirs = _rotate(self.dirs_lidar, T[:3, :3])
            origins = T[None, :3, 3]
        else:
            Rc = T[self.column, :3, :3]
            dirs = np.einsum("nij,nj->ni", Rc, self.dirs_lidar).astype(np.float32)
            origins = T[self.column, :3, 3]
        hits = self.world.cast(origins, dirs)
        t = hits.t
        cos_inc = np.abs(_dot3(hits.normal, dirs))
        keep = np.isfinite(t) & (t >= c.lidar_min_range_m) & (t <= c.lidar_max_range_m)
        # The random draws are the ones the renderer always made (same stream, same order), so
        # a seed gives the same returns as before the speed-up.
        keep &= rng.random(t.size) >= c.lidar_dropout
        # Grazing returns are weak and often lost: drop probability rises below ~10 degrees.
        keep &= rng.random(t.size) < np.clip(cos_inc / 0.17, 0.0, 1.0)
        idx = np.flatnonzero(keep)
        labels = self.world.deposit_ids(hits.points[idx], hits.prim[idx])
        alb = self.world.albedo(hits.points[idx], labels, hits.attr[idx]).mean(axis=1)
        rng_noisy = t[idx] + rng.normal(0.0, c.lidar_range_noise_m, size=idx.size)
        pts = self.dirs_lidar[idx] * rng_noisy[:, None].astype(np.float32)
        inten = np.clip(
            255.0 * alb * (0.35 + 0.65 * cos_inc[idx]) * np.exp(-0.01 * t[idx]) + rng.normal(0, 2.0, idx.size), 0, 255
        )
        return LidarScan(
            points=pts.astype(np.float32), intensity=inten.astype(np.float32), labels=labels, column=self.column[idx]
        )
