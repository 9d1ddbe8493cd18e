"""The handover node's table of map tiles: tile key -> (revision, content digest, chunk ref).

The map node sends only the tiles a scan changed (`MapTiles`, schema 1.3). This table holds the
latest points and encoded chunk of every tile, so a bundle version encodes only the tiles whose
points changed and reuses the stored chunk of every other one: a version costs in proportion to
the tiles that changed, not to the map. A tile's blob is `tiles.encode_tile` of its points, the
same bytes `bundle.store_map_tiles` makes from the whole map, so the bundle is the same as a
whole-map encode of the same points.

Identity of a tile's content is the sha256 of its point set (rows sorted), not its revision:
revisions say what to ask for, the digest says whether to encode. So a snapshot after a map-node
restart, or a tile asked for again, costs a hash, not an encode, when its points did not change.

The table (without points) is persisted as one JSON file, written atomically whenever a version
is built, so a restarted handover node reuses its chunks without re-encoding; it holds the
points only in memory (they come back from the map node when a lost chunk must be re-made).
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from explorer.config import HandoverConfig
from explorer.files import write_atomic
from explorer.handover.bundle import CODEC_NAME
from explorer.handover.chunk_store import ChunkStore
from explorer.handover.tiles import encode_tile, key_from_str
from schema.messages import MapTileEntry, MapTileRef

log = logging.getLogger(__name__)

TABLE_VERSION = 1


def rows_sorted(xyz: np.ndarray) -> bool:
    """Whether the rows of (n, 3) xyz are in ascending (x, y, z) order, ties allowed: one
    vectorised pass. A row with a NaN compares as out of order."""
    if len(xyz) < 2:
        return True
    a, b = xyz[:-1], xyz[1:]
    less = (a[:, 0] < b[:, 0]) | (
        (a[:, 0] == b[:, 0]) & ((a[:, 1] < b[:, 1]) | ((a[:, 1] == b[:, 1]) & (a[:, 2] <= b[:, 2])))
    )
    return bool(less.all())


def points_digest(xyz: np.ndarray) -> str:
    """sha256 hex of a tile's point set: (n, 3) float32 rows sorted, so the order the map node
    lists them in does not matter (the tile's blob does not depend on it either). The map node
    sends a tile's points sorted by voxel key, which is (x, y, z) order: those are hashed as they
    come after one linear check, without the sort (the rows a sort would give are the same)."""
    xyz = np.ascontiguousarray(np.asarray(xyz, np.float32).reshape(-1, 3))
    rows = xyz if rows_sorted(xyz) else xyz[np.lexsort((xyz[:, 2], xyz[:, 1], xyz[:, 0]))]
    return hashlib.sha256(rows.tobytes()).hexdigest()


@dataclass
class HeldTile:
    """One tile as the handover node holds it. `epoch`: the map node's `map_epoch` the revision
    belongs to. `xyz`: (n, 3) float32 world-frame metres, None after a restart until asked for."""

    revision: int
    epoch: int
    digest: str
    ref: MapTileRef
    xyz: np.ndarray | None = None


class TileTable:
    def __init__(self, config: HandoverConfig, store: ChunkStore, path: Path | None = None):
        self.config, self.store, self.path = config, store, path
        self.tiles: dict[str, HeldTile] = {}
        self.tiles_encoded = 0  # tile blobs encoded for versions (repairs are counted apart)
        self.points_encoded = 0  # the points of those tiles: what their encode costs follows
        self.tiles_reused = 0  # tiles of a built version whose chunk was carried over, not encoded
        self.chunks_remade = 0  # lost chunks re-encoded from held points while building a version
        self._encoded_since_version: set[str] = set()
        if path is not None and path.exists():
            self._load(path)

    def _load(self, path: Path) -> None:
        try:
            doc = json.loads(path.read_text())
            if (
                doc.get("version") != TABLE_VERSION
                or doc.get("tile_size_m") != self.config.tile_size_m
                or doc.get("max_error_m") != self.config.map_max_error_m
            ):
                log.warning("ignoring %s: written for another tiling or codec", path)
                return
            self.tiles = {
                key: HeldTile(
                    int(row["revision"]), int(row["epoch"]), str(row["digest"]), MapTileRef.model_validate(row["ref"])
                )
                for key, row in doc["tiles"].items()
            }
        except (ValueError, KeyError, TypeError) as exc:  # torn or foreign: start empty, the map node resends
            log.warning("ignoring %s: %s", path, exc)
            self.tiles = {}

    def save(self) -> None:
        if self.path is None:
            return
        doc = {
            "version": TABLE_VERSION,
            "tile_size_m": self.config.tile_size_m,
            "max_error_m": self.config.map_max_error_m,
            "tiles": {
                key: {
                    "revision": t.revision,
                    "epoch": t.epoch,
                    "digest": t.digest,
                    "ref": t.ref.model_dump(mode="json"),
                }
                for key, t in self.tiles.items()
            },
        }
        write_atomic(self.path, json.dumps(doc, separators=(",", ":")).encode())

    def _encode(self, key: str, xyz: np.ndarray) -> MapTileRef:
        blob = encode_tile(key_from_str(key), xyz, self.config.tile_size_m, self.config.map_max_error_m)
        return MapTileRef(
            tile_key=key,
            content_hash=self.store.put(blob),
            codec=CODEC_NAME,
            n_points=len(xyz),
            n_bytes=len(blob),
            max_error_m=self.config.map_max_error_m,
        )

    def apply(self, key: str, revision: int, epoch: int, xyz: np.ndarray) -> bool:
        """Take the points (n, 3) float32 of one tile at `revision` of `epoch`. Encodes and stores
        its blob unless the table already holds the same point set with its chunk in the store.
        An older revision of the same epoch than the one held is ignored (a late delta).
        Returns True when it encoded."""
        xyz = np.ascontiguousarray(np.asarray(xyz, np.float32).reshape(-1, 3))
        held = self.tiles.get(key)
        if held is not None and held.epoch == epoch and revision < held.revision:
            return False
        digest = points_digest(xyz)
        if held is not None and held.digest == digest and self.store.has(held.ref.content_hash):
            held.revision, held.epoch, held.xyz = revision, epoch, xyz
            return False
        self.tiles[key] = HeldTile(revision, epoch, digest, self._encode(key, xyz), xyz)
        self.tiles_encoded += 1
        self.points_encoded += len(xyz)
        self._encoded_since_version.add(key)
        return True

    def stale(self, manifest: list[MapTileEntry], epoch: int) -> list[str]:
        """Manifest tiles the table does not hold at their revision (or newer, same epoch): a
        missed delta, a restart, or another map-node epoch; also held tiles whose chunk the store
        lost and whose points are not in memory. These must be asked for. A lost chunk whose
        points are held is re-encoded here (counted in `chunks_remade`), so every ref a version
        names is in the store. Costs one file check per tile."""
        out = []
        for row in manifest:
            held = self.tiles.get(row.tile_key)
            if held is None or held.epoch != epoch or held.revision < row.revision:
                out.append(row.tile_key)
            elif not self.store.has(held.ref.content_hash):
                if held.xyz is None:
                    out.append(row.tile_key)
                else:
                    self._encode(row.tile_key, held.xyz)
                    self.chunks_remade += 1
        return out

    def refs(self, manifest: list[MapTileEntry]) -> list[MapTileRef]:
        """The chunk refs of a version with these tiles, in ascending (i, j, k) order (as
        `store_map_tiles`); forgets held tiles the manifest no longer names and counts how many
        of the version's tiles were reused rather than encoded for it."""
        keys = {row.tile_key for row in manifest}
        for gone in set(self.tiles) - keys:
            del self.tiles[gone]
        refs = [self.tiles[k].ref for k in sorted(keys, key=key_from_str)]
        self.tiles_reused += len(refs) - len(keys & self._encoded_since_version)
        self._encoded_since_version.clear()
        return refs

    def repair(self, content_hashes: set[str]) -> tuple[int, list[str]]:
        """Re-encode the chunks with these hashes from the points held (the blob is a pure
        function of the points, so the hash comes out the same). Returns (how many came back,
        tile keys whose points are not held and must be asked for)."""
        back, want = 0, []
        for key, held in self.tiles.items():
            if held.ref.content_hash not in content_hashes:
                continue
            if held.xyz is None:
                want.append(key)
                continue
            ref = self._encode(key, held.xyz)
            back += ref.content_hash == held.ref.content_hash
        return back, want
