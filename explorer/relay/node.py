"""`explorer relay`: a breadcrumb relay's Zenoh shell around `RelayCore` (docs/relay.md).

One Python Zenoh session in router mode connects to the upstream hop (the Explorer's router or
another relay) and listens for the downstream hop (Inspectors, further relays). Zenoh routes
across the relay while a path exists, but keeps nothing once it is gone (BRIEF section 6), so
the relay holds the handover itself:

* bundles: an advanced subscriber (history, heartbeat recovery: a neighbour's cached bundle
  arrives when its hop comes up) hands each payload to the core; a newer verified version is
  re-published byte for byte on the relay's own advanced publisher (cache of 1), so the next
  hop and late Inspectors get it from here;
* chunks: a worker asks upstream for every chunk the core wants (newest version first, in its
  priority order, `fetches_in_flight` at a time, one `MapChunk` per query: every message stays
  chunk-sized); for every chunk it holds the relay declares a *complete* queryable on that
  chunk's key, so Zenoh sends a query for it to the nearest holder (this relay, or one nearer)
  rather than across every hop to the Explorer; queries for chunks it lacks go on upstream;
* acks: a subscriber caches each Inspector's newest ack; they are put again when a neighbour
  session comes up and every `relay.ack_repeat_s`, so the Explorer learns what each holds;
* status: `RelayStatus` on the stats channel (`<relay id>/stats/relay`) and in STORE/stats/relay.json.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from explorer import channels, notify
from explorer.acl import handover_acl, size_filters
from explorer.channels import Keys
from explorer.config import MissionConfig
from explorer.files import write_atomic
from explorer.node_stats import NodeStats
from explorer.relay.core import RelayCore
from explorer.status import RelayStatus
from explorer.transport import TlsFiles, connect_retry, open_session

log = logging.getLogger(__name__)


class RelayNode:
    def __init__(
        self,
        config: MissionConfig,
        upstream: str,
        listen: str,
        store: Path,
        trusted_keys: list,
        relay_id: str = "relay-1",
        explorer_id: str | None = None,
        tls: TlsFiles | None = None,
    ):
        """`relay_id`: its name in keys (presence, stats) and, with TLS, its certificate's
        common name; `explorer_id`: the Explorer the trusted keys belong to (default the
        config's robot_id)."""
        self.config, self.upstream, self.listen = config, upstream, listen
        self.relay_id, self.tls = relay_id, tls
        if tls is not None and tls.common_name() != relay_id:
            raise ValueError(
                f"{tls.certificate}: common name {tls.common_name()!r}, but the relay's id is {relay_id!r}"
            )
        self.keys = Keys(config.mission_id)
        self.explorer_id = explorer_id or config.robot_id  # (1.5) the Explorer whose handover keys it relays
        self.stats = NodeStats("relay")
        self.store_dir = Path(store)
        self.core = RelayCore(
            self.store_dir,
            config.relay,
            self.keys,
            trusted_keys,
            explorer_id=self.explorer_id,
            stats=self.stats,
        )
        self.stats_path = self.store_dir / "stats" / "relay.json"
        self.stats_path.parent.mkdir(parents=True, exist_ok=True)
        self._publisher = None
        self._session = None
        self._serving: dict[str, object] = {}  # chunk id -> its complete queryable
        self._suspect: set[str] = set()  # chunks a holder answered wrongly: asked of every holder next
        self._republished = 0
        self._hops_up = 0
        self._new_bundle = threading.Event()

    # --- callbacks (Zenoh's threads) ---------------------------------------------------------

    def on_bundle(self, sample) -> None:
        kept = self.core.offer_bundle(sample.payload.to_bytes())
        if kept is not None:
            self._republish()
            self._new_bundle.set()

    def _republish(self) -> None:
        newest = self.core.newest
        if newest is not None and self._publisher is not None:
            self._publisher.put(newest.payload)
            self._republished += 1
            self.stats.count_out(len(newest.payload))

    def on_chunk_query(self, query) -> None:
        content_hash = str(query.key_expr).rsplit("/", 1)[-1]
        try:
            blob = self.core.chunk_reply(content_hash)
            if blob is not None:  # lost (corrupt on disk): no reply; its queryable goes on the next turn
                channels.reply(
                    query, channels.channel("relay_chunk"), self.keys.chunk(self.explorer_id, content_hash), blob
                )
        finally:
            # Finalise the query now, not when Python collects it: undeclaring a queryable waits
            # for its queries to end.
            query.drop()

    def sync_queryables(self) -> None:
        """One complete queryable per chunk held: declared when a chunk comes in, undeclared
        when it is evicted or found corrupt."""
        held = self.core.held()
        for h in sorted(set(self._serving) - held):
            self._serving.pop(h).undeclare()
        for h in sorted(held - set(self._serving)):
            self._serving[h] = channels.queryable(
                self._session,
                channels.channel("relay_chunk"),
                self.keys,
                self.on_chunk_query,
                explorer=self.explorer_id,
                content_hash=h,
            )

    def on_ack(self, sample) -> None:
        held = self.core.offer_ack(str(sample.key_expr), sample.payload.to_bytes())
        if held is not None and self._session is not None:
            self._forward([held])

    def _forward(self, acks) -> None:
        for held in acks:
            channels.put(self._session, channels.channel("ack"), None, held.payload, key=held.key)
        self.core.count_forwarded(len(acks))

    # --- status ------------------------------------------------------------------------------

    def status(self) -> RelayStatus:
        return RelayStatus(
            **self.stats.as_dict(),
            robot=self.relay_id,
            **self.core.status_fields(),
            bundles_republished=self._republished,
            hops_up=self._hops_up,
        )

    def write_status(self) -> None:
        write_atomic(self.stats_path, json.dumps(self.status().as_wire(), indent=1).encode())

    # --- the loop ------------------------------------------------------------------------------

    def _fetch_one(self, content_hash: str) -> bool:
        """One chunk from the nearest holder; after a reply that failed its check, from all."""
        try:
            replies = channels.get(
                self._session,
                channels.channel("chunk"),
                self.keys,
                timeout_s=self.config.relay.fetch_timeout_s,
                explorer=self.explorer_id,
                content_hash=content_hash,
                ask_all=content_hash in self._suspect,
            )
            for reply in replies:
                if reply.ok is None:
                    continue  # the Explorer's "no such chunk"; another replier may hold it
                if self.core.take_chunk(content_hash, reply.ok.payload.to_bytes()):
                    self._suspect.discard(content_hash)
                    return True
                self._suspect.add(content_hash)
        except Exception as exc:  # noqa: BLE001 - the session is closing, or a hop dropped mid-query
            self.stats.count_error(f"fetch_{type(exc).__name__}")
            log.debug("relay: fetch of %s failed: %s", content_hash[:12], exc)
        return False

    def fetch_round(self, pool: ThreadPoolExecutor, stop: threading.Event) -> int:
        """Fetch what the core wants, `fetches_in_flight` at a time; a newer bundle or `stop`
        ends the round (the next one follows the new version's order). Returns chunks stored."""
        got = 0
        wanted = self.core.wanted()
        batch = self.config.relay.fetches_in_flight
        version = self.core.newest.version if self.core.newest else 0
        for start in range(0, len(wanted), batch):
            results = list(pool.map(self._fetch_one, wanted[start : start + batch]))
            got += sum(results)
            if not any(results):
                break  # upstream away or nobody holds them yet: try again after retry_s
            if stop.is_set() or (self.core.newest and self.core.newest.version != version):
                break
        return got

    def _neighbours(self) -> set[str]:
        try:
            return {str(z) for z in self._session.info.routers_zid()} | {str(z) for z in self._session.info.peers_zid()}
        except Exception:  # noqa: BLE001 - closing
            return set()

    def run(self, stop: threading.Event) -> None:
        nodes = self.config.nodes
        acl = (
            handover_acl(nodes.explorer_identities, nodes.inspector_identities, {"relay": nodes.relay_identities})
            if nodes.access_control
            else None
        )
        self._session = None
        log.info(
            "relay %s: upstream %s, listening on %s, mission %s, store %s (bound %d bytes)",
            self.relay_id,
            self.upstream,
            self.listen,
            self.keys.mission,
            self.store_dir,
            self.config.relay.max_store_bytes,
        )
        with open_session(
            mode="router",
            connect=[self.upstream],
            listen=[self.listen],
            tls=self.tls,
            access_control=acl,
            base=nodes.zenoh_config,
            # dial upstream for ever; drop oversized puts and queries of downstream peers itself
            extra_json5={**connect_retry(), "low_pass_filter": size_filters()},
        ) as session:
            self._session = session
            self._publisher = channels.publisher(
                session, channels.channel("bundle"), self.keys, explorer=self.explorer_id
            )
            declarations = [
                self._publisher,
                channels.subscriber(
                    session, channels.channel("bundle"), self.keys, self.on_bundle, explorer=self.explorer_id
                ),
                channels.subscriber(
                    session, channels.channel("ack"), self.keys, self.on_ack, key=self.keys.ack(self.explorer_id)
                ),
                channels.queryable(
                    session,
                    channels.channel("stats"),
                    self.keys,
                    lambda q: channels.reply(
                        q,
                        channels.channel("stats"),
                        self.keys.stats(self.relay_id, "relay"),
                        json.dumps(self.status().as_wire()),
                    ),
                    robot=self.relay_id,
                    node="relay",
                ),
                channels.token(session, self.keys, self.relay_id, "relay"),
            ]
            self.sync_queryables()
            self._republish()  # a restarted relay offers what it kept at once
            # Ready with the session open and everything declared, whether or not the upstream is in
            # range (deploy/systemd/persephone-relay.service is Type=notify; docs/deploy.md).
            notify.ready(f"relay {self.relay_id}: upstream {self.upstream}, listening on {self.listen}")
            known: set[str] = set()
            next_ack = next_stats = 0.0
            with ThreadPoolExecutor(self.config.relay.fetches_in_flight, thread_name_prefix="relay-fetch") as pool:
                while not stop.is_set():
                    now = time.monotonic()
                    neighbours = self._neighbours()
                    if neighbours - known:
                        self._hops_up += len(neighbours - known)
                        log.info("relay: a hop came up (%d neighbour sessions)", len(neighbours))
                        next_ack = 0.0  # deliver the cached acks now
                    known = neighbours
                    if now >= next_ack and neighbours:
                        acks = self.core.acks_to_forward()
                        if acks:
                            self._forward(acks)
                        next_ack = now + self.config.relay.ack_repeat_s
                    if now >= next_stats:
                        self.write_status()
                        next_stats = now + self.config.relay.stats_every_s
                    got = self.fetch_round(pool, stop) if neighbours else 0
                    self.sync_queryables()
                    if not got:
                        self._new_bundle.wait(self.config.relay.retry_s)
                        self._new_bundle.clear()
            notify.stopping()
            for declaration in [*declarations, *self._serving.values()]:
                declaration.undeclare()
            self._serving.clear()
            self._session = None
        self.write_status()
        log.info("relay %s: stopped: %s", self.relay_id, json.dumps(self.core.status_fields()))
