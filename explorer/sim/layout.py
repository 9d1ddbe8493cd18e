"""Procedural drift network: a main drift with branches, as 2D centreline polylines.

Pure geometry on numpy arrays. The floor is flat at z = 0; drifts differ only in plan view.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from explorer.sim.config import SimConfig


class LayoutError(ValueError):
    """No drift network satisfying the spacing constraints was found."""


def _wander(rng: np.random.Generator, start: np.ndarray, heading: float, length: float, step: float = 0.25) -> np.ndarray:
    """Polyline (K, 2) from `start`, heading (rad), whose heading drifts smoothly (a few degrees per 5 m)."""
    n = max(int(np.ceil(length / step)), 2)
    # Heading rate as a smoothed random walk: real drifts follow the ore body, rarely straight.
    knots = rng.normal(0.0, np.deg2rad(3.0), size=n // 20 + 2)
    rate = np.interp(np.arange(n) / 20.0, np.arange(knots.size), knots) / 5.0  # rad per metre
    headings = heading + np.cumsum(rate * step)
    steps = np.stack([np.cos(headings), np.sin(headings)], axis=1) * step
    pts = np.vstack([start[None, :], start[None, :] + np.cumsum(steps, axis=0)])
    return pts


def procedural_layout(config: SimConfig, rng: np.random.Generator, attempts: int = 50) -> list[np.ndarray]:
    """Centrelines of the drifts: element 0 is the main drift (starts at the origin heading +x),
    the others are branches whose first point lies on the main drift (junctions).

    Returns a list of (K_i, 2) float64 arrays, metres. Total length ~ config.total_length_m.
    Raises LayoutError when branches cannot be kept apart after `attempts` tries.
    """
    total = config.total_length_m
    nj = config.n_junctions
    clearance = config.drift_width_m + 3.0
    for _ in range(attempts):
        main_len = total * rng.uniform(0.45, 0.55)
        if config.first_junction_m >= main_len - 2.0:
            raise LayoutError(f"first_junction_m={config.first_junction_m} leaves no room on a {main_len:.0f} m main drift")
        main = _wander(rng, np.zeros(2), 0.0, main_len)
        branch_total = total - main_len
        weights = rng.uniform(0.7, 1.3, size=nj)
        lengths = branch_total * weights / weights.sum()
        # Junction positions: the first near the start so that short recordings pass one.
        later = np.sort(rng.uniform(config.first_junction_m + 8.0, main_len - 4.0, size=nj - 1)) if nj > 1 else np.zeros(0)
        at = np.concatenate([[config.first_junction_m], later])
        s_main = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(main, axis=0), axis=1))])
        drifts = [main]
        ok = True
        for k in range(nj):
            i = int(np.searchsorted(s_main, at[k]))
            i = min(max(i, 1), len(main) - 2)
            d = main[i + 1] - main[i - 1]
            main_heading = np.arctan2(d[1], d[0])
            side = 1.0 if rng.random() < 0.5 else -1.0
            heading = main_heading + side * np.deg2rad(rng.uniform(55.0, 110.0))
            branch = _wander(rng, main[i], heading, lengths[k])
            # Far from its own junction, a branch must stay clear of every other drift.
            s_b = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(branch, axis=0), axis=1))])
            far = branch[s_b > clearance + 2.0]
            for other in drifts:
                if far.size and cKDTree(other).query(far)[0].min() < clearance:
                    ok = False
                    break
            if not ok:
                break
            drifts.append(branch)
        if ok:
            return drifts
    raise LayoutError(f"no drift network with {nj} junctions and {clearance:.1f} m clearance in {attempts} attempts")
