"""Incremental checkpoint of `pipeline.Mapping` in a folder (the I/O edge of the map's state;
shared by `explorer run` and the map node).

Layout of the folder:

- ``manifest.json``: format name and version, the config digest, a save serial, the driver's
  meta, and every file the checkpoint consists of with its sha256 (tiles with their revision,
  box shards with their (box id, revision) list). Written atomically and LAST.
- ``core-S.npz``: `Mapping.core_state()` (counters, Fig. 5 counts and trace, box revisions,
  the deposit map's map-wide fields); fixed size apart from 16 bytes per box. Every save.
- ``tile-I_J_K-rR-sS.npy``: sorted int64 voxel keys of one world-map tile: a *base* (all its
  keys at revision R) followed by *deltas* (only the keys added since the save before,
  `TiledVoxelMap.added_since_saved`). A tile whose revision differs from the manifest's gets a
  delta; a new base instead when it has none, when its deltas would reach `MAX_DELTAS` files
  or hold as many keys as its base (so a restore reads at most `MAX_DELTAS + 1` files per tile
  and the rewrites cost at most as many bytes as the deltas they fold in).
- ``boxes-I_J_K-sS.npz``: the deposit boxes whose AABB centre lies in handover tile (I, J, K)
  (`DepositMap.to_arrays(box_ids)`). Written only when the shard's (id, revision) list changed.

S is the save serial, so no save ever writes a file the current manifest names: a crash at any
point leaves the previous manifest and all its files valid. Files the new manifest no longer
names are deleted after it is in place (the folder belongs to the checkpoint: anything else in
it is deleted too). Bytes written per save therefore follow the tiles and
boxes that changed (plus the bounded core and manifest), not the mission's length: for the
world map, the voxels that are new (a revisit of mapped drift writes little), not the tiles.

Version 2 (per-tile file lists); a version-1 manifest (one base file per tile) is read too.

A checkpoint is continued only under the same `config_digest`: a digest of the config sections
that shape the map's state, derived from their values (every field counts unless listed in
`RUNTIME_ONLY`), so a new field refuses an old checkpoint instead of silently resuming it.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from explorer.config import MissionConfig
from explorer.files import fsync_dir, write_atomic, write_synced
from explorer.handover.tiles import key_from_str, key_to_str

FORMAT = "explorer.map_checkpoint"
VERSION = 2
READS = (1, 2)  # version 1: one "file" per tile, no deltas
MANIFEST = "manifest.json"
MAX_DELTAS = 16  # delta files per tile before a new base
FULL_SWEEP_EVERY = 64  # saves between walks of the folder for files no manifest names
CHECKPOINT_DIR = "checkpoint"  # under OUT/ (offline run) or nodes.state_dir/map/ (the map node)

# The config that shapes the persistent map: these sections whole, less their runtime-only
# fields, plus the named fields of other sections. Endpoints, Model and Plan may change
# between a save and its restore (they act on the map, they are not in it).
DIGEST_SECTIONS = ("see", "locate", "track", "relocalise")
DIGEST_FIELDS = {"nodes": ("map_voxel_m",)}
RUNTIME_ONLY = {"track": {"checkpoint_every_frames"}}


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be restored (foreign, old, other config, corrupt)."""


@dataclass
class CheckpointWrite:
    """What one save did: bytes and files written (manifest included), files deleted."""

    bytes_written: int = 0
    files_written: int = 0
    files_deleted: int = 0
    tiles_written: int = 0  # tile files: bases and deltas
    tile_deltas_written: int = 0
    tile_bytes: int = 0
    box_shards_written: int = 0
    box_bytes: int = 0
    core_bytes: int = 0


def _npz(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def config_digest(config: MissionConfig) -> str:
    """16 hex digits of the config's map-shaping part (`DIGEST_SECTIONS` less `RUNTIME_ONLY`,
    `DIGEST_FIELDS`), from the sections' own dumps: a field added to one of them counts
    without being listed here."""
    state: dict[str, Any] = {
        name: getattr(config, name).model_dump(mode="json", exclude=RUNTIME_ONLY.get(name)) for name in DIGEST_SECTIONS
    }
    for name, fields in DIGEST_FIELDS.items():
        state[name] = getattr(config, name).model_dump(mode="json", include=set(fields))
    return hashlib.sha256(json.dumps(state, sort_keys=True).encode()).hexdigest()[:16]


def read_manifest(folder: Path) -> dict[str, Any] | None:
    """The manifest of a checkpoint folder; None when there is none (no checkpoint yet).
    CheckpointError for an unreadable, foreign or old-version one, or an old single-file
    checkpoint (``checkpoint.npz``) in the folder's place."""
    folder = Path(folder)
    legacy = folder.with_suffix(".npz") if folder.suffix != ".npz" else folder
    if folder.is_file() or legacy.is_file():
        raise CheckpointError(
            f"{legacy if legacy.is_file() else folder} is a single-file checkpoint of an older version; this version keeps an "
            f"incremental checkpoint folder ({folder.with_suffix('')}/). Remove the old file (its run cannot be resumed) or use another state folder"
        )
    path = folder / MANIFEST
    if not path.exists():
        return None
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path} is not readable JSON: {exc}") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an {FORMAT} manifest")
    if manifest.get("version") not in READS:
        raise CheckpointError(
            f"{path} is {FORMAT} version {manifest.get('version')}; this version reads versions {', '.join(map(str, READS))}"
        )
    return manifest


def _box_shards(mapping) -> dict[str, list[list[int]]]:
    """Shard name (tile of the box's AABB centre) -> sorted [box id, revision] rows."""
    tile = mapping.world_map.tile_size_m
    shards: dict[str, list[list[int]]] = {}
    for box in mapping.deposit_map.iter_boxes():
        centre = 0.5 * (box.aabb_min + box.aabb_max)
        key = tuple(int(v) for v in np.floor(centre / tile))
        shards.setdefault(key_to_str(key), []).append([box.box_id, mapping.box_revisions[box.box_id]])
    return {k: sorted(v) for k, v in sorted(shards.items())}


def save(folder: Path, mapping, digest: str, meta: dict[str, Any]) -> CheckpointWrite:
    """Checkpoint `mapping` into `folder`, rewriting only the tiles and box shards that changed
    since the checkpoint already there (everything when there is none, or when it was not
    written by this mapping's lineage: `mapping.checkpoint_serial` names the save it last wrote
    or read). Returns what was written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    old = _last_written(folder, mapping)
    if old is None:
        try:
            old = read_manifest(folder)
        except CheckpointError:
            old = None  # a foreign manifest is replaced whole (never read back by this mapping)
    same_lineage = (
        old is not None
        and old.get("serial") == getattr(mapping, "checkpoint_serial", None)
        and old.get("tile_size_m") == mapping.world_map.tile_size_m
        and old.get("voxel_m") == mapping.world_map.voxel_m
    )
    old_tiles = old.get("tiles", {}) if same_lineage else {}
    old_shards = old.get("box_shards", {}) if same_lineage else {}
    serial = int(old.get("serial", 0)) + 1 if old else 1
    report = CheckpointWrite()

    def put(name: str, data: bytes) -> dict[str, Any]:
        write_synced(folder / name, data)  # the folder is synced once, before the manifest
        report.bytes_written += len(data)
        report.files_written += 1
        return {"file": name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}

    world = mapping.world_map
    tiles: dict[str, Any] = {}
    for key, revision in sorted(world.revisions.items()):
        name = key_to_str(key)
        entry = old_tiles.get(name)
        if entry is not None and entry.get("revision") == revision:
            tiles[name] = entry
            continue
        files = _tile_files(entry)
        added = world.added_since_saved(key)
        n_held = len(world.tile_keys(key))
        base_voxels = files[0].get("voxels", 0) if files else 0
        delta_voxels = sum(f.get("voxels", 0) for f in files[1:]) + len(added)
        # A delta only onto files known to hold exactly the rest of the tile (else a new base).
        if (
            files
            and added.size
            and entry.get("voxels", -1) + len(added) == n_held
            and len(files) < MAX_DELTAS
            and delta_voxels < base_voxels
        ):
            written = {**put(f"tile-{name}-r{revision}-s{serial}.npy", _npy(added)), "voxels": len(added)}
            files = [*files, written]
            report.tile_deltas_written += 1
        else:
            keys = world.tile_keys(key)
            files = [{**put(f"tile-{name}-r{revision}-s{serial}.npy", _npy(keys)), "voxels": len(keys)}]
        report.tiles_written += 1
        report.tile_bytes += files[-1]["bytes"]
        tiles[name] = {"revision": revision, "voxels": n_held, "files": files}
    shards: dict[str, Any] = {}
    for name, rows in _box_shards(mapping).items():
        entry = old_shards.get(name)
        if entry is not None and entry.get("boxes") == rows:
            shards[name] = entry
            continue
        data = _npz(mapping.box_arrays([box_id for box_id, _ in rows]))
        shards[name] = {**put(f"boxes-{name}-s{serial}.npz", data), "boxes": rows}
        report.box_shards_written += 1
        report.box_bytes += len(data)
    core = put(f"core-{serial}.npz", _npz(mapping.core_state()))
    report.core_bytes = core["bytes"]
    fsync_dir(folder)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "config_digest": digest,
        "serial": serial,
        "voxel_m": mapping.world_map.voxel_m,
        "tile_size_m": mapping.world_map.tile_size_m,
        "frames_done": mapping.frames_done,
        "meta": meta,
        "core": core,
        "tiles": tiles,
        "box_shards": shards,
    }
    blob = json.dumps(manifest, separators=(",", ":")).encode()
    write_atomic(folder / MANIFEST, blob)  # the commit point
    mapping.checkpoint_written = (folder.resolve(), _file_stamp(folder / MANIFEST), manifest)
    report.bytes_written += len(blob)
    report.files_written += 1
    mapping.checkpoint_serial = serial
    world.mark_saved()  # only now: a save that failed before its manifest leaves the journal whole
    referenced = _referenced(manifest)
    if same_lineage and serial % FULL_SWEEP_EVERY:
        # The files the previous manifest named and this one does not: a walk of the folder
        # (one stat per file, thousands on a long mission) would make every save follow the
        # map's size; what a crashed save left unnamed goes at the next full sweep.
        stale = _referenced(old) - referenced
    else:
        stale = {p.name for p in folder.iterdir() if p.name not in referenced and p.is_file()}
    for name in sorted(stale):
        if (folder / name).exists():
            (folder / name).unlink(missing_ok=True)
            report.files_deleted += 1
    return report


def _file_stamp(path: Path) -> tuple[int, int, int]:
    st = path.stat()
    return st.st_ino, st.st_size, st.st_mtime_ns


def _last_written(folder: Path, mapping) -> dict[str, Any] | None:
    """The manifest this mapping wrote last into `folder`, kept in memory, while the file is
    still that one (same inode, size and time); None otherwise (read it from disk). Parsing the
    manifest, which names every tile's files and every box, would make each save follow the
    map's size."""
    written = getattr(mapping, "checkpoint_written", None)
    if written is None or written[0] != folder.resolve():
        return None
    try:
        return written[2] if _file_stamp(folder / MANIFEST) == written[1] else None
    except OSError:
        return None


def _referenced(manifest: dict[str, Any]) -> set[str]:
    """Every file a manifest names (and the manifest itself)."""
    return {
        MANIFEST,
        manifest.get("core", {}).get("file", ""),
        *(f["file"] for t in manifest.get("tiles", {}).values() for f in _tile_files(t)),
        *(s["file"] for s in manifest.get("box_shards", {}).values()),
    } - {""}


def _tile_files(entry: dict[str, Any] | None) -> list[dict[str, Any]]:
    """A manifest's tile entry -> its files, base first (version 1: the one base file)."""
    if entry is None:
        return []
    return list(entry["files"]) if "files" in entry else [entry]


def _read(folder: Path, entry: dict[str, Any]) -> bytes:
    name = entry.get("file", "")
    if not isinstance(name, str) or "/" in name or name.startswith("."):
        raise CheckpointError(f"checkpoint manifest names an invalid file {name!r}")
    try:
        data = (folder / name).read_bytes()
    except OSError as exc:
        raise CheckpointError(f"checkpoint file {name} is missing: {exc}") from exc
    if hashlib.sha256(data).hexdigest() != entry.get("sha256"):
        raise CheckpointError(f"checkpoint file {name} does not match its hash in the manifest (corrupt)")
    return data


def load(folder: Path, mapping, digest: str) -> dict[str, Any] | None:
    """Restore `mapping` from the checkpoint in `folder`; returns the saved meta (None: no
    checkpoint there). CheckpointError (mapping unchanged) for one that cannot be restored;
    its message says "another config" when the config digest differs."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    if manifest is None:
        return None
    if manifest.get("config_digest") != digest:
        raise CheckpointError(f"{folder} was written with another config; remove it or use another --out")
    try:
        with np.load(io.BytesIO(_read(folder, manifest["core"])), allow_pickle=False) as z:
            core = {k: z[k] for k in z.files}
        tiles = []
        for name, entry in manifest["tiles"].items():
            parts = [np.load(io.BytesIO(_read(folder, f)), allow_pickle=False) for f in _tile_files(entry)]
            keys = np.sort(np.concatenate(parts)) if len(parts) > 1 else parts[0]  # deltas hold only new keys
            tiles.append((key_from_str(name), keys, int(entry["revision"])))
        shards = []
        for entry in manifest["box_shards"].values():
            with np.load(io.BytesIO(_read(folder, entry)), allow_pickle=False) as z:
                shards.append({k: z[k] for k in z.files})
        mapping.restore_parts(core, tiles, shards)
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError, OSError) as exc:
        raise CheckpointError(f"checkpoint in {folder} cannot be restored: {type(exc).__name__}: {exc}") from exc
    mapping.checkpoint_serial = int(manifest["serial"])
    mapping.world_map.mark_saved()  # as restored: nothing unsaved
    return manifest.get("meta", {})
