"""LiDAR-to-image projection and the augmented cloud (paper III-B).

A scan's points are moved into the camera optical frame with `T_camera_lidar`, projected
through the lens model (`CameraModel.project`: Brown-Conrady or equidistant), and the points
that land in the image inherit the See outputs of their pixel: q = (x, y, z, c, L, S, rgb).

Rules chosen here:
- Pixel lookup is nearest pixel: a point at (u, v) reads pixel (round(u), round(v)); pixel
  centres are integers (`explorer.camera` convention), so the image covers
  u in [-0.5, W - 0.5), v in [-0.5, H - 0.5).
- c is the confidence of the pixel's label class, c = conf[L - 1]; for background pixels
  (L = 0) it is the largest class confidence there (how close the pixel came to a class).
- Lens fold guard: a strongly distorting lens maps some rays far outside the field of view
  back into the image (the radial polynomial turns over). Points whose undistorted radius
  exceeds the largest radius any image pixel unprojects to are dropped.
- Depth test (optional): the nearest camera depth per pixel is taken over all kept points
  (z-buffer), spread to a (k x k) neighbourhood by a minimum filter because the scan is sparser
  than the image; a point farther than that nearest depth + margin is hidden behind a nearer
  surface and would inherit the foreground's label, so it gets L = 0, S = 0, c = 0 (its
  geometry stays in the map; it just carries no semantics).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from explorer.camera import CameraModel
from explorer.config import LocateConfig

AUGMENTED_CLOUD_DTYPE = np.dtype(
    [
        ("x", np.float32),
        ("y", np.float32),
        ("z", np.float32),
        ("c", np.float32),
        ("L", np.int32),
        ("S", np.int32),
        ("rgb", np.uint32),
    ]
)
"""One augmented point: position (metres, frame of the input points), confidence c in [0, 1],
class label L (0 = background/rock, p = prompt p), instance id S (0 = none), colour packed as
0x00RRGGBB (the PCL / ROS `rgb` packing, as uint32)."""


class LocateError(ValueError):
    """Inputs of Locate are inconsistent (shapes, dtypes, label range)."""


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB -> (...) uint32 0x00RRGGBB."""
    rgb = np.asarray(rgb)
    if rgb.shape[-1] != 3:
        raise LocateError(f"rgb must have a last axis of 3, got shape {rgb.shape}")
    rgb = rgb.astype(np.uint32)
    return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """(...) uint32 0x00RRGGBB -> (..., 3) uint8 RGB."""
    packed = np.asarray(packed, dtype=np.uint32)
    return np.stack([(packed >> 16) & 0xFF, (packed >> 8) & 0xFF, packed & 0xFF], axis=-1).astype(np.uint8)


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """(N, 3) points in frame b -> (N, 3) float64 in frame a, with the (4, 4) transform T_a_b."""
    T = np.asarray(T_a_b, dtype=np.float64)
    if T.shape != (4, 4):
        raise LocateError(f"transform must be (4, 4), got {T.shape}")
    p = np.asarray(points_b)
    if p.ndim != 2 or p.shape[1] != 3:
        raise LocateError(f"points must be (N, 3), got {p.shape}")
    x, y, z = (p[:, i].astype(np.float64) for i in range(3))
    # Written out rather than `p @ R.T`: a (N, 3) x (3, 3) product gains nothing from BLAS, and
    # a multithreaded BLAS on a loaded CPU made it 10x slower than this (measured, 65k points).
    return np.stack([T[i, 0] * x + T[i, 1] * y + T[i, 2] * z + T[i, 3] for i in range(3)], axis=1)


def _max_image_radius(camera: CameraModel) -> float:
    """Largest undistorted normalised radius r = |(X/Z, Y/Z)| that a point may have and still be
    imaged genuinely: below the first turn-over of the distortion (where the distorted radius
    stops growing with r) and no larger than what reaches the image's edge."""
    theta = np.linspace(0.0, np.deg2rad(89.5), 1000)
    r = np.tan(theta)
    # Uniform azimuths plus those of the image corners, where the in-image radius peaks.
    corners = np.array(
        [
            [-0.5, -0.5],
            [camera.width - 0.5, -0.5],
            [-0.5, camera.height - 0.5],
            [camera.width - 0.5, camera.height - 0.5],
        ]
    )
    az = np.r_[
        np.linspace(0.0, 2 * np.pi, 90, endpoint=False),
        np.arctan2(corners[:, 1] - camera.cy, corners[:, 0] - camera.cx),
    ]
    xy = (r[None, :, None] * np.stack([np.cos(az), np.sin(az)], 1)[:, None, :]).reshape(-1, 2)
    xy_d = camera.distort_normalized(xy).reshape(az.size, r.size, 2)
    r_d = np.hypot(xy_d[..., 0], xy_d[..., 1])
    # First index per azimuth where the distorted radius stops increasing.
    rising = np.diff(r_d, axis=1) > 0
    fold = np.where(rising.all(axis=1), r.size - 1, np.argmin(rising, axis=1))
    r_fold = float(r[fold].min())
    u = camera.fx * xy_d[..., 0] + camera.K[0, 1] * xy_d[..., 1] + camera.cx
    v = camera.fy * xy_d[..., 1] + camera.cy
    inside = (u >= -0.5) & (u < camera.width - 0.5) & (v >= -0.5) & (v < camera.height - 0.5)
    inside &= np.arange(r.size)[None, :] <= fold[:, None]
    r_edge = float(np.max(np.where(inside, r[None, :], 0.0)))
    # Slack: the true edge lies between samples, and an over-generous guard costs nothing (the
    # in-image test follows); only the folded far branch must stay out.
    step = float(np.max(np.diff(r)[: int(np.searchsorted(r, r_edge)) + 1]))
    return min(r_fold, 1.05 * r_edge + step)


@dataclass
class LidarProjector:
    """Projects scans of one LiDAR into one camera; precomputes what depends only on the rig.

    camera: intrinsics and distortion; T_camera_lidar: (4, 4) float64, lidar -> camera optical
    frame; config: depth window and depth test.
    """

    camera: CameraModel
    T_camera_lidar: np.ndarray
    config: LocateConfig

    def __post_init__(self) -> None:
        T = np.asarray(self.T_camera_lidar, dtype=np.float64)
        if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise LocateError(f"T_camera_lidar must be a (4, 4) homogeneous transform, got {T.shape}")
        if self.config.min_depth_m >= self.config.max_depth_m:
            raise LocateError(
                f"min_depth_m {self.config.min_depth_m} must be below max_depth_m {self.config.max_depth_m}"
            )
        if self.config.depth_test_kernel_px % 2 != 1:
            raise LocateError(f"depth_test_kernel_px must be odd, got {self.config.depth_test_kernel_px}")
        self.T_camera_lidar = T
        self._r_max = _max_image_radius(self.camera)

    def project(self, points_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (N, 3) lidar frame -> (index (M,) int64 of the kept points, pixel (M, 2) int64
        as (u, v) columns, depth (M,) float64 metres along the optical axis)."""
        pts = np.asarray(points_lidar)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise LocateError(f"points must be (N, 3), got {pts.shape}")
        cam = self.camera
        p_cam = transform_points(self.T_camera_lidar, pts)
        z = p_cam[:, 2]
        in_depth = (z >= self.config.min_depth_m) & (z <= self.config.max_depth_m)
        with np.errstate(invalid="ignore"):
            in_depth &= np.hypot(p_cam[:, 0], p_cam[:, 1]) <= self._r_max * z
        index = np.flatnonzero(in_depth)
        uv, _ = cam.project(p_cam[index])
        pix = np.rint(uv).astype(np.int64)
        inside = (pix[:, 0] >= 0) & (pix[:, 0] < cam.width) & (pix[:, 1] >= 0) & (pix[:, 1] < cam.height)
        return index[inside], pix[inside], z[index[inside]]

    def visible(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Depth test: (M, 2) pixels and (M,) depths -> (M,) bool, False where a nearer surface
        within the kernel neighbourhood is more than depth_margin_m in front."""
        h, w = self.camera.height, self.camera.width
        zbuf = np.full(h * w, np.inf, dtype=np.float32)
        flat = pixels[:, 1] * w + pixels[:, 0]
        np.minimum.at(zbuf, flat, depth.astype(np.float32))
        k = self.config.depth_test_kernel_px
        if k > 1:
            # Grey erosion is the minimum filter; inf pads empty pixels and is never the minimum
            # next to a real depth.
            zbuf = cv2.erode(
                zbuf.reshape(h, w), np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=np.inf
            ).ravel()
        return depth <= zbuf[flat] + self.config.depth_margin_m

    def augment(
        self,
        points_lidar: np.ndarray,
        confidence: np.ndarray,
        labels: np.ndarray,
        instances: np.ndarray,
        rgb: np.ndarray,
        return_index: bool = False,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """The augmented cloud of one scan.

        points_lidar: (N, 3) float32 lidar frame, metres. confidence: (P, H, W) float32 per-prompt
        confidence. labels: (H, W) int32 in 0..P. instances: (H, W) int32. rgb: (H, W, 3) uint8.
        Returns a structured array (M,) of AUGMENTED_CLOUD_DTYPE with x y z in the lidar frame
        (the input's frame, values copied unchanged), only for the points in the depth window
        and inside the image; with return_index also the (M,) int64 indices into points_lidar.
        """
        h, w = self.camera.height, self.camera.width
        conf = np.asarray(confidence)
        if conf.ndim == 2:
            conf = conf[None]
        if conf.ndim != 3 or conf.shape[1:] != (h, w):
            raise LocateError(f"confidence must be (P, {h}, {w}), got {conf.shape}")
        for name, arr, shape in (("labels", labels, (h, w)), ("instances", instances, (h, w)), ("rgb", rgb, (h, w, 3))):
            if np.shape(arr) != shape:
                raise LocateError(f"{name} must be {shape} to match the camera, got {np.shape(arr)}")
        labels = np.asarray(labels)
        n_classes = conf.shape[0]
        if labels.size and (labels.min() < 0 or labels.max() > n_classes):
            raise LocateError(
                f"labels must lie in 0..{n_classes} (P = {n_classes} prompts), got {labels.min()}..{labels.max()}"
            )

        index, pix, depth = self.project(points_lidar)
        u, v = pix[:, 0], pix[:, 1]
        lab = labels[v, u].astype(np.int32)
        inst = np.asarray(instances)[v, u].astype(np.int32)
        c = conf[np.maximum(lab - 1, 0), v, u].astype(np.float32)
        bg = lab == 0
        if bg.any():
            c[bg] = conf[:, v[bg], u[bg]].max(axis=0)
        if self.config.depth_test and index.size:
            hidden = ~self.visible(pix, depth)
            lab[hidden] = 0
            inst[hidden] = 0
            c[hidden] = 0.0

        out = np.empty(index.size, dtype=AUGMENTED_CLOUD_DTYPE)
        pts = np.asarray(points_lidar)[index]
        out["x"], out["y"], out["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        out["c"] = c
        out["L"] = lab
        out["S"] = inst
        out["rgb"] = pack_rgb(np.asarray(rgb)[v, u])
        return (out, index) if return_index else out


def augment_cloud(
    points_lidar: np.ndarray,
    T_camera_lidar: np.ndarray,
    camera: CameraModel,
    confidence: np.ndarray,
    labels: np.ndarray,
    instances: np.ndarray,
    rgb: np.ndarray,
    config: LocateConfig | None = None,
) -> np.ndarray:
    """One-shot `LidarProjector(camera, T_camera_lidar, config).augment(...)`; see there."""
    projector = LidarProjector(camera, T_camera_lidar, config or LocateConfig())
    return projector.augment(points_lidar, confidence, labels, instances, rgb)


def cloud_xyz(cloud: np.ndarray) -> np.ndarray:
    """(M,) augmented cloud -> (M, 3) float32 positions."""
    return np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1)
