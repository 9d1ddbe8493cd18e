"""Procedural drift network: a main drift with branches, as 2D centreline polylines.

Pure geometry on numpy arrays. The floor is flat at z = 0; drifts differ only in plan view.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from explorer.sim.config import SimConfig


class LayoutError(ValueError):
    """No drift network satisfying the spacing constraints was found."""


def _wander(
    rng: np.random.Generator, start: np.ndarray, heading: float, length: float, step: float = 0.25
) -> np.ndarray:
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
            raise LayoutError(
                f"first_junction_m={config.first_junction_m} leaves no room on a {main_len:.0f} m main drift"
            )
        main = _wander(rng, np.zeros(2), 0.0, main_len)
        branch_total = total - main_len
        weights = rng.uniform(0.7, 1.3, size=nj)
        lengths = branch_total * weights / weights.sum()
        # Junction positions: the first near the start so that short recordings pass one.
        if nj > 1 and main_len - 4.0 <= config.first_junction_m + 8.0:
            raise LayoutError(
                f"total_length_m={total} is too short for {nj} junctions (main drift {main_len:.0f} m, first junction at {config.first_junction_m} m)"
            )
        later = (
            np.sort(rng.uniform(config.first_junction_m + 8.0, main_len - 4.0, size=nj - 1)) if nj > 1 else np.zeros(0)
        )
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


def _arc_lengths(poly: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])


def _point_at(poly: np.ndarray, s: float) -> tuple[np.ndarray, int]:
    """Point (2,) at arc length s along poly (K, 2), and the index of the vertex at or before it."""
    sa = _arc_lengths(poly)
    i = int(np.clip(np.searchsorted(sa, s, side="right") - 1, 0, len(poly) - 2))
    f = (s - sa[i]) / max(sa[i + 1] - sa[i], 1e-12)
    return poly[i] + f * (poly[i + 1] - poly[i]), i


def _offset(poly: np.ndarray, distance: float) -> np.ndarray:
    """The polyline (K, 2) moved sideways by `distance` metres (> 0: to its left)."""
    d = np.gradient(poly, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    left = np.stack([-d[:, 1], d[:, 0]], axis=1)
    return poly + distance * left


def network_layout(
    config: SimConfig, rng: np.random.Generator, attempts: int = 50
) -> tuple[list[np.ndarray], np.ndarray]:
    """A ladder of drifts for long missions: two parallel drifts A and B, `network_spacing_m`
    apart, joined by a cross-cut at A's `first_junction_m`, one at A's far end, and
    `n_junctions` cross-cuts in between (junctions the robot drives past).

    The route drives A to its end, the far cross-cut, B all the way back, the first cross-cut,
    then A again: a loop that brings the robot back through the drift it mapped first.

    Returns (drifts, route): drifts [A, B, cross-cuts...] as (K_i, 2) float64 centrelines,
    metres, summing to about total_length_m; route (R, 2) float64 centreline of the drive.
    Raises LayoutError when the drifts cannot be kept apart after `attempts` tries.
    """
    total = config.total_length_m
    spacing = config.network_spacing_m
    clearance = config.drift_width_m + 3.0
    s_j = config.first_junction_m
    n_mid = config.n_junctions
    # A + B + cross-cuts = total, with B as long as A beyond the first junction.
    length_a = (total - (2 + n_mid) * spacing + s_j) / 2.0
    if length_a < s_j + 4 * spacing:
        raise LayoutError(
            f"total_length_m={total} is too short for a network with {spacing} m spacing and {n_mid} middle cross-cuts"
        )
    for _ in range(attempts):
        a = _wander(rng, np.zeros(2), 0.0, length_a)
        side = 1.0 if rng.random() < 0.5 else -1.0
        b_full = _offset(a, side * spacing)
        sa = _arc_lengths(a)
        first = int(np.searchsorted(sa, s_j))
        b = b_full[first:]
        if np.any(np.linalg.norm(np.diff(b, axis=0), axis=1) < 1e-6):
            continue  # the offset folded (a bend tighter than the spacing)
        cuts_s = np.concatenate([[s_j, sa[-1]], np.sort(rng.uniform(s_j + spacing, sa[-1] - spacing, size=n_mid))])
        cuts = []
        for s in cuts_s:
            p, i = _point_at(a, s)
            q = b_full[min(int(np.searchsorted(sa, s)), len(a) - 1)]
            n = max(int(np.ceil(np.linalg.norm(q - p) / 0.25)), 2)
            cuts.append(p + np.linspace(0.0, 1.0, n + 1)[:, None] * (q - p))
        # B must stay clear of A except where a cross-cut joins them; A and B must not come
        # back near their own earlier parts.
        ok = cKDTree(a).query(b)[0].min() > clearance
        for poly in (a, b):
            s_p = _arc_lengths(poly)
            tree = cKDTree(poly)
            for k in range(0, len(poly), 40):
                near = tree.query_ball_point(poly[k], clearance)
                if any(abs(s_p[j] - s_p[k]) > 3 * clearance for j in near):
                    ok = False
                    break
        if not ok:
            continue
        drifts = [a, b, *cuts]
        # The drive: A out, far cross-cut, B back, first cross-cut, A again.
        route = np.vstack([a, cuts[1][1:], b[::-1][1:], cuts[0][::-1][1:], a[first + 1 :]])
        return drifts, route
    raise LayoutError(f"no drift network of {total} m with {clearance:.1f} m clearance in {attempts} attempts")
