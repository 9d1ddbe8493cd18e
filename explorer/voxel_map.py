"""The accumulated point-cloud map, sharded by handover tile (pure numpy, no I/O).

One point per occupied world voxel (side `voxel_m`): the voxel's centre. Voxels are identified
by a packed int64 key (21 bits per axis, offset by 2**20 so negative indices fit; key order is
x-major, then y, then z). The map is kept per handover tile (`explorer.handover.tiles`: tile
``(i, j, k)`` covers ``[i*T, (i+1)*T)`` per axis, ``T = handover.tile_size_m``); a voxel belongs
to the tile its float32 centre falls in, computed exactly as `tiles.split_tiles` computes it on
`points()`, so the map's tile of a voxel and the handover's tile of its point agree.

Each tile holds its sorted unique keys and a revision, bumped when a scan adds a voxel the tile
did not hold (a scan of known surface leaves it unchanged). A scan's keys are merged into only
the tiles they fall in: per tile a binary search finds the new keys and one `np.insert` places
them (O(tile) copy, no sort, no global re-sort and no pending buffer to compact later), so the
cost of a scan follows the tiles it touched, not the map.

The map also keeps, per tile, the keys added since the last `mark_saved()` (the checkpoint's
journal, `added_since_saved`), so an incremental checkpoint writes only the voxels that are
new, not whole tiles.

State: 8 bytes per voxel (the int64 key) plus about 0.5 kB per tile of Python objects, plus 8
bytes per voxel added since the last checkpoint.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping
from types import MappingProxyType

import numpy as np

from explorer.handover.tiles import TileKey

_BITS = 21
_MASK = (1 << _BITS) - 1


def sorted_unique(keys: np.ndarray) -> np.ndarray:
    """(n,) int64 -> sorted unique copy. A sort and a neighbour mask: cheaper than np.unique's
    hash path for int64, and almost free for keys that come sorted (as `voxel_keys` returns)."""
    keys = np.sort(np.asarray(keys, np.int64).reshape(-1))
    if keys.size > 1:
        keep = np.empty(keys.size, bool)
        keep[0] = True
        np.not_equal(keys[1:], keys[:-1], out=keep[1:])
        keys = keys[keep]
    return keys


class VoxelMapError(ValueError):
    """A point the map cannot hold (NaN, inf, beyond the key range) or a bad map parameter."""


class TiledVoxelMap:
    """World voxel map sharded by handover tile; see the module docstring.

    voxel_m: voxel side, metres. tile_size_m: handover tile side, metres (>= voxel_m).
    Counters (for tests and benches, they never shrink): `tiles_compacted` tiles whose key array
    was rewritten by a scan (new voxels merged in), `last_tiles_touched` tiles the latest
    `add_keys` call had keys in.
    """

    OFFSET = 1 << 20

    def __init__(self, voxel_m: float, tile_size_m: float):
        if not (np.isfinite(voxel_m) and voxel_m > 0):
            raise VoxelMapError(f"voxel_m must be a positive finite length, got {voxel_m!r}")
        if not (np.isfinite(tile_size_m) and tile_size_m >= voxel_m):
            raise VoxelMapError(f"tile_size_m must be finite and at least the voxel ({voxel_m} m), got {tile_size_m!r}")
        self.voxel_m = float(voxel_m)
        self.tile_size_m = float(tile_size_m)
        self._keys: dict[TileKey, np.ndarray] = {}  # tile -> (n,) int64 sorted unique voxel keys
        self._revisions: dict[TileKey, int] = {}
        self._unsaved: dict[TileKey, list[np.ndarray]] = {}  # tile -> keys added since mark_saved()
        self._n = 0
        self.tiles_compacted = 0
        self.last_tiles_touched = 0

    # --- keys -----------------------------------------------------------------------------
    def voxel_keys(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) finite world points, metres -> (M,) int64 sorted unique packed voxel keys.
        VoxelMapError (and no change to the map) for a non-finite point or one outside the
        representable range (+-2**20 voxels of the origin)."""
        scaled = np.floor(np.asarray(points_world, np.float64).reshape(-1, 3) / self.voxel_m)
        if not np.all(np.isfinite(scaled)):
            raise VoxelMapError("map point is NaN or inf")
        if scaled.size and (scaled.min() < -self.OFFSET or scaled.max() >= self.OFFSET):
            raise VoxelMapError(f"map point beyond +-{self.OFFSET * self.voxel_m:.0f} m of the origin")
        idx = scaled.astype(np.int64) + self.OFFSET
        return sorted_unique((idx[:, 0] << (2 * _BITS)) | (idx[:, 1] << _BITS) | idx[:, 2])

    def _indices(self, keys: np.ndarray) -> np.ndarray:
        """(n,) packed keys -> (n, 3) int64 signed voxel indices."""
        return np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1) - self.OFFSET

    def _centres(self, keys: np.ndarray) -> np.ndarray:
        """(n,) packed keys -> (n, 3) float32 voxel centres, metres, world frame."""
        return ((self._indices(keys) + 0.5) * self.voxel_m).astype(np.float32)

    def _tile_index(self, keys: np.ndarray) -> np.ndarray:
        """(n,) packed keys -> (n, 3) int64 tile indices of their float32 centres (the rule of
        `tiles.split_tiles`: floor(float64(point) / T))."""
        return np.floor(self._centres(keys).astype(np.float64) / self.tile_size_m).astype(np.int64)

    # --- updates --------------------------------------------------------------------------
    def add(self, points_world: np.ndarray) -> None:
        """Add the voxels of (N, 3) world points (see `voxel_keys` for the errors)."""
        self.add_keys(self.voxel_keys(points_world))

    def add_keys(self, keys: np.ndarray) -> None:
        """Merge packed voxel keys (any order, repeats allowed) into their tiles; a tile that
        gains a voxel it did not hold gets its revision bumped."""
        keys = sorted_unique(keys)
        if keys.size and (keys.min() < 0 or keys.max() >= 1 << (3 * _BITS)):
            raise VoxelMapError("voxel key outside the packed 63-bit range")
        if not keys.size:
            self.last_tiles_touched = 0
            return
        tiles = self._tile_index(keys)
        # Group by tile: one packed tile id per key (tile indices are bounded by the voxel
        # range because tile_size_m >= voxel_m), stable sort keeps each group's keys sorted.
        t = tiles + self.OFFSET
        tile_id = (t[:, 0] << (2 * _BITS)) | (t[:, 1] << _BITS) | t[:, 2]
        order = np.argsort(tile_id, kind="stable")
        tile_id, keys, tiles = tile_id[order], keys[order], tiles[order]
        starts = np.flatnonzero(np.r_[True, tile_id[1:] != tile_id[:-1]])
        ends = np.r_[starts[1:], len(keys)]
        self.last_tiles_touched = len(starts)
        for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
            self._merge(tuple(int(v) for v in tiles[a]), keys[a:b])

    def _merge(self, tile: TileKey, keys: np.ndarray) -> None:
        """Sorted unique keys of one tile -> merged into it."""
        held = self._keys.get(tile)
        if held is None:
            self._keys[tile] = added = keys.copy()
        else:
            pos = np.searchsorted(held, keys)
            known = np.zeros(len(keys), bool)
            inside = pos < len(held)
            known[inside] = held[pos[inside]] == keys[inside]
            if known.all():
                return
            added = keys[~known]
            self._keys[tile] = np.insert(held, pos[~known], added)
        new = len(added)
        self._unsaved.setdefault(tile, []).append(added)
        self._n += new
        self._revisions[tile] = self._revisions.get(tile, 0) + 1
        self.tiles_compacted += 1

    def set_tile(self, tile: TileKey, keys: np.ndarray, revision: int) -> None:
        """Restore one tile (checkpoint): keys (n,) int64 sorted unique, all in `tile`."""
        keys = np.asarray(keys, np.int64).reshape(-1)
        if keys.size and (np.any(np.diff(keys) <= 0) or np.any(self._tile_index(keys) != np.asarray(tile))):
            raise VoxelMapError(f"tile {tile}: keys are not sorted unique keys of that tile")
        self._n += len(keys) - len(self._keys.get(tile, ()))
        self._keys[tile] = keys.copy()
        self._revisions[tile] = int(revision)
        self._unsaved.pop(tile, None)  # restored: as saved

    def clear(self) -> None:
        self._keys.clear()
        self._revisions.clear()
        self._unsaved.clear()
        self._n = 0

    # --- the checkpoint's journal -----------------------------------------------------------
    def added_since_saved(self, tile: TileKey) -> np.ndarray:
        """(n,) int64 sorted keys added to `tile` since the last `mark_saved()` (none: empty)."""
        parts = self._unsaved.get(tile)
        if not parts:
            return np.zeros(0, np.int64)
        return np.sort(np.concatenate(parts)) if len(parts) > 1 else parts[0]

    def mark_saved(self) -> None:
        """What the map holds now is in the checkpoint: the journal starts empty."""
        self._unsaved.clear()

    # --- queries --------------------------------------------------------------------------
    def __len__(self) -> int:
        """Number of occupied voxels."""
        return self._n

    @property
    def n_tiles(self) -> int:
        return len(self._keys)

    @property
    def revisions(self) -> Mapping[TileKey, int]:
        """Read-only view: tile -> revision (>= 1; bumped by every scan that added a voxel to it)."""
        return MappingProxyType(self._revisions)

    def tiles(self) -> list[TileKey]:
        """Tile keys holding voxels, ascending."""
        return sorted(self._keys)

    def tile_keys(self, tile: TileKey) -> np.ndarray:
        """(n,) int64 sorted packed voxel keys of one tile (empty for a tile the map lacks). Do
        not modify."""
        return self._keys.get(tuple(tile), np.zeros(0, np.int64))

    def tile_points(self, tile: TileKey) -> np.ndarray:
        """(n, 3) float32 voxel centres of one tile, world frame, sorted by key (empty (0, 3)
        for a tile the map lacks)."""
        return self._centres(self.tile_keys(tile))

    def keys(self) -> np.ndarray:
        """(K,) int64 every voxel key, tiles in ascending order, each sorted."""
        parts = [self._keys[t] for t in sorted(self._keys)]
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def points(self) -> np.ndarray:
        """(K, 3) float32 every voxel centre, world frame: tiles in ascending key order, each
        sorted by voxel key."""
        return self._centres(self.keys())

    def changed_since(self, revisions: Mapping[TileKey, int]) -> list[TileKey]:
        """Tiles (ascending) whose revision differs from, or is absent in, `revisions`."""
        return [t for t in sorted(self._revisions) if revisions.get(t) != self._revisions[t]]

    def _tiles_overlapping(self, lo: np.ndarray, hi: np.ndarray) -> list[TileKey]:
        """Held tiles that can hold a voxel centre in [lo, hi] ((3,) float64 world metres)."""
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi < lo):
            return []
        t_lo = np.floor(lo / self.tile_size_m).astype(np.int64)
        t_hi = np.floor(hi / self.tile_size_m).astype(np.int64)
        if int(np.prod(t_hi - t_lo + 1)) <= len(self._keys):
            ranges = [range(int(a), int(b) + 1) for a, b in zip(t_lo, t_hi, strict=True)]
            return [t for t in itertools.product(*ranges) if t in self._keys]
        return sorted(t for t in self._keys if np.all(np.asarray(t) >= t_lo) and np.all(np.asarray(t) <= t_hi))

    def revision_in_aabb(self, lo: Iterable[float], hi: Iterable[float]) -> tuple[tuple[TileKey, int], ...]:
        """A hashable that changes whenever a voxel may have been added in [lo, hi]: the
        (tile, revision) of every tile overlapping it (a new tile there adds an entry). Model
        keys a deposit's surface neighbourhood by it instead of reading the points."""
        tiles = self._tiles_overlapping(np.asarray(lo, np.float64).reshape(3), np.asarray(hi, np.float64).reshape(3))
        return tuple((t, self._revisions[t]) for t in tiles)

    def points_in_aabb(self, lo: Iterable[float], hi: Iterable[float]) -> np.ndarray:
        """(n, 3) float32 voxel centres c with lo <= c <= hi per axis (world, metres), sorted by
        voxel key; reads only the tiles overlapping the box and, in each, only the key range of
        the box's x slab."""
        lo = np.asarray(lo, np.float64).reshape(3)
        hi = np.asarray(hi, np.float64).reshape(3)
        tiles = self._tiles_overlapping(lo, hi)
        if not tiles:
            return np.zeros((0, 3), np.float32)
        # Keys are x-major: the voxels whose centre x can lie in [lo_x, hi_x] are one key range
        # (one voxel of margin each side for rounding; the exact test is on the centres).
        ix = np.clip(
            [np.floor(lo[0] / self.voxel_m) - 1, np.floor(hi[0] / self.voxel_m) + 1], -self.OFFSET, self.OFFSET - 1
        ).astype(np.int64)
        k_lo, k_hi = int(ix[0] + self.OFFSET) << (2 * _BITS), int(ix[1] + self.OFFSET + 1) << (2 * _BITS)
        parts = []
        for t in tiles:
            held = self._keys[t]
            parts.append(held[np.searchsorted(held, k_lo) : np.searchsorted(held, k_hi)])
        if not parts:
            return np.zeros((0, 3), np.float32)
        keys = np.sort(np.concatenate(parts))
        pts = self._centres(keys)
        return pts[np.all((pts >= lo) & (pts <= hi), axis=1)]

    def state_bytes(self) -> int:
        """Bytes of the key arrays (the map's payload state)."""
        return sum(k.nbytes for k in self._keys.values())


VoxelMap = TiledVoxelMap
