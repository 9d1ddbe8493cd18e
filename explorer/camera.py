"""Camera models: pinhole with Brown-Conrady (plumb_bob / rational_polynomial) or equidistant
fisheye distortion, in the OpenCV / ROS `CameraInfo` conventions.

Frames: points are in the camera optical frame (x right, y down, z forward), metres.
Pixels are (u, v) with u along the image width, v along the height, the centre of the
top-left pixel at (0, 0).

`project` maps 3D points to pixels through the distortion; `unproject` is its inverse
(pixels -> unit rays), solved by Newton iteration, and is what the simulator uses to render
an image *through* the lens so that a distortion mistake anywhere shows up in the tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

DistortionModel = Literal["plumb_bob", "rational_polynomial", "equidistant", "none"]

_N_COEFFS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4, "none": 0}


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera.

    K: (3, 3) float64 pinhole matrix. distortion: coefficients in ROS order —
    plumb_bob (k1 k2 p1 p2 k3), rational_polynomial (k1 k2 p1 p2 k3 k4 k5 k6),
    equidistant (k1 k2 k3 k4). width/height in pixels.
    """

    width: int
    height: int
    K: np.ndarray
    distortion_model: DistortionModel = "none"
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"K must be finite with positive focal lengths, got {K.ravel().tolist()}")
        if self.distortion_model not in _N_COEFFS:
            raise ValueError(f"unsupported distortion model {self.distortion_model!r}; use one of {sorted(_N_COEFFS)}")
        d = np.asarray(self.distortion, dtype=np.float64).ravel()
        need = _N_COEFFS[self.distortion_model]
        if d.size < need:
            # CameraInfo may carry fewer coefficients (e.g. 4 for plumb_bob); missing ones are zero.
            d = np.concatenate([d, np.zeros(need - d.size)])
        if d.size > need and np.any(d[need:] != 0):
            raise ValueError(f"{self.distortion_model} takes {need} coefficients, got non-zero extras: {d.tolist()}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "distortion", d[:need])
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates (N, 2) = (X/Z, Y/Z) -> distorted normalised (N, 2)."""
        x, y = xy[:, 0], xy[:, 1]
        d = self.distortion
        if self.distortion_model == "none":
            return xy.astype(np.float64, copy=True)
        if self.distortion_model == "equidistant":
            r = np.hypot(x, y)
            theta = np.arctan(r)
            t2 = theta * theta
            theta_d = theta * (1 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
            # r -> 0: theta_d / r -> 1 (limit), avoids 0/0 at the principal point.
            scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
            return np.stack([x * scale, y * scale], axis=1)
        r2 = x * x + y * y
        k1, k2, p1, p2, k3 = d[:5]
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        if self.distortion_model == "rational_polynomial":
            k4, k5, k6 = d[5:8]
            radial = radial / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def undistort_normalized(self, xy_d: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Distorted normalised (N, 2) -> undistorted normalised (N, 2), by Newton iteration.

        The Jacobian is taken by central differences: the distortion is smooth and cheap, and
        one code path serves every model.
        """
        xy_d = np.asarray(xy_d, dtype=np.float64)
        if self.distortion_model == "none":
            return xy_d.copy()
        xy = xy_d.copy()
        h = 1e-6
        for _ in range(iterations):
            f = self.distort_normalized(xy) - xy_d
            if np.max(np.abs(f), initial=0.0) < 1e-12:
                break
            dx = (self.distort_normalized(xy + [h, 0]) - self.distort_normalized(xy - [h, 0])) / (2 * h)
            dy = (self.distort_normalized(xy + [0, h]) - self.distort_normalized(xy - [0, h])) / (2 * h)
            a, b, c, e = dx[:, 0], dy[:, 0], dx[:, 1], dy[:, 1]
            det = a * e - b * c
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            xy = xy - np.stack([(e * f[:, 0] - b * f[:, 1]) / det, (-c * f[:, 0] + a * f[:, 1]) / det], axis=1)
        return xy

    def project(self, points_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points in the camera optical frame (N, 3), metres -> pixels (N, 2) float64 and a mask
        (N,) bool of points in front of the camera (z > 0). Pixels of masked-out points are NaN."""
        p = np.asarray(points_camera, dtype=np.float64)
        z = p[:, 2]
        in_front = z > 1e-9
        uv = np.full((p.shape[0], 2), np.nan)
        xy = p[in_front, :2] / z[in_front, None]
        xy_d = self.distort_normalized(xy)
        uv[in_front, 0] = self.fx * xy_d[:, 0] + self.K[0, 1] * xy_d[:, 1] + self.cx
        uv[in_front, 1] = self.fy * xy_d[:, 1] + self.cy
        return uv, in_front

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> unit rays (N, 3) in the camera optical frame."""
        uv = np.asarray(uv, dtype=np.float64)
        yd = (uv[:, 1] - self.cy) / self.fy
        xd = (uv[:, 0] - self.cx - self.K[0, 1] * yd) / self.fx
        xy = self.undistort_normalized(np.stack([xd, yd], axis=1))
        rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def pixel_rays(self) -> np.ndarray:
        """Unit rays through every pixel centre, (H, W, 3) float64, camera optical frame."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
        return self.unproject(uv).reshape(self.height, self.width, 3)
