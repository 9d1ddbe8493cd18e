"""Model at every publish without refitting what did not change.

A deposit's polygons are a pure function of what `fit_polygons` is given: its Track boxes'
contents (points, weights, confidence, viewpoint), the seed (from the deposit id) and, for a
strip or a small curved patch only, the map points around it. So a fit is cached under a key
that names exactly those inputs:

- the fragment group's members as (box id, box revision) pairs, ascending (Track bumps a box's
  revision whenever its contents change, `explorer.track.mapper.LabelledBox`). The grouping
  (`collinear_groups`) is redone at every publish - a box that grows can join or leave a vein -
  with its per-box shapes and pairwise join tests memoised under the boxes' (id, revision)
  keys (`FragmentMemo`), so only the tests that involve a changed box are evaluated again and
  the groups are the same as from scratch. A group whose membership changed gets a new key and
  is refitted; one whose members are unchanged keeps its fit;
- if that fit asked for the surface around the deposit: a digest of the surface points it was
  given (their count and a BLAKE2 hash of their float32 bytes). A later publish queries the
  same neighbourhood again (`surface_of`, a lookup of the box's own region of the map) and
  refits when the digest differs, so a map that grew around an unchanged vein reorients it
  exactly as a fresh fit would. A fit that never asked for the surface does not depend on it.
  A map that keeps per-region revisions can pass `surface_key` (e.g. the revisions of the tiles
  the neighbourhood overlaps) to name the neighbourhood without reading it.

Hence `polygons()` after any sequence of publishes equals `model_boxes` on the same boxes and
map (same order, same values); the tests check it. Entries not used by a publish (absorbed
boxes, regrouped fragments, boxes now below `min_points`) are dropped, so the cache holds one
entry per deposit. The cache is in memory only: a restarted map node refits once.

Cost per publish: the fits of the deposits that changed, plus for every unchanged
surface-oriented deposit one neighbourhood lookup and hash (no fit); plus the grouping's
k-d tree over every box and its tests of changed boxes.
"""

from __future__ import annotations

import copy
import hashlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from explorer.config import ModelConfig
from explorer.model.fragments import FragmentMemo, collinear_groups, merge_group
from explorer.model.polygon import Polygon, fit_box


def surface_digest(points: np.ndarray) -> tuple[int, bytes]:
    """(M, 3) surface points -> (M, 16-byte BLAKE2b of their float32 bytes): equal digests mean
    the same points in the same order, which is all a surface fit reads."""
    p = np.ascontiguousarray(points, dtype=np.float32)
    return int(p.shape[0]), hashlib.blake2b(p.tobytes(), digest_size=16).digest()


@dataclass
class _Entry:
    polygons: list[Polygon]
    surface: object  # key (digest) of the surface the fit used; None = not used


def group_key(group: Sequence) -> tuple[tuple[int, int], ...] | None:
    """((box id, revision), ...) of a fragment group, ascending by id; None when a member has
    no revision (a box that is not Track's cannot be cached honestly)."""
    key = []
    for b in group:
        rev = getattr(b, "revision", None)
        if rev is None:
            return None
        key.append((int(b.box_id), int(rev)))
    return tuple(sorted(key))


class IncrementalModel:
    """`model_boxes` with a cache of each deposit's polygons (module docstring).

    fits / cache_hits: deposits fitted / taken from the cache over this object's life;
    last_fits / last_cache_hits: the same for the latest `polygons` call."""

    def __init__(self, config: ModelConfig, seed: int = 0):
        self.config = config
        self.seed = seed
        self._cache: dict[tuple, _Entry] = {}
        self.grouping = FragmentMemo()
        self.fits = 0
        self.cache_hits = 0
        self.last_fits = 0
        self.last_cache_hits = 0

    def __len__(self) -> int:
        return len(self._cache)

    def clear(self) -> None:
        """Forget every cached fit (the boxes were replaced, e.g. by a checkpoint restore)."""
        self._cache.clear()
        self.grouping = FragmentMemo()

    def polygons(
        self,
        boxes: Iterable,
        surface_of: Callable[[object], np.ndarray] | None = None,
        surface_key: Callable[[object], object] | None = None,
    ) -> list[Polygon]:
        """Polygons of Track's boxes, equal to `model_boxes(boxes, config, seed, surface_of)`.

        boxes: `LabelledBox`-like (box_id, revision, label, points, weights, confidence,
        viewpoint, aabb_min, aabb_max), in the order `model_boxes` would be given them;
        surface_of(box) -> (M, 3) map points around anything with aabb_min / aabb_max;
        surface_key(box) -> optional hashable naming the state of that same neighbourhood
        without reading it (e.g. the revisions of the map tiles it overlaps), which must change
        whenever surface_of(box) may; without it the neighbourhood's points are digested."""
        key_of = surface_key if surface_key is not None else (lambda region: surface_digest(surface_of(region)))
        fresh: dict[tuple, _Entry] = {}
        out: list[Polygon] = []
        fits = hits = 0
        groups = collinear_groups(list(boxes), self.config, self.grouping)
        self.grouping.prune()
        for group in groups:
            key = group_key(group)
            entry = self._cache.get(key) if key is not None else None
            if entry is not None and entry.surface is not None:
                region = SimpleNamespace(
                    aabb_min=np.min([b.aabb_min for b in group], axis=0),
                    aabb_max=np.max([b.aabb_max for b in group], axis=0),
                )
                if surface_of is None or key_of(region) != entry.surface:
                    entry = None
            if entry is None:
                entry = self._fit(merge_group(group), surface_of, surface_key)
                fits += 1
            else:
                hits += 1
            if key is not None:
                fresh[key] = entry
            out.extend(copy.copy(p) for p in entry.polygons)
        self._cache = fresh
        self.last_fits, self.last_cache_hits = fits, hits
        self.fits += fits
        self.cache_hits += hits
        return out

    def _fit(self, box, surface_of, surface_key) -> _Entry:
        used: list = []

        def surface() -> np.ndarray:
            pts = surface_of(box)
            used.append(surface_key(box) if surface_key is not None else surface_digest(pts))
            return pts

        polys = fit_box(box, self.config, self.seed, surface if surface_of is not None else None)
        return _Entry(polys, used[0] if used else None)
