"""`explorer node handover`: the Explorer's link to Inspectors, and its Zenoh router; the
Zenoh shell of the handover core (`explorer.nodes.handover_core`).

Takes the map node's `MapTiles` deltas and `SceneGraph` (advanced subscribers with history, so a
restarted handover node catches up), decodes them (a broken or forged message is counted and
dropped, `decode_counted`) and hands them to `HandoverCore`; each new version the core makes is
published by `HandoverService` (cached bundle, chunk queryable, acks; signed with
`nodes.signing_key` when given). The core's questions for tiles it lacks go to the map node's
`<robot>/map/tiles` queryable, the answers back to the core. The latest bundle is re-published
on restart.

Several Inspectors: the node watches the Inspectors' liveliness tokens and feeds them, and the
Inspectors' acks (behind breadcrumb relays the only sign of them that arrives, docs/relay.md),
to the core's `InspectorPresence`; a change of the live set alone (an Inspector joined, or was gone for
`handover.reassign_after_s`) is a new version with the same content otherwise.
"""

from __future__ import annotations

import json
import logging
import threading
import time

from explorer import channels
from explorer.config import MissionConfig
from explorer.handover.service import HandoverService
from explorer.node_stats import decode_counted
from explorer.nodes.common import node_session
from explorer.nodes.handover_core import HandoverCore
from schema.messages import MapTiles, SceneGraph
from schema.signing import load_private_key

log = logging.getLogger(__name__)


class HandoverNode:
    def __init__(self, config: MissionConfig):
        self.config = config
        # Loaded before any session opens: a missing or wrong key stops the node at once.
        self.signing_key = load_private_key(config.nodes.signing_key) if config.nodes.signing_key else None
        self.core = HandoverCore(config)
        self.stats = self.core.stats
        self.service: HandoverService | None = None

    def on_map(self, key: str, blob: bytes) -> None:
        """A `MapTiles` delta on `<robot>/map` (the schema refuses NaN points, keys that do not
        parse and tiles the manifest does not name; a payload claiming another robot than the
        key: counted, the table unchanged)."""
        decoded = decode_counted(blob, MapTiles, self.stats, key=key)
        if decoded is not None:
            self.core.take_tiles(decoded.message, decoded.envelope.seq)  # type: ignore[arg-type]

    def on_graph(self, key: str, blob: bytes) -> None:
        decoded = decode_counted(blob, SceneGraph, self.stats, key=key)
        if decoded is not None:
            self.core.take_graph(decoded.message, decoded.envelope.seq)  # type: ignore[arg-type]

    def on_tiles_reply(self, reply) -> None:
        """An answer of the map node's tiles queryable."""
        if reply.ok is None:
            self.stats.count_error("tiles_query_failed")
            return
        decoded = decode_counted(reply.ok.payload.to_bytes(), MapTiles, self.stats)
        if decoded is not None:
            self.core.take_tiles(decoded.message, None)  # type: ignore[arg-type]

    def on_presence(self, sample) -> None:
        """An Inspector's liveliness token came or went: a new version may be due."""
        if self.core.presence.on_sample(sample):
            self.core.changed.set()

    def run(self, stop: threading.Event) -> None:
        robot = self.config.robot_id
        core = self.core
        status = lambda: core.status(  # noqa: E731
            acked={k: a.bundle_version for k, a in self.service.acks.items()} if self.service else {}
        )
        with node_session(self.config, "handover", "router", self.stats, status) as (session, keys):
            subs = [
                # history + recovery: a missed delta or graph is fetched from the map node's cache
                channels.subscriber(
                    session,
                    channels.channel(name),
                    keys,
                    lambda sample, on=on: on(str(sample.key_expr), sample.payload.to_bytes()),
                    robot=robot,
                )
                for name, on in (("map", self.on_map), ("scene_graph", self.on_graph))
            ]
            # history: the tokens of Inspectors that are already up arrive as PUTs at once
            subs.append(channels.liveliness_subscriber(session, keys.alive_inspectors(), self.on_presence))
            with HandoverService(
                session,
                keys,
                core.store,
                robot,
                stats=self.stats,
                signing_key=self.signing_key,
                budgets=core.budgets,
                on_ack=lambda ack: core.on_ack(ack.inspector_id),
            ) as service:
                self.service = service
                if core.latest is not None:
                    service.publish(core.latest)
                next_repair = time.monotonic()
                while not stop.is_set():
                    if time.monotonic() >= next_repair:
                        next_repair = time.monotonic() + 2.0
                        core.repair_chunks()
                    # Tiles a delta's manifest names at a revision not held (a delta older than the
                    # cache was missed, or a restart): asked of the map node.
                    if (ask := core.ask_for_wanted()) is not None:
                        channels.get(
                            session,
                            channels.channel(ask.channel),
                            keys,
                            handler=self.on_tiles_reply,
                            payload=ask.payload,
                            robot=robot,
                        )
                        core.changed.set()  # the answer, or a retry, is checked on the next turn
                    core.presence_tick()
                    if not core.changed.wait(0.2):
                        continue
                    core.changed.clear()
                    if (bundle := core.next_version()) is not None:
                        service.publish(bundle)
                log.info("acks at exit: %s", json.dumps({k: a.bundle_version for k, a in service.acks.items()}))
            for sub in subs:
                sub.undeclare()
