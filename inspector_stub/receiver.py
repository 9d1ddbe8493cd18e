"""The Inspector's side of the handover protocol, on one Zenoh session.

An advanced subscriber with history (a late joiner gets the cached latest bundle) and
heartbeat recovery delivers bundle versions; the newest one wins. For it, every tile chunk the
local store lacks is fetched by hash, highest-priority areas first, each reply's hash verified
(by the `MapChunk` decoder and again against the requested hash) and persisted before the next
fetch, so a killed Inspector restarts without refetching what it holds. When every chunk of a
version is held, a `VersionRecord` of what it cost is appended to `versions`,
`on_complete(bundle)` runs and an `Ack` is put.

Given the Explorer's public key(s), only bundles it signed are accepted: an unsigned, altered or
foreign-signed bundle is logged with its reason and counted under that reason in the stats
(`unsigned_bundle`, `bad_signature`, `unknown_signing_key`). The signed bundle pins every chunk
by sha256, so verified bundle + checked hashes authenticate the whole map (docs/security.md).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

from pydantic import BaseModel, Field

from explorer import channels
from explorer.channels import Keys
from explorer.handover.bundle import fetch_order, open_bundle_payload, tile_bounds  # noqa: F401 (re-exported)
from explorer.node_stats import NodeStats, decode_counted
from inspector_stub import rollback
from schema import codec
from schema.errors import SchemaError, SignatureError
from schema.messages import Ack, HandoverBundle, MapChunk, MapTileRef

log = logging.getLogger(__name__)


class ChunkStore(Protocol):
    def has(self, content_hash: str) -> bool: ...

    def put(self, data: bytes) -> str: ...


class VersionRecord(BaseModel):
    """What completing one bundle version took this Inspector process (one per completed
    version, in order; `inspector listen` writes the list to OUT/versions.json).

    A chunk fetched for a version that a newer one superseded before it was complete belongs to
    the record of the next version completed: counted in `fetched` if that version references
    it, else listed in `unused`. So the store before a version holds exactly the `hashes` and
    `unused` of the records before it (plus OUT/chunks as found at start).
    """

    bundle_version: int = Field(description="the version completed")
    tiles: int = Field(description="tile refs the version names (MapTileRef entries)")
    hashes: list[str] = Field(description="distinct chunk content hashes those tiles reference, sorted")
    held: list[str] = Field(
        description="of `hashes`, those already in the store before this process fetched anything for this version "
        "(fetched for an earlier version, or found in OUT/chunks at start), sorted"
    )
    fetched: int = Field(
        description="chunks of this version that crossed the link since the previous completed version "
        "(len(hashes) - len(held) unless one was fetched twice)"
    )
    unused: list[str] = Field(
        default_factory=list,
        description="hashes fetched since the previous completed version that this one "
        "does not reference (a version superseded mid-fetch), sorted",
    )
    assigned_areas: list[int] | None = Field(
        None,
        description="the areas the version assigns to this Inspector by id (schema 1.3 "
        "`assignments`); None: the version assigns none by id",
    )
    planned_areas: list[int] = Field(
        default_factory=list, description="the areas this Inspector planned for the version, its own first"
    )


class InspectorReceiver:
    """Receives bundles and fetches their chunks. `run()` blocks until `stop` is set."""

    def __init__(
        self,
        session,
        keys: Keys,
        store: ChunkStore,
        inspector_id: str,
        on_complete: Callable[[HandoverBundle], None],
        fetch_timeout_s: float = 5.0,
        ack_interval_s: float = 3.0,
        trusted_keys: list | None = None,
        explorer_id: str | None = None,
        accepted_path: Path | None = None,
        max_bundle_age_s: float | None = None,
        announce: bool = True,
    ):
        """`trusted_keys`: the Explorer's Ed25519 public keys (`schema.signing.load_public_key`);
        None or empty accepts unsigned bundles and does not check signatures (a warning says so).
        `explorer_id`: the Explorer those keys belong to and whose handover keys
        (`<explorer>/handover/...`, schema 1.5) it subscribes to; a bundle whose signed bytes
        name another Explorer is refused (`signer_mismatch`). None: it listens on every
        Explorer's bundle key and binds to the first Explorer whose bundle it accepts (one
        Explorer per receiver: `inspector_stub/fleet.py` runs one per Explorer); bundles of
        others are then counted `other_explorer` and dropped. `accepted_path`: where the newest bundle accepted
        per signer is kept across restarts (OUT/accepted_bundles.json); an older one is refused
        as `rollback` (inspector_stub/rollback.py). `max_bundle_age_s`: refuse bundles created
        longer ago (`stale_bundle`); None: no bound. `announce`: declare this Inspector's
        presence token (a fleet's receivers share one, `inspector_stub/fleet.py`)."""
        self.session, self.keys, self.store, self.inspector_id = session, keys, store, inspector_id
        self.on_complete = on_complete
        self.fetch_timeout_s = fetch_timeout_s
        self.ack_interval_s = ack_interval_s
        self._last_ack: tuple[float, HandoverBundle] | None = None
        self.stats = NodeStats("inspector")
        self.trusted_keys = list(trusted_keys or [])
        self.explorer_id = explorer_id
        self._bundle_sender: str | None = None  # explorer_id of the bundle being fetched: chunks must come from it
        self._suspect: set[str] = set()  # hashes a holder answered wrongly: asked of every holder next time
        if not self.trusted_keys:
            log.warning("no trusted Explorer key: bundle signatures are NOT checked")
        self.fetched = 0  # chunks that crossed the link for this process
        self.fetched_keys: list[str] = []  # their tile keys, in the order they arrived (fetch_order)
        self.completed_version = 0
        self.versions: list[VersionRecord] = []  # one per completed version, in order
        self._fetched_since: list[str] = []  # hashes fetched since the last completed version
        self._newest: HandoverBundle | None = None
        self._completed: HandoverBundle | None = None
        self.accepted_path = accepted_path
        self.guard = rollback.RollbackGuard(
            rollback.load(accepted_path) if accepted_path is not None else None, max_age_s=max_bundle_age_s
        )
        self._arrived = threading.Condition()
        self._ack_pub = None  # on `<explorer>/handover/ack/<inspector_id>`, once the Explorer is known
        self._bound: str | None = explorer_id  # the Explorer whose handover this receiver takes
        self._bind_lock = threading.Lock()
        if explorer_id is not None:
            self._declare_ack(explorer_id)
        # last: a cached bundle arrives on Zenoh's thread as soon as the subscriber is declared
        self._subscriber = channels.subscriber(
            session, channels.channel("bundle"), keys, self._on_bundle, explorer=explorer_id
        )
        self._token = channels.token(session, keys, inspector_id, "inspector") if announce else None

    def _declare_ack(self, explorer: str) -> None:
        self._ack_pub = channels.publisher(
            self.session, channels.channel("ack"), self.keys, explorer=explorer, inspector=self.inspector_id
        )

    @property
    def explorer(self) -> str | None:
        """The Explorer this receiver takes the handover of (None: none accepted yet)."""
        return self._bound

    def close(self) -> None:
        for declaration in (self._token, self._ack_pub, self._subscriber):
            if declaration is not None:
                declaration.undeclare()

    def open_bundle(self, payload: bytes, key: str | None = None) -> HandoverBundle | None:
        """A received bundle payload -> the bundle, or None (logged, counted by reason) when it
        is malformed, fails the signature policy, or names its Explorer or mission in ways that
        disagree (the bundle rule of `explorer.channels.BUNDLE`, in that order;
        `explorer.handover.bundle.open_bundle_payload`, which relays use too). `key`: the key
        it came on, whose Explorer the bundle must name (`key_explorer_mismatch`)."""
        try:
            key_explorer = channels.parse_key(key).explorer if key is not None else None
        except ValueError:
            self.stats.count_error("unknown_key")
            log.warning("%s: dropped a bundle on %s: not a bundle key", self.stats.node, key)
            return None
        try:
            decoded, key_id = open_bundle_payload(
                payload, self.trusted_keys, self.keys.mission, self.explorer_id, key_explorer
            )
            self._check_rollback(decoded.message, key_id or rollback.UNSIGNED)
        except SignatureError as exc:
            self.stats.count_error(exc.reason)
            log.warning("%s: rejected a bundle: %s", self.stats.node, exc)
            return None
        except SchemaError as exc:
            self.stats.count_error(type(exc).__name__)
            log.warning("%s: dropped a bundle: %s: %s", self.stats.node, type(exc).__name__, exc)
            return None
        self.stats.count_in(len(payload), lag_s=max(time.time() - decoded.envelope.stamp_ns * 1e-9, 0.0))
        return decoded.message  # type: ignore[return-value]

    def _check_rollback(self, bundle: HandoverBundle, key_id: str) -> None:
        """Refuse a bundle older than the newest accepted from its signer (or too old), else
        record it as the newest. Raises SignatureError with the reason."""
        refusal = self.guard.refusal(bundle, key_id, time.time_ns())
        if refusal is not None:
            raise SignatureError(*refusal)
        if self.guard.accept(bundle, key_id) and self.accepted_path is not None:
            rollback.save(self.accepted_path, self.guard.accepted())

    def _on_bundle(self, sample) -> None:
        bundle = self.open_bundle(sample.payload.to_bytes(), str(sample.key_expr))
        if bundle is None or not self._bind(bundle.explorer_id):
            return
        with self._arrived:
            if rollback.is_newer(bundle, self._newest):
                self._newest = bundle
                self._arrived.notify_all()

    def _bind(self, explorer: str) -> bool:
        """Whether a verified bundle of `explorer` is this receiver's: its own Explorer's, or
        the first one's an unbound receiver accepts (it then acks on that Explorer's key)."""
        with self._bind_lock:
            if self._bound is None:
                self._bound = explorer
                self._declare_ack(explorer)
                log.info("%s: takes the handover of Explorer %s", self.stats.node, explorer)
            if explorer != self._bound:
                self.stats.count_error("other_explorer")
                return False
            return True

    def _fetch(self, tile: MapTileRef) -> bool:
        """One chunk by hash; True when it is verified and persisted. Zenoh asks the nearest
        holder that answers for the key completely (a relay or the Explorer, docs/relay.md);
        once a reply for this hash failed its check, it is asked of every holder at once."""
        if tile.content_hash not in self._suspect and self._fetch_from(tile, ask_all=False):
            return True
        return tile.content_hash in self._suspect and self._fetch_from(tile, ask_all=True)

    def _fetch_from(self, tile: MapTileRef, ask_all: bool) -> bool:
        for reply in channels.get(
            self.session,
            channels.channel("chunk"),
            self.keys,
            timeout_s=self.fetch_timeout_s,
            explorer=self._bundle_sender,
            content_hash=tile.content_hash,
            **({"ask_all": True} if ask_all else {}),
        ):
            if reply.ok is None:
                self.stats.count_error("chunk_reply_error")
                continue
            if self.take_chunk(tile, reply.ok.payload.to_bytes()):
                return True
        return False

    def take_chunk(self, tile: MapTileRef, blob: bytes) -> bool:
        """One encoded `MapChunk` answered for `tile`; True when it is verified and persisted.
        A corrupt chunk, one of another hash or from another Explorer than the bundle's is
        counted and dropped (fetched again on the next pass)."""
        decoded = decode_counted(blob, MapChunk, self.stats)
        if decoded is None:
            self._suspect.add(tile.content_hash)  # asked of every holder next (`_fetch`)
            return False
        chunk: MapChunk = decoded.message  # type: ignore[assignment]
        if chunk.content_hash != tile.content_hash:
            self.stats.count_error("chunk_hash_mismatch")
            self._suspect.add(tile.content_hash)
            return False
        if self._bundle_sender is not None and decoded.envelope.sender != self._bundle_sender:
            self.stats.count_error("chunk_sender_mismatch")
            self._suspect.add(tile.content_hash)
            log.warning(
                "%s: dropped chunk %s from %r: the bundle is %r's",
                self.stats.node,
                tile.content_hash[:12],
                decoded.envelope.sender,
                self._bundle_sender,
            )
            return False
        self.store.put(chunk.data)
        self._suspect.discard(tile.content_hash)
        self.fetched += 1
        self.fetched_keys.append(tile.tile_key)
        self._fetched_since.append(tile.content_hash)
        return True

    def run(self, stop: threading.Event, retry_s: float = 0.5) -> None:
        while not stop.is_set():
            with self._arrived:
                if self._newest is None or not rollback.is_newer(self._newest, self._completed):
                    self._arrived.wait(timeout=0.5)
                    # Re-ack now and then: an ack put while the link was down is lost.
                    if self._last_ack and time.monotonic() - self._last_ack[0] > self.ack_interval_s:
                        self._ack(self._last_ack[1])
                    continue
                bundle = self._newest
            self._bundle_sender = bundle.explorer_id
            missing = [t for t in fetch_order(bundle) if not self.store.has(t.content_hash)]
            for tile in missing:
                if stop.is_set() or (self._newest is not bundle):
                    break  # a newer version arrived: its tile list decides what to fetch
                if not self._fetch(tile):
                    time.sleep(retry_s)  # link down or Explorer away: try again later
            if all(self.store.has(t.content_hash) for t in bundle.tiles):
                self.versions.append(self._record(bundle))
                self.on_complete(bundle)
                self.completed_version = bundle.bundle_version
                self._completed = bundle
                self._ack(bundle)
                log.info(
                    "holds bundle v%d (%d tiles, %d fetched by this process); acked",
                    bundle.bundle_version,
                    len(bundle.tiles),
                    self.fetched,
                )

    def _record(self, bundle: HandoverBundle) -> VersionRecord:
        """The record of `bundle`, just completed; starts the count for the next version."""
        hashes = {t.content_hash for t in bundle.tiles}
        fetched = self._fetched_since
        self._fetched_since = []
        return VersionRecord(
            bundle_version=bundle.bundle_version,
            tiles=len(bundle.tiles),
            hashes=sorted(hashes),
            held=sorted(hashes - set(fetched)),
            fetched=sum(1 for h in fetched if h in hashes),
            unused=sorted(set(fetched) - hashes),
        )

    def _ack(self, bundle: HandoverBundle) -> None:
        ack = Ack(
            inspector_id=self.inspector_id,
            mission_id=bundle.mission_id,
            bundle_version=bundle.bundle_version,
            tiles_held=[t.content_hash for t in bundle.tiles],
            complete=True,
        )
        blob = codec.encode(
            ack,
            mission_id=self.keys.mission,
            sender=self.inspector_id,
            seq=bundle.bundle_version,
            stamp_ns=time.time_ns(),
        )
        self._ack_pub.put(blob)
        self._last_ack = (time.monotonic(), bundle)
        self.stats.count_out(len(blob))
