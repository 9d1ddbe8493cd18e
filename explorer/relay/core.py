"""A breadcrumb relay's bookkeeping, without Zenoh: which signed bundle versions it keeps,
which chunks it still needs and in what order, what it may evict, and the newest ack of each
Inspector. `explorer.relay.node` moves the bytes.

Layout under the relay's STORE folder::

    bundles/v<version>-<h>.msgpack  a kept version (h: its payload's sha256, 12 digits): the
                                 `SignedBundle` message exactly as received
    chunks/                      the content-addressed chunk store (`ChunkStore`)
    acks/<inspector>.msgpack     the newest `Ack` of that Inspector, exactly as received
    stats/relay.json             `RelayStatus` (written by the node)

Why a relay can be trusted with nothing: a bundle is kept only after its Ed25519 signature
verifies against the Explorer's public key (`open_bundle_payload`, the Inspector's own check),
and a chunk only when its bytes hash to the value that signed bundle names. Whatever a relay
serves, the Inspector checks the same way, so a relay that alters a byte is refused downstream.
Everything here is written with `write_atomic` or the chunk store's rename, so a relay killed
with -9 restarts from what it holds and fetches none of it again.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from explorer.channels import Keys, parse_key
from explorer.config import RelayConfig
from explorer.files import write_atomic
from explorer.handover.bundle import fetch_order, is_newer, open_bundle_payload  # the Inspector's order of versions
from explorer.handover.chunk_store import ChunkCorruptError, ChunkNotFoundError, ChunkStore, check_chunk_id
from explorer.node_stats import NodeStats, decode_counted
from schema import codec
from schema.errors import SchemaError, SignatureError
from schema.messages import Ack, HandoverBundle, MapChunk

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class KeptVersion:
    """One signed version the relay holds: `payload` is the `SignedBundle` message as the
    Explorer sent it (re-published byte for byte), `bundle` the verified inner bundle."""

    version: int
    payload: bytes
    bundle: HandoverBundle

    @property
    def hashes(self) -> set[str]:
        return {t.content_hash for t in self.bundle.tiles}

    @property
    def file_name(self) -> str:
        return f"v{self.version}-{hashlib.sha256(self.payload).hexdigest()[:12]}.msgpack"


def _newest_first(a: KeptVersion, b: KeptVersion) -> int:
    """Versions of one run (`run_epoch`) by number, of two runs by creation time."""
    return -1 if is_newer(a.bundle, b.bundle) else 1 if is_newer(b.bundle, a.bundle) else 0


@dataclass(frozen=True)
class HeldAck:
    inspector_id: str
    bundle_version: int
    key: str
    payload: bytes  # the Ack message exactly as the Inspector (or a downstream relay) put it


class RelayCore:
    """Thread-safe: bundle and ack callbacks run on Zenoh's threads, fetches on the node's."""

    def __init__(
        self,
        store_dir: Path,
        config: RelayConfig,
        keys: Keys,
        trusted_keys: list,
        explorer_id: str | None = None,
        stats: NodeStats | None = None,
    ):
        """`trusted_keys`: the Explorer's Ed25519 public keys (at least one: a relay keeps only
        signed bundles); `explorer_id`: the Explorer they belong to (None: the name the signed
        bundle gives)."""
        if not trusted_keys:
            raise ValueError("a relay keeps only bundles the Explorer signed: give its public key")
        self.root = Path(store_dir)
        self.config, self.keys = config, keys
        self.trusted_keys, self.explorer_id = list(trusted_keys), explorer_id
        self.stats = stats or NodeStats("relay")
        self.store = ChunkStore(self.root / "chunks")
        self._bundles_dir = self.root / "bundles"
        self._acks_dir = self.root / "acks"
        for d in (self._bundles_dir, self._acks_dir):
            d.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self.kept: list[KeptVersion] = []  # newest first
        self.acks: dict[str, HeldAck] = {}
        self.counters = dict.fromkeys(
            (
                "chunks_fetched",
                "bytes_fetched",
                "chunks_served",
                "bytes_served",
                "bundles_kept",
                "evicted",
                "acks_forwarded",
            ),
            0,
        )
        self._sizes: dict[str, int] = {}  # chunk id -> bytes on disk, of every chunk held
        self._seq = 0
        self._full_reported = False
        self._load()

    # --- state on disk -----------------------------------------------------------------------

    def _load(self) -> None:
        for path in sorted(self._bundles_dir.glob("v*.msgpack")):
            try:
                decoded, _ = open_bundle_payload(
                    path.read_bytes(), self.trusted_keys, self.keys.mission, self.explorer_id
                )
            except SchemaError as exc:  # torn, foreign, or signed by a key no longer trusted
                self.stats.count_error("stored_bundle_refused")
                log.warning("relay: removing %s: %s", path, exc)
                path.unlink(missing_ok=True)
                continue
            bundle: HandoverBundle = decoded.message  # type: ignore[assignment]
            self.kept.append(KeptVersion(bundle.bundle_version, path.read_bytes(), bundle))
        self.kept.sort(key=functools.cmp_to_key(_newest_first))
        for old in self.kept[self.config.keep_versions :]:
            (self._bundles_dir / old.file_name).unlink(missing_ok=True)
        del self.kept[self.config.keep_versions :]
        # acks are kept by Inspector under the relayed Explorer's keys: without its name, none
        for path in sorted(self._acks_dir.glob("*.msgpack")) if self.explorer_id is not None else []:
            inspector = path.stem
            try:
                key = self.keys.ack(self.explorer_id, inspector)
            except ValueError:
                path.unlink(missing_ok=True)
                continue
            self._take_ack(key, path.read_bytes(), persist=False)
        for h in self.store.list():
            self._sizes[h] = self.store.path(h).stat().st_size
        self.evict()
        if self.kept:
            log.info(
                "relay: restarted with v%s, %d chunks (%d bytes) held, %d acks",
                ",".join(str(k.version) for k in self.kept),
                len(self._sizes),
                sum(self._sizes.values()),
                len(self.acks),
            )

    # --- bundles -----------------------------------------------------------------------------

    @property
    def newest(self) -> KeptVersion | None:
        with self._lock:
            return self.kept[0] if self.kept else None

    def offer_bundle(self, payload: bytes) -> KeptVersion | None:
        """A bundle payload from any neighbour. Kept (persisted, returned: the node re-publishes
        it) when its signature and names verify and it is newer than every version held; an
        older or equal version returns None silently (a neighbour's echo), a refused one is
        counted under its reason. Newer is the Inspector's order (`bundle.is_newer`): by
        version within one run of the Explorer (`run_epoch`), by creation time across runs."""
        try:
            decoded, _ = open_bundle_payload(payload, self.trusted_keys, self.keys.mission, self.explorer_id)
        except SignatureError as exc:
            self.stats.count_error(exc.reason)
            log.warning("relay: refused a bundle: %s", exc)
            return None
        except SchemaError as exc:
            self.stats.count_error(type(exc).__name__)
            log.warning("relay: dropped a bundle: %s: %s", type(exc).__name__, exc)
            return None
        bundle: HandoverBundle = decoded.message  # type: ignore[assignment]
        with self._lock:
            if self.kept and not is_newer(bundle, self.kept[0].bundle):
                return None
            kept = KeptVersion(bundle.bundle_version, bytes(payload), bundle)
            write_atomic(self._bundles_dir / kept.file_name, kept.payload)
            self.kept.insert(0, kept)
            for old in self.kept[self.config.keep_versions :]:
                (self._bundles_dir / old.file_name).unlink(missing_ok=True)
            del self.kept[self.config.keep_versions :]
            self.counters["bundles_kept"] += 1
            self.stats.count_in(len(payload))
            self._full_reported = False
        log.info("relay: keeps bundle v%d (%d tiles)", kept.version, len(bundle.tiles))
        self.evict()
        return kept

    # --- chunks ------------------------------------------------------------------------------

    def wanted(self) -> list[str]:
        """Chunk ids to fetch, in order: the newest version's missing tiles in its priority
        order (`fetch_order`, the Inspector's), then each older kept version's. Stops where the
        store's byte bound would be passed by the tiles' announced sizes (counted once per
        version as `store_full`)."""
        with self._lock:
            order: list[str] = []
            budget = self.config.max_store_bytes - sum(self._sizes.values())
            seen: set[str] = set()
            for kept in self.kept:
                for tile in fetch_order(kept.bundle):
                    h = tile.content_hash
                    if h in seen or h in self._sizes:
                        continue
                    seen.add(h)
                    if tile.n_bytes > budget:
                        if kept is self.kept[0] and not self._full_reported:
                            self._full_reported = True
                            self.stats.count_error("store_full")
                            log.warning(
                                "relay: v%d does not fit max_store_bytes=%d: its lower-priority tiles are not fetched",
                                kept.version,
                                self.config.max_store_bytes,
                            )
                        return order
                    budget -= tile.n_bytes
                    order.append(h)
            return order

    def complete(self) -> bool:
        newest = self.newest
        return newest is not None and all(h in self._sizes for h in newest.hashes)

    def take_chunk(self, content_hash: str, payload: bytes) -> bool:
        """A chunk reply from upstream for `content_hash`: stored when it decodes as a
        `MapChunk` of that hash (the decoder re-hashes the data) and a kept version names it.
        Refusals are counted (`chunk_hash_mismatch`, the decoder's error type)."""
        decoded = decode_counted(payload, MapChunk, self.stats)
        if decoded is None:
            return False
        chunk: MapChunk = decoded.message  # type: ignore[assignment]
        if chunk.content_hash != content_hash:
            self.stats.count_error("chunk_hash_mismatch")
            return False
        with self._lock:
            if not any(content_hash in k.hashes for k in self.kept):
                self.stats.count_error("chunk_not_wanted")
                return False
            if content_hash in self._sizes:
                return True
            self.store.put(chunk.data)
            self._sizes[content_hash] = len(chunk.data)
            self.counters["chunks_fetched"] += 1
            self.counters["bytes_fetched"] += len(chunk.data)
        self.evict()
        return True

    def chunk_reply(self, content_hash: str) -> bytes | None:
        """The `MapChunk` message to answer a query for `content_hash` with, or None when the
        relay does not hold it intact (a corrupt file is removed by the store and fetched
        again). The envelope names the bundle's Explorer as sender, as the Explorer's own reply
        does: the Inspector checks the hash the signed bundle names, not who relayed it."""
        try:
            check_chunk_id(content_hash)
            data = self.store.get(content_hash)
        except ChunkCorruptError:
            with self._lock:
                self._sizes.pop(content_hash, None)
            self.stats.count_error("stored_chunk_corrupt")
            log.warning("relay: chunk %s was corrupt on disk: removed, fetched again", content_hash[:12])
            return None
        except (ChunkNotFoundError, ValueError):
            return None
        newest = self.newest
        sender = newest.bundle.explorer_id if newest is not None else (self.explorer_id or "explorer")
        with self._lock:
            self._seq += 1
            seq = self._seq
            self.counters["chunks_served"] += 1
            self.counters["bytes_served"] += len(data)
        blob = codec.encode(
            MapChunk(content_hash=content_hash, data=data),
            mission_id=self.keys.mission,
            sender=sender,
            seq=seq,
            stamp_ns=time.time_ns(),
        )
        self.stats.count_out(len(blob))
        return blob

    def evict(self) -> int:
        """Remove chunks no kept version references; while the store is still above its bound,
        drop the oldest kept version (never the newest) and remove what only it referenced.
        Returns the number of chunks removed."""
        removed = 0
        with self._lock:
            while True:
                referenced = set().union(*(k.hashes for k in self.kept)) if self.kept else set()
                for h in [h for h in self._sizes if h not in referenced]:
                    self.store.remove(h)
                    del self._sizes[h]
                    removed += 1
                if sum(self._sizes.values()) <= self.config.max_store_bytes or len(self.kept) <= 1:
                    break
                old = self.kept.pop()
                (self._bundles_dir / old.file_name).unlink(missing_ok=True)
                log.info("relay: dropped v%d to stay within max_store_bytes", old.version)
            self.counters["evicted"] += removed
        return removed

    def held(self) -> set[str]:
        """Ids of the chunks held (not re-hashed: a corrupt one is found when it is served)."""
        with self._lock:
            return set(self._sizes)

    def held_bytes(self) -> int:
        with self._lock:
            return sum(self._sizes.values())

    # --- acks --------------------------------------------------------------------------------

    def offer_ack(self, key: str, payload: bytes) -> HeldAck | None:
        """An ack from downstream (an Inspector, or a relay forwarding one). Kept and returned
        (the node forwards it upstream) when it passes the ack rule of IDENTITY_RULES (the key's
        Inspector is the one the ack names) and is newer than the one held for that Inspector."""
        return self._take_ack(key, payload, persist=True)

    def _take_ack(self, key: str, payload: bytes, persist: bool) -> HeldAck | None:
        decoded = decode_counted(payload, Ack, self.stats, key=key)
        if decoded is None:
            return None
        ack: Ack = decoded.message  # type: ignore[assignment]
        with self._lock:
            held = self.acks.get(ack.inspector_id)
            if held is not None and held.bundle_version >= ack.bundle_version:
                return None
            new = HeldAck(ack.inspector_id, ack.bundle_version, key, bytes(payload))
            self.acks[ack.inspector_id] = new
        if persist:
            write_atomic(self._acks_dir / f"{parse_key(key).robot}.msgpack", new.payload)
            log.info("relay: holds %s's ack of v%d", ack.inspector_id, ack.bundle_version)
        return new

    def acks_to_forward(self) -> list[HeldAck]:
        with self._lock:
            return sorted(self.acks.values(), key=lambda a: a.inspector_id)

    def count_forwarded(self, n: int) -> None:
        with self._lock:
            self.counters["acks_forwarded"] += n

    # --- status --------------------------------------------------------------------------------

    def status_fields(self) -> dict:
        """The relay's part of `RelayStatus` (the node adds the process counters)."""
        with self._lock:
            newest = self.kept[0] if self.kept else None
            return {
                "bundle_version": newest.version if newest else 0,
                "kept_versions": [k.version for k in self.kept],
                "chunks_held": len(self._sizes),
                "store_bytes": sum(self._sizes.values()),
                "max_store_bytes": self.config.max_store_bytes,
                "wanted": len(self.wanted()),
                "complete": self.complete(),
                "acks": {i: a.bundle_version for i, a in sorted(self.acks.items())},
                **self.counters,
            }
