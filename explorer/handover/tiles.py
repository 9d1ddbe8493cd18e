"""Spatial tiling of the world-frame map on a fixed global grid, one map-codec blob per tile.

Tile ``(i, j, k)`` covers ``[i*T, (i+1)*T) x [j*T, (j+1)*T) x [k*T, (k+1)*T)`` in the world frame
(``T = HandoverConfig.tile_size_m``), so tile boundaries never move as the map grows. Each tile is
encoded on a voxel grid anchored at its own corner with a step that depends only on the tile key,
``T`` and ``max_error``: the blob of a tile is a function of the *set* of points inside it, so a tile
that more exploration did not touch keeps byte-identical contents and therefore its chunk hash.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import numpy as np

from explorer.handover import map_codec

TileKey = tuple[int, int, int]

# Keys beyond this are not a mine (T * 2**40 m); the limit keeps parsed keys and origins finite.
_MAX_KEY = 2**40
_KEY_RE = re.compile(r"^(-?\d{1,13})_(-?\d{1,13})_(-?\d{1,13})$")


class TileError(ValueError):
    """A tile key, size or blob that does not fit the tiling."""


def key_to_str(key: TileKey) -> str:
    """``(i, j, k)`` -> ``"i_j_k"`` (the form used in bundles and on disk)."""
    i, j, k = (int(v) for v in key)
    return f"{i}_{j}_{k}"


def key_from_str(text: str) -> TileKey:
    """``"i_j_k"`` -> ``(i, j, k)``; strict (no spaces, no '+', bounded magnitude)."""
    m = _KEY_RE.fullmatch(text) if isinstance(text, str) else None
    if m is None:
        raise TileError(f"tile key {text!r} is not of the form 'i_j_k' with integers i, j, k")
    key = tuple(int(g) for g in m.groups())
    if max(abs(v) for v in key) > _MAX_KEY:
        raise TileError(f"tile key {text!r} is out of range (|index| <= 2**40)")
    return key  # type: ignore[return-value]


def _as_key(key: object) -> TileKey:
    if isinstance(key, str):
        return key_from_str(key)
    if (
        isinstance(key, tuple)
        and len(key) == 3
        and all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in key)
        and max(abs(int(v)) for v in key) <= _MAX_KEY
    ):
        return tuple(int(v) for v in key)  # type: ignore[return-value]
    raise TileError(f"tile key {key!r:.80} is not an (i, j, k) integer tuple or an 'i_j_k' string")


def _check_tile_size(tile_size: float) -> float:
    if not (np.isfinite(tile_size) and tile_size > 0):
        raise TileError(f"tile_size must be a positive finite number of metres, got {tile_size!r}")
    return float(tile_size)


def tile_origin(key: TileKey, tile_size: float) -> np.ndarray:
    """World-frame corner (3,) float64 metres of tile ``key`` (its minimum x, y, z)."""
    return np.asarray(key, dtype=np.float64) * _check_tile_size(tile_size)


def split_tiles(points: np.ndarray, tile_size: float) -> dict[TileKey, np.ndarray]:
    """Group points by tile.

    Args:
        points: (N,3) float metres, world frame, finite.
        tile_size: tile edge, metres.

    Returns:
        {tile key: (n,) int64 indices into ``points``}, keys in ascending (i, j, k) order.
    """
    tile_size = _check_tile_size(tile_size)
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise TileError(f"points must have shape (N, 3), got {pts.shape}")
    pts = pts.astype(np.float64)
    if not np.all(np.isfinite(pts)):
        raise TileError("points contain NaN or inf coordinates")
    keys = np.floor(pts / tile_size)
    if len(keys) and np.abs(keys).max() > _MAX_KEY:
        raise TileError("points are too far from the world origin for this tile size")
    uniq, inverse = np.unique(keys.astype(np.int64), axis=0, return_inverse=True)
    order = np.argsort(inverse.reshape(-1), kind="stable")
    bounds = np.searchsorted(inverse.reshape(-1)[order], np.arange(len(uniq) + 1))
    return {tuple(int(v) for v in uniq[t]): order[bounds[t] : bounds[t + 1]] for t in range(len(uniq))}


def encode_tile(
    key: TileKey,
    points: np.ndarray,
    tile_size: float,
    max_error: float,
    attribute: np.ndarray | None = None,
) -> bytes:
    """Encode the points of one tile (all must lie inside it) on the tile's own grid."""
    origin = tile_origin(key, tile_size)
    return map_codec.encode(points, max_error, origin=origin, attribute=attribute, extent_hint=float(tile_size))


def encode_tiles(
    points: np.ndarray,
    tile_size: float,
    max_error: float,
    attribute: np.ndarray | None = None,
) -> dict[TileKey, bytes]:
    """Cut a world-frame map into tiles and encode each.

    Args:
        points: (N,3) float metres, world frame.
        tile_size: tile edge, metres (``HandoverConfig.tile_size_m``).
        max_error: per-coordinate error bound, metres (``HandoverConfig.map_max_error_m``).
        attribute: optional (N,) uint8 per point, kept per voxel as the maximum.

    Returns:
        {tile key: map blob} in ascending key order; deterministic in the point set.
    """
    if attribute is not None:
        attribute = np.asarray(attribute)
        if attribute.shape != (len(points),):
            raise TileError(f"attribute must have shape ({len(points)},), got {attribute.shape}")
    out: dict[TileKey, bytes] = {}
    pts = np.asarray(points)
    for key, idx in split_tiles(pts, tile_size).items():
        out[key] = encode_tile(key, pts[idx], tile_size, max_error, None if attribute is None else attribute[idx])
    return out


def decode_tile(
    key: TileKey,
    blob: bytes,
    tile_size: float,
    max_points: int = map_codec.DEFAULT_MAX_POINTS,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Decode one tile and check that it belongs where its key says.

    Returns:
        (points (n,3) float32 metres world frame, attribute (n,) uint8 or None).

    Raises:
        MapCodecError: the blob itself is invalid.
        TileError: the blob's grid origin is not the key's corner, or points fall outside the tile.
    """
    origin = tile_origin(key, tile_size)
    header = map_codec.read_header(blob)
    if not np.array_equal(np.asarray(header.origin), origin):
        raise TileError(
            f"tile {key_to_str(key)}: blob grid origin {header.origin} is not the tile corner {tuple(origin.tolist())}"
        )
    points, attribute = map_codec.decode(blob, max_points=max_points)
    if len(points):
        lo, hi = origin - header.max_error, origin + tile_size + header.max_error
        p64 = points.astype(np.float64)
        if np.any(p64 < lo) or np.any(p64 > hi):
            raise TileError(f"tile {key_to_str(key)}: decoded points fall outside the tile")
    return points, attribute


def decode_tiles(
    tiles: Mapping[TileKey | str, bytes],
    tile_size: float,
    max_points: int = map_codec.DEFAULT_MAX_POINTS,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Reassemble a map from tile blobs (keys as tuples or ``"i_j_k"`` strings).

    Returns:
        (points (N,3) float32 metres world frame in ascending tile-key order, attribute (N,) uint8
        when every tile has one, else None).
    """
    parsed = {_as_key(k): b for k, b in tiles.items()}
    if len(parsed) != len(tiles):
        raise TileError("the same tile appears twice (as a string and as a tuple key)")
    parts, attrs = [], []
    budget = max_points
    for key in sorted(parsed):
        pts, attr = decode_tile(key, parsed[key], tile_size, max_points=budget)
        budget -= len(pts)
        parts.append(pts)
        attrs.append(attr)
    if not parts:
        return np.zeros((0, 3), np.float32), None
    has_attr = all(a is not None for a in attrs)
    return np.concatenate(parts), (np.concatenate(attrs) if has_attr else None)
