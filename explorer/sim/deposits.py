"""Deposit shapes on the wall surface and the point -> deposit-id lookup.

A deposit is a region of the wall: a 2D shape in its tangent plane (centre c, in-wall axes
t1, t2, normal n into the drift), extruded along n by +-depth_tol. A surface point belongs to
the deposit when its tangent-plane coordinates fall inside the shape and it is within the slab.
Camera pixels, LiDAR returns and ground-truth surface samples all use this one test, so the
three agree by construction.

Iron veins: a band along t1 of length L, width w(s) (ripple and tapered ends), centreline bent
as bend * s^2 plus a wiggle. Magnesite patches: a star-shaped blob r <= R(phi) whose radius
has random harmonics (k = 2..7), stretched by an aspect ratio along t2.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MINERALS = ("iron", "magnesite")


@dataclass
class Deposit:
    id: int  # >= 1; 0 is bare rock
    mineral: str  # "iron" | "magnesite"
    center: np.ndarray  # (3,) world, metres, on the wall surface
    normal: np.ndarray  # (3,) unit, into the drift
    t1: np.ndarray  # (3,) unit, in-wall long axis
    t2: np.ndarray  # (3,) unit, n x t1
    length: float = 0.0  # vein length, metres
    width: float = 0.0  # vein mean width, metres
    bend: float = 0.0  # vein centreline curvature term, 1/m
    wiggle: tuple[float, float, float] = (0.0, 1.0, 0.0)  # amplitude m, wavelength m, phase
    ripple: tuple[float, float, float] = (0.0, 1.0, 0.0)  # width ripple fraction, wavelength m, phase
    radius: float = 0.0  # patch mean radius, metres
    aspect: float = 1.0  # patch t2 / t1 scale
    harmonics: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (K, 2): amplitude, phase for k = 2..
    depth_tol: float = 0.45

    @property
    def bound_radius(self) -> float:
        """Radius of a sphere about `center` containing the whole shape, metres."""
        if self.mineral == "iron":
            half = self.length / 2
            return float(np.hypot(half, abs(self.bend) * half * half + self.wiggle[0] + self.width)) + 0.05
        amp = 1.0 + float(np.abs(self.harmonics[:, 0]).sum()) if self.harmonics.size else 1.0
        return float(self.radius * amp * max(1.0, self.aspect)) + 0.05

    def contains(self, points: np.ndarray) -> np.ndarray:
        """points (N, 3) world metres -> (N,) bool, inside the deposit region."""
        rel = np.asarray(points, dtype=np.float64) - self.center
        a = rel @ self.t1
        b = rel @ self.t2
        depth = np.abs(rel @ self.normal)
        if self.mineral == "iron":
            half = self.length / 2
            amp, lam, ph = self.wiggle
            centre = self.bend * a * a + amp * np.sin(2 * np.pi * a / lam + ph)
            rip, rlam, rph = self.ripple
            hw = self.width / 2 * (1.0 + rip * np.sin(2 * np.pi * a / rlam + rph))
            # Tapered ends: a vein pinches out rather than stopping square.
            taper = np.sqrt(np.clip((half - np.abs(a)) / max(min(0.4, half), 1e-6), 0.0, 1.0))
            return (np.abs(a) <= half) & (np.abs(b - centre) <= hw * taper) & (depth <= self.depth_tol)
        bs = b / self.aspect
        r = np.hypot(a, bs)
        phi = np.arctan2(bs, a)
        k = np.arange(2, 2 + self.harmonics.shape[0])
        rad = self.radius * (
            1.0
            + (self.harmonics[:, 0][None, :] * np.cos(k[None, :] * phi[:, None] + self.harmonics[:, 1][None, :])).sum(
                axis=1
            )
        )
        return (r <= np.maximum(rad, 0.25 * self.radius)) & (depth <= self.depth_tol)

    @classmethod
    def from_json(cls, shape: dict, deposit_id: int, mineral: str) -> Deposit:
        """The deposit a ground-truth entry's "shape" (`to_json`) describes, in that entry's frame."""
        axes = {k: np.asarray(shape[k], dtype=np.float64) for k in ("center", "normal", "t1", "t2")}
        if shape["kind"] == "vein":
            return cls(
                deposit_id,
                mineral,
                **axes,
                length=float(shape["length_m"]),
                width=float(shape["width_m"]),
                bend=float(shape["bend_per_m"]),
                wiggle=tuple(shape["wiggle"]),
                ripple=tuple(shape["ripple"]),
                depth_tol=float(shape["depth_tol_m"]),
            )
        return cls(
            deposit_id,
            mineral,
            **axes,
            radius=float(shape["radius_m"]),
            aspect=float(shape["aspect"]),
            harmonics=np.asarray(shape["harmonics"], dtype=np.float64).reshape(-1, 2),
            depth_tol=float(shape["depth_tol_m"]),
        )

    def to_json(self) -> dict:
        shape = (
            {
                "kind": "vein",
                "length_m": self.length,
                "width_m": self.width,
                "bend_per_m": self.bend,
                "wiggle": list(self.wiggle),
                "ripple": list(self.ripple),
            }
            if self.mineral == "iron"
            else {"kind": "patch", "radius_m": self.radius, "aspect": self.aspect, "harmonics": self.harmonics.tolist()}
        )
        shape.update(
            {
                "center": self.center.tolist(),
                "normal": self.normal.tolist(),
                "t1": self.t1.tolist(),
                "t2": self.t2.tolist(),
                "depth_tol_m": self.depth_tol,
            }
        )
        return shape


def random_deposit(
    rng: np.random.Generator,
    mineral: str,
    center: np.ndarray,
    normal: np.ndarray,
    up: np.ndarray,
    along: np.ndarray,
    ranges: dict,
) -> Deposit:
    """A deposit of random shape at a wall point. up/along: unit world vertical and drift
    direction, used to orient veins mostly along the drift, dipping by up to +-30 degrees."""
    n = normal / np.linalg.norm(normal)
    h_axis = along - n * (along @ n)
    h_axis /= np.linalg.norm(h_axis)
    v_axis = np.cross(n, h_axis)
    if v_axis @ up < 0:
        v_axis = -v_axis
        h_axis = -h_axis
    if mineral == "iron":
        length = rng.uniform(*ranges["vein_length_m"])
        width = rng.uniform(*ranges["vein_width_m"])
        dip = np.deg2rad(rng.uniform(-30.0, 30.0))
        dip = float(np.clip(dip, -ranges["max_dip"], ranges["max_dip"]))
        t1 = np.cos(dip) * h_axis + np.sin(dip) * v_axis
        t2 = np.cross(n, t1)
        return Deposit(
            id=0,
            mineral="iron",
            center=center,
            normal=n,
            t1=t1,
            t2=t2,
            length=length,
            width=width,
            bend=float(rng.uniform(-0.04, 0.04)),
            wiggle=(float(rng.uniform(0.0, 0.08)), float(rng.uniform(1.0, 3.0)), float(rng.uniform(0, 2 * np.pi))),
            ripple=(float(rng.uniform(0.1, 0.4)), float(rng.uniform(0.4, 1.2)), float(rng.uniform(0, 2 * np.pi))),
        )
    size = rng.uniform(*ranges["patch_size_m"])
    rot = rng.uniform(0, np.pi)
    t1 = np.cos(rot) * h_axis + np.sin(rot) * v_axis
    t2 = np.cross(n, t1)
    k = np.arange(2, 8)
    harm = np.stack(
        [rng.uniform(0.0, 0.22, size=k.size) / np.sqrt(k - 1), rng.uniform(0, 2 * np.pi, size=k.size)], axis=1
    )
    return Deposit(
        id=0,
        mineral="magnesite",
        center=center,
        normal=n,
        t1=t1,
        t2=t2,
        radius=size / 2,
        aspect=float(rng.uniform(0.6, 1.0)),
        harmonics=harm,
    )
