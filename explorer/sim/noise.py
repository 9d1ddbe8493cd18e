"""Deterministic 3D value noise and fractal sums, vectorised over points.

Used for wall displacement, rock albedo and texture. Lattice values come from an integer hash
of the cell coordinates and a seed, so the same point always gets the same value without any
stored table.
"""

from __future__ import annotations

import numpy as np

_M1 = np.uint64(0xFF51AFD7ED558CCD)
_M2 = np.uint64(0xC4CEB9FE1A85EC53)


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice coords (int64 arrays) -> uniform float64 in [0, 1)."""
    h = (
        ix.astype(np.uint64) * np.uint64(73856093)
        ^ iy.astype(np.uint64) * np.uint64(19349663)
        ^ iz.astype(np.uint64) * np.uint64(83492791)
        ^ np.uint64((seed * 2654435761 + 12345) & 0xFFFFFFFFFFFFFFFF)
    )
    h ^= h >> np.uint64(33)
    h *= _M1
    h ^= h >> np.uint64(33)
    h *= _M2
    h ^= h >> np.uint64(33)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def value_noise(points: np.ndarray, frequency: float, seed: int) -> np.ndarray:
    """Smooth noise in [-1, 1] at points (N, 3) metres; features about 1/frequency metres."""
    p = np.asarray(points, dtype=np.float64) * frequency
    i = np.floor(p)
    f = p - i
    f = f * f * (3.0 - 2.0 * f)  # smoothstep: continuous gradient across cells
    i = i.astype(np.int64)
    ix, iy, iz = i[:, 0], i[:, 1], i[:, 2]
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    out = np.zeros(p.shape[0])
    for dx in (0, 1):
        wx = fx if dx else 1.0 - fx
        for dy in (0, 1):
            wy = fy if dy else 1.0 - fy
            for dz in (0, 1):
                wz = fz if dz else 1.0 - fz
                out += wx * wy * wz * _hash01(ix + dx, iy + dy, iz + dz, seed)
    return out * 2.0 - 1.0


def fbm(
    points: np.ndarray, base_frequency: float, octaves: int, seed: int, gain: float = 0.5, lacunarity: float = 2.0
) -> np.ndarray:
    """Fractal sum of `octaves` value-noise layers, normalised to about [-1, 1]."""
    total = np.zeros(np.asarray(points).shape[0])
    amplitude, norm, freq = 1.0, 0.0, base_frequency
    for k in range(octaves):
        total += amplitude * value_noise(points, freq, seed + 7919 * k)
        norm += amplitude
        amplitude *= gain
        freq *= lacunarity
    return total / norm
