"""The Explorer's side of the handover protocol, on one Zenoh session.

* Bundles go out on an advanced publisher with a cache of the latest sample, heartbeat-based
  sample-miss detection and publisher detection, so an Inspector that joins late or comes back
  after an outage gets the newest version without the Explorer re-publishing.
* Chunks are served by content hash from a queryable declared *complete* on
  `<explorer>/handover/chunk/*`: the reply is a `MapChunk` (its hash re-checked by every decoder).
* Acks from Inspectors are collected; presence is a liveliness token.
* With a signing key every bundle goes out as a `SignedBundle` (Ed25519 over the encoded
  bundle, `schema/signing.py`), so an Inspector can refuse one that the Explorer did not make.

The map tiling and the chunk store live beside this module; this one only moves bytes.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Protocol

from explorer import channels
from explorer.channels import Keys
from explorer.config import BudgetConfig
from explorer.handover.budget import Budgets, handover_budgets
from explorer.node_stats import NodeStats, decode_counted
from schema import codec, signing
from schema.messages import Ack, HandoverBundle, MapChunk

log = logging.getLogger(__name__)


class ChunkSource(Protocol):
    def has(self, content_hash: str) -> bool: ...

    def get(self, content_hash: str) -> bytes: ...


class HandoverService:
    """Publishes bundles and serves their chunks. Use as a context manager around a session."""

    on_ack: Callable[[Ack], None] | None = None  # see __init__

    def __init__(
        self,
        session,
        keys: Keys,
        store: ChunkSource,
        explorer_id: str,
        heartbeat_s: float | None = None,
        stats: NodeStats | None = None,
        signing_key=None,
        on_ack: Callable[[Ack], None] | None = None,
        budgets: Budgets | None = None,
    ):
        """`signing_key`: an Ed25519 private key (`schema.signing.load_private_key`), or None to
        publish unsigned bundles (only Inspectors without a trusted key accept those).
        `heartbeat_s`: the bundle publisher's heartbeat; None: the channel table's. `budgets`:
        the per-identity budgets acks and chunk queries spend (explorer/handover/budget.py);
        None: the defaults of `config.BudgetConfig`. `on_ack(ack)`: called for each accepted
        ack (the handover node's presence: behind relays an ack is all that reaches the
        Explorer of an Inspector)."""
        self.session, self.keys, self.store, self.explorer_id = session, keys, store, explorer_id
        self.signing_key = signing_key
        self.on_ack = on_ack
        self.stats = stats or NodeStats("handover")
        self.budgets = budgets or handover_budgets(BudgetConfig())
        self.acks: dict[str, Ack] = {}
        self.latest: HandoverBundle | None = None
        self._seq = 0
        self._lock = threading.Lock()
        # (1.5) every key under this Explorer's name: `<explorer_id>/handover/...`
        self._publisher = channels.publisher(
            session, channels.channel("bundle"), keys, heartbeat_s=heartbeat_s, explorer=explorer_id
        )
        self._chunks = channels.queryable(
            session, channels.channel("chunk"), keys, self._serve_chunk, key=keys.chunk(explorer_id)
        )
        self._ack_sub = channels.subscriber(
            session, channels.channel("ack"), keys, self._on_ack, key=keys.ack(explorer_id)
        )
        self._token = channels.token(session, keys, explorer_id, "handover")

    def __enter__(self) -> HandoverService:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for declaration in (self._token, self._ack_sub, self._chunks, self._publisher):
            declaration.undeclare()

    def _next_seq(self) -> int:
        with self._lock:
            self._seq += 1
            return self._seq

    def publish(self, bundle: HandoverBundle) -> int:
        """Put one bundle version; every tile it names must already be in the store."""
        missing = [t.content_hash for t in bundle.tiles if not self.store.has(t.content_hash)]
        if missing:
            raise ValueError(
                f"bundle v{bundle.bundle_version} names {len(missing)} chunks the store lacks, e.g. {missing[0][:12]}"
            )
        seq, stamp = self._next_seq(), time.time_ns()
        blob = codec.encode(bundle, mission_id=self.keys.mission, sender=self.explorer_id, seq=seq, stamp_ns=stamp)
        if self.signing_key is not None:
            blob = codec.encode(
                signing.sign(blob, self.signing_key),
                mission_id=self.keys.mission,
                sender=self.explorer_id,
                seq=seq,
                stamp_ns=stamp,
            )
        self._publisher.put(blob)
        self.latest = bundle
        self.stats.count_out(len(blob))
        log.info(
            "published bundle v%d: %d polygons, %d tiles, %d bytes%s",
            bundle.bundle_version,
            len(bundle.polygons),
            len(bundle.tiles),
            len(blob),
            f", signed by key {signing.key_id(self.signing_key)}" if self.signing_key is not None else ", unsigned",
        )
        return len(blob)

    def _serve_chunk(self, query) -> None:
        content_hash = str(query.key_expr).rsplit("/", 1)[-1]
        if not self.budgets.allow("chunk_query", content_hash[:64]):
            self.stats.count_error("chunk_rate_limited")
            query.reply_err(f"chunk {content_hash[:64]}: asked too often, try again later".encode())
            return
        try:
            if not self.store.has(content_hash):
                self.stats.count_error("unknown_chunk")
                query.reply_err(f"no chunk {content_hash}".encode())
                return
            data = self.store.get(content_hash)
            blob = codec.encode(
                MapChunk(content_hash=content_hash, data=data),
                mission_id=self.keys.mission,
                sender=self.explorer_id,
                seq=self._next_seq(),
                stamp_ns=time.time_ns(),
            )
        except Exception as exc:  # a bad request or a corrupt file must not stop the service
            self.stats.count_error(type(exc).__name__)
            log.warning("chunk %s not served: %s", content_hash[:12], exc)
            # what was wrong, never the exception's text: it can name the store's path on this host
            query.reply_err(f"chunk {content_hash[:64]} not served ({type(exc).__name__})".encode())
            return
        channels.reply(query, channels.channel("chunk"), self.keys.chunk(self.explorer_id, content_hash), blob)
        self.stats.count_out(len(blob))

    def _on_ack(self, sample) -> None:
        self.take_ack(str(sample.key_expr), sample.payload.to_bytes())

    def take_ack(self, key: str, blob: bytes) -> None:
        """An encoded `Ack` put on `key`. The router proves only that the sender may put on this
        key (`<explorer>/handover/ack/<its CN>`); an ack that names another Inspector inside is refused
        (`ack_name_mismatch`, ...), counted. Its budget is the key's Inspector's, spent before
        the ack is decoded (`ack_rate_limited`)."""
        if not self.budgets.allow("ack", key.rsplit("/", 1)[-1]):
            self.stats.count_error("ack_rate_limited")
            return
        decoded = decode_counted(blob, Ack, self.stats, key=key)
        if decoded is not None:
            ack: Ack = decoded.message  # type: ignore[assignment]
            held = self.acks.get(ack.inspector_id)
            if held is not None and held.bundle_version > ack.bundle_version:
                # A relay's cached ack can arrive after a newer one came straight: keep the newest.
                return
            self.acks[ack.inspector_id] = ack
            if self.on_ack is not None:
                self.on_ack(ack)
            log.info(
                "ack from %s: v%d, %d tiles, complete=%s",
                ack.inspector_id,
                ack.bundle_version,
                len(ack.tiles_held),
                ack.complete,
            )
