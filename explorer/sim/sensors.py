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
    return CameraModel(width=w, height=h, K=K, distortion_model=config.camera_distortion_model, distortion=np.asarray(config.camera_distortion))


@dataclass
class CameraRender:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    labels: np.ndarray  # (H, W) int32 deposit ids, 0 = rock / nothing


class CameraRenderer:
    def __init__(self, world: World, camera: CameraModel, config: SimConfig):
        self.world = world
        self.camera = camera
        self.config = config
        self.rays_cam = camera.pixel_rays().reshape(-1, 3).astype(np.float32)  # (H*W, 3), solved once

    def render(self, T_world_camera: np.ndarray, light_pos: np.ndarray, light_axis: np.ndarray, rng: np.random.Generator) -> CameraRender:
        """Render one frame. T_world_camera: (4, 4) optical-frame pose; light_pos (3,) and unit
        light_axis (3,) in world. rng drives the sensor noise."""
        c = self.config
        H, W = self.camera.height, self.camera.width
        R, o = T_world_camera[:3, :3].astype(np.float32), T_world_camera[:3, 3]
        dirs = self.rays_cam @ R.T
        hits = self.world.cast(o[None, :], dirs)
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
            ids[idx] = self.world.deposit_ids(p, hits.prim[idx])
            alb = self.world.albedo(p, ids[idx], hits.prim[idx], hits.uv[idx]).astype(np.float32)
            to_l = (light_pos[None, :] - p).astype(np.float32)
            dist_l = np.sqrt(np.einsum("ij,ij->i", to_l, to_l))
            ldir = to_l / dist_l[:, None]
            cos_i = np.clip(np.einsum("ij,ij->i", n, ldir), 0.0, 1.0)
            cone = np.clip(-(ldir @ light_axis.astype(np.float32)), 0.0, 1.0) ** np.float32(c.headlight_cone_exponent)
            lit = np.flatnonzero(cos_i > 0)
            # Shadow rays start off the surface so they do not hit their own triangle.
            shadow = np.zeros(idx.size, dtype=bool)
            shadow[lit] = self.world.occluded(p[lit] + n[lit] * 0.01, ldir[lit], dist_l[lit] - 0.02)
            irr = np.float32(c.headlight_power) * cone * cos_i / np.maximum(dist_l, 0.2) ** 2
            irr[shadow] = 0.0
            half = ldir - dirs[idx]
            half /= np.maximum(np.sqrt(np.einsum("ij,ij->i", half, half)), 1e-9)[:, None]
            ks, ex = self.world.specular(ids[idx])
            nh = np.einsum("ij,ij->i", n, half)
            spec = np.zeros(idx.size, dtype=np.float32)
            # Highlights are negligible below n.h = 0.8 for these exponents: skip the pow there.
            sel = np.flatnonzero(nh > 0.8)
            spec[sel] = ks[sel] * nh[sel] ** ex[sel] * irr[sel]
            rad = alb * irr[:, None] + spec[:, None]
            # Dust: extinction along the view ray, and back-scattered headlight that grows
            # with path length but saturates (the beam is lost deep into the haze).
            t_cam = hits.t[idx].astype(np.float32)
            trans = np.exp(-np.float32(c.haze_per_m) * t_cam)
            airlight = glow * (1 - np.exp(-np.float32(c.haze_per_m) * np.minimum(t_cam, 8.0)))
            radiance[idx] = rad * trans[:, None] + airlight[:, None] * haze_rgb
        x = radiance * np.float32(c.exposure)
        tone = (1.0 - np.exp(-x)) ** np.float32(1 / 2.2)  # soft shoulder, then display gamma
        noise = rng.standard_normal(size=tone.shape, dtype=np.float32) * (np.float32(c.pixel_noise) * (0.5 + np.sqrt(tone)))
        img = np.clip((tone + noise) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return CameraRender(image=img.reshape(H, W, 3), labels=ids.reshape(H, W))


@dataclass
class LidarScan:
    points: np.ndarray  # (N, 3) float32, lidar frame (at the scan stamp unless rolling)
    intensity: np.ndarray  # (N,) float32, 0..255
    labels: np.ndarray  # (N,) int32 deposit id of the surface each return came from


class LidarScanner:
    def __init__(self, world: World, config: SimConfig):
        self.world = world
        self.config = config
        c = config
        elev = np.deg2rad(np.linspace(-c.lidar_vfov_deg / 2, c.lidar_vfov_deg / 2, c.lidar_beams))
        # Column 0 fires facing backwards and the head spins counter-clockwise, like common units.
        az = np.pi - 2 * np.pi * np.arange(c.lidar_columns) / c.lidar_columns
        E, A = np.meshgrid(elev, az, indexing="ij")  # (beams, columns)
        self.dirs_lidar = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
        self.column = np.tile(np.arange(c.lidar_columns), c.lidar_beams)

    def scan(self, T_world_lidar: np.ndarray | list, rng: np.random.Generator) -> LidarScan:
        """One revolution. T_world_lidar: (4, 4) pose at the stamp, or for a rolling scan a
        (columns, 4, 4) pose per column; points are returned in the frame of the stamp pose
        (index 0) when instantaneous, else each in its own column's frame (un-deskewed)."""
        c = self.config
        T = np.asarray(T_world_lidar, dtype=np.float64)
        if T.ndim == 2:
            R, o = T[:3, :3], T[:3, 3]
            dirs = self.dirs_lidar @ R.T
            origins = np.broadcast_to(o, dirs.shape)
        else:
            Rc = T[self.column, :3, :3]
            dirs = np.einsum("nij,nj->ni", Rc, self.dirs_lidar)
            origins = T[self.column, :3, 3]
        hits = self.world.cast(np.ascontiguousarray(origins), dirs)
        t = hits.t
        cos_inc = np.abs(np.sum(hits.normal * dirs, axis=1))
        keep = np.isfinite(t) & (t >= c.lidar_min_range_m) & (t <= c.lidar_max_range_m)
        keep &= rng.random(t.size) >= c.lidar_dropout
        # Grazing returns are weak and often lost: drop probability rises below ~10 degrees.
        keep &= rng.random(t.size) < np.clip(cos_inc / 0.17, 0.0, 1.0)
        idx = np.flatnonzero(keep)
        labels = self.world.deposit_ids(hits.points[idx], hits.prim[idx])
        alb = self.world.albedo(hits.points[idx], labels, hits.prim[idx], hits.uv[idx]).mean(axis=1)
        rng_noisy = t[idx] + rng.normal(0.0, c.lidar_range_noise_m, size=idx.size)
        pts = self.dirs_lidar[idx] * rng_noisy[:, None]
        inten = np.clip(255.0 * alb * (0.35 + 0.65 * cos_inc[idx]) * np.exp(-0.01 * t[idx]) + rng.normal(0, 2.0, idx.size), 0, 255)
        return LidarScan(points=pts.astype(np.float32), intensity=inten.astype(np.float32), labels=labels)
