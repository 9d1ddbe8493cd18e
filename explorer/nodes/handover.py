"""`explorer node handover`: the Explorer's link to Inspectors, and its Zenoh router.

Takes the map node's `MapTiles` deltas and `SceneGraph` (advanced subscribers with history, so a
restarted handover node catches up), keeps a table of tiles (`TileTable`: tile key -> revision,
point digest, chunk ref, persisted in `nodes.state_dir/handover/tiles.json`), encodes only the
tiles a delta changed into content-addressed chunks in `nodes.state_dir/handover/chunks` and
reuses the chunk of every other tile, and publishes a new `HandoverBundle` version whenever the
content changed (`HandoverService`: cached bundle, chunk queryable, acks). When a delta's
manifest names a tile at a revision the table does not hold (a missed delta, a restart of
either node) it asks the map node's `<robot>/map/tiles` queryable for those tiles and builds the
version once they are in. Unchanged tiles keep their hash, so a new version costs the Explorer
and an Inspector only the tiles that changed. The latest bundle is kept on disk and re-published
on restart.

Several Inspectors: the node watches the Inspectors' liveliness tokens (`InspectorPresence`)
and names, in each version, which live Inspector plans which area (`assign_inspectors`,
`explorer/plan/assign.py`); a change of the live set alone (an Inspector joined, or was gone for
`handover.reassign_after_s`) is a new version with the same content otherwise.
"""

from __future__ import annotations

import json
import logging
import secrets
import threading
import time
from collections.abc import Callable

import numpy as np

from explorer import channels
from explorer.config import MissionConfig
from explorer.files import write_atomic
from explorer.handover.budget import handover_budgets
from explorer.handover.bundle import assignment_digest, content_digest, make_bundle
from explorer.handover.chunk_store import ChunkStore
from explorer.handover.presence import InspectorPresence
from explorer.handover.service import HandoverService
from explorer.handover.tile_table import TileTable
from explorer.nodes.common import node_session
from explorer.plan.assign import assign_areas
from explorer.transport import NodeStats, decode_counted
from schema import codec
from schema.errors import SchemaError
from schema.messages import HandoverBundle, InspectorAreas, MapTiles, SceneGraph
from schema.signing import load_private_key

log = logging.getLogger(__name__)


class HandoverNode:
    def __init__(self, config: MissionConfig):
        self.config = config
        self.stats = NodeStats("handover")
        root = config.nodes.state_dir / "handover"
        root.mkdir(parents=True, exist_ok=True)
        self.store = ChunkStore(root / "chunks")
        # Loaded before any session opens: a missing or wrong key stops the node at once.
        self.signing_key = load_private_key(config.nodes.signing_key) if config.nodes.signing_key else None
        self.latest_path = root / "latest_bundle.msgpack"
        self.latest: HandoverBundle | None = None
        self.digest = ""
        if self.latest_path.exists():
            try:
                self.latest = codec.decode_as(self.latest_path.read_bytes(), HandoverBundle)
                self.digest = assignment_digest(
                    content_digest(self.latest.scene_graph, self.latest.polygons, self.latest.tiles),
                    self.latest.assignments,
                )
            except SchemaError as exc:  # a torn or foreign file: start a fresh history, say so
                log.warning("ignoring %s: %s", self.latest_path, exc)
        # Versions count on from the latest bundle, in its epoch; a fresh history (versions from 1
        # again) gets a new one, so an Inspector can tell it from a replay of an older bundle.
        self.run_epoch = self.latest.run_epoch if self.latest and self.latest.run_epoch else secrets.token_hex(8)
        self.tiles = TileTable(config.handover, self.store, root / "tiles.json")
        self._manifest: MapTiles | None = None  # the latest delta (its manifest; payload already taken)
        self._incoming: dict[
            str, tuple[int, int, np.ndarray]
        ] = {}  # tile key -> (revision, epoch, xyz) not yet in the table
        self.wanted: list[str] = []  # tiles to ask the map node for (stale in the manifest, or lost chunks)
        self.ask_tiles: Callable[[list[str]], None] | None = None  # set by run(): query the map node's tiles
        self._asked_at = -1e9
        self._graph: SceneGraph | None = None
        self._changed = threading.Event()
        # The map node puts its tiles and graph with the same seq; a bundle pairs only equal seqs
        # (the tiles may arrive after their graph).
        self._map_seq = self._graph_seq = -1
        self.service: HandoverService | None = None
        self.graph_seq = 0  # envelope seq (= the map node's graph version) of the last graph used
        self._lock = threading.Lock()
        self._reported_lost: set[str] = set()
        self.budgets = handover_budgets(config.handover.budgets)  # one set: the presence and the service spend it
        self.presence = InspectorPresence(
            config.handover.reassign_after_s,
            stats=self.stats,
            budgets=self.budgets,
            events_kept=config.handover.budgets.presence_events_kept,
            heard_live_s=config.handover.ack_live_s,
        )
        # The Inspectors of the last bundle count as live for reassign_after_s after a restart:
        # a restarted handover node moves no area before their tokens had a chance to show.
        self.presence.assume(a.inspector_id for a in (self.latest.assignments if self.latest else []))
        self._live_last: list[str] = []

    def on_presence(self, sample) -> None:
        """An Inspector's liveliness token came or went: a new version may be due."""
        if self.presence.on_sample(sample):
            self._changed.set()

    def on_ack(self, ack) -> None:
        """An Inspector's ack (straight, or carried back by relays): it is live."""
        if self.presence.heard(ack.inspector_id):
            self._changed.set()

    def presence_tick(self) -> None:
        """Wake the loop when the live set changed (an id dropped after reassign_after_s)."""
        live = self.presence.live()
        if live != self._live_last:
            self._live_last = live
            self._changed.set()

    def assign_inspectors(self, graph: SceneGraph, polygons: list) -> tuple[SceneGraph, list[InspectorAreas]]:
        """The graph's areas over the live Inspectors (none live: the last bundle's, so areas
        are never left with nobody), stable against the last bundle's assignment. Returns the
        graph with each area's `assigned_inspector` = its Inspector's position in the
        assignment list (sorted ids), and that list; (graph, []) when assigning by id is off
        or no Inspector was ever seen."""
        if not self.config.handover.assign_by_liveliness:
            return graph, []
        previous = {a.inspector_id: a.area_ids for a in (self.latest.assignments if self.latest else [])}
        ids = self.presence.live() or sorted(previous)
        if not ids:
            return graph, []
        load = {a.area_id: 0.0 for a in graph.areas}
        for p in polygons:
            if p.area_id in load:
                load[p.area_id] += float(p.area_m2)
        areas = graph.areas
        owner_of = assign_areas(
            [a.area_id for a in areas],
            np.array([a.centroid for a in areas]).reshape(-1, 3),
            [load[a.area_id] for a in areas],
            ids,
            previous,
        )
        assignments = [InspectorAreas(inspector_id=i, area_ids=owned) for i, owned in owner_of.items()]
        index = {area: k for k, (_, owned) in enumerate(owner_of.items()) for area in owned}
        graph = graph.model_copy(
            update={"areas": [a.model_copy(update={"assigned_inspector": index[a.area_id]}) for a in areas]}
        )
        return graph, assignments

    def on_map(self, sample) -> None:
        """A `MapTiles` delta on `<robot>/map` (the schema refuses NaN points, keys that do not
        parse and tiles the manifest does not name: counted, the table unchanged)."""
        decoded = decode_counted(sample.payload.to_bytes(), MapTiles, self.stats, key=str(sample.key_expr))
        if decoded is not None:
            self.take_tiles(decoded.message, decoded.envelope.seq)  # type: ignore[arg-type]

    def take_tiles(self, message: MapTiles, seq: int | None) -> None:
        """Queue a message's tiles for the table; with a seq (a delta, not an answer to a
        question) its manifest becomes the map version the next bundle pairs with its graph."""
        with self._lock:
            for tile in message.tiles:
                held = self._incoming.get(tile.tile_key)
                if held is None or held[1] != message.map_epoch or held[0] <= tile.revision:
                    self._incoming[tile.tile_key] = (tile.revision, message.map_epoch, tile.xyz)
            if seq is not None:
                self._manifest, self._map_seq = message, seq
        self._changed.set()

    def on_tiles_reply(self, reply) -> None:
        """An answer of the map node's tiles queryable."""
        if reply.ok is None:
            self.stats.count_error("tiles_query_failed")
            return
        decoded = decode_counted(reply.ok.payload.to_bytes(), MapTiles, self.stats)
        if decoded is not None:
            self.take_tiles(decoded.message, None)  # type: ignore[arg-type]

    def on_graph(self, sample) -> None:
        decoded = decode_counted(sample.payload.to_bytes(), SceneGraph, self.stats, key=str(sample.key_expr))
        if decoded is not None:
            with self._lock:
                self._graph = decoded.message  # type: ignore[assignment]
                self._graph_seq = decoded.envelope.seq
            self._changed.set()

    def make_version(self) -> tuple[HandoverBundle | None, int]:
        """A new bundle from the latest graph and the tiles of its map version (None when
        nothing changed), and the map node's graph version that was considered (-1: no matching
        graph and map yet, or tiles of it still to come: then `wanted` names them)."""
        # The tiles that came in and the manifest they belong to are taken together: a delta
        # arriving while this version is built waits for the next (its manifest with it).
        with self._lock:
            incoming, self._incoming = self._incoming, {}
            graph, tiles_msg, seq, map_seq = self._graph, self._manifest, self._graph_seq, self._map_seq
        encoded_before = self.tiles.tiles_encoded
        for key, (revision, epoch, xyz) in incoming.items():
            self.tiles.apply(key, revision, epoch, xyz)
        if graph is None or tiles_msg is None or map_seq != seq:
            return None, -1
        stale = self.tiles.stale(tiles_msg.manifest, tiles_msg.map_epoch)
        if stale:
            self.wanted = stale
            log.info(
                "graph %d: %d tiles of its map are not held at their revision; asking the map node", seq, len(stale)
            )
            return None, -1
        self.wanted = []
        tiles = self.tiles.refs(tiles_msg.manifest)
        self.tiles.save()
        polygons = [p for d in graph.deposits for p in d.polygons]
        graph, assignments = self.assign_inspectors(graph, polygons)
        digest = assignment_digest(content_digest(graph, polygons, tiles), assignments)
        if digest == self.digest:
            return None, seq
        version = (self.latest.bundle_version if self.latest else 0) + 1
        bundle = make_bundle(
            version,
            self.config.mission_id,
            self.config.robot_id,
            time.time_ns(),
            graph,
            polygons,
            tiles,
            self.config.handover,
            assignments,
            run_epoch=self.run_epoch,
        )
        write_atomic(
            self.latest_path,
            codec.encode(
                bundle, mission_id=bundle.mission_id, sender=bundle.explorer_id, seq=version, stamp_ns=bundle.created_ns
            ),
        )
        previous = {t.content_hash for t in self.latest.tiles} if self.latest else set()
        reused = sum(1 for t in tiles if t.content_hash in previous)
        log.info(
            "bundle v%d: %d polygons, %d tiles (%d unchanged from v%d; %d encoded for it), areas by Inspector %s",
            version,
            len(polygons),
            len(tiles),
            reused,
            version - 1,
            self.tiles.tiles_encoded - encoded_before,
            {a.inspector_id: a.area_ids for a in assignments} or "none by id",
        )
        self.latest, self.digest = bundle, digest
        return bundle, seq

    def repair_chunks(self) -> int:
        """Chunks of the latest bundle the store lost (a corrupt file is removed when it is read)
        are re-encoded from the tile points the table holds: a tile's blob is a pure function of
        its points, so the hash comes out the same. Tiles whose points are not held (after a
        restart) are asked of the map node. Returns how many came back; counts what stays lost."""
        if self.latest is None:
            return 0
        missing = self.store.missing([t.content_hash for t in self.latest.tiles])
        if not missing:
            return 0
        _, want = self.tiles.repair(set(missing))
        self.wanted = sorted(set(self.wanted) | set(want))
        back = len(missing) - len(self.store.missing(missing))
        for _ in range(back):
            self.stats.count_error("chunk_repaired")
        lost = set(self.store.missing(missing)) - self._reported_lost
        if lost:  # counted once; a tile asked of the map node can still bring it back
            self._reported_lost |= lost
            self.stats.count_error("chunk_lost")
            log.error(
                "bundle v%d: %d chunks lost from the store and not re-creatable",
                self.latest.bundle_version,
                len(missing) - back,
            )
        if back:
            log.warning("bundle v%d: re-created %d lost chunks", self.latest.bundle_version, back)
        return back

    def ask_for_wanted(self, now: float | None = None) -> bool:
        """Ask the map node for the wanted tiles, again every second while some stay wanted
        (an answer lost under load is asked for again). Returns True when it asked."""
        now = time.monotonic() if now is None else now
        if not self.wanted or self.ask_tiles is None or now - self._asked_at < 1.0:
            return False
        self._asked_at = now
        self.ask_tiles(list(self.wanted))
        return True

    def run(self, stop: threading.Event) -> None:
        robot = self.config.robot_id
        extra = lambda: {  # noqa: E731
            "bundle_version": self.latest.bundle_version if self.latest else 0,
            "chunks": len(self.store),
            "graph_seq": self.graph_seq,
            "tiles_encoded": self.tiles.tiles_encoded,
            "tiles_reused": self.tiles.tiles_reused,
            "tiles_wanted": len(self.wanted),
            "acked": {k: a.bundle_version for k, a in self.service.acks.items()} if self.service else {},
            "inspectors": self.presence.summary(),
            "assignments": {a.inspector_id: a.area_ids for a in self.latest.assignments} if self.latest else {},
        }
        with node_session(self.config, "handover", "router", self.stats, extra) as (session, keys):
            # Tiles a delta's manifest names at a revision not held (a delta older than the cache
            # was missed, or a restart): asked of the map node by name, all of them if most are.
            def ask(keys_wanted: list[str]) -> None:
                payload = (
                    b""
                    if self._manifest is not None and len(keys_wanted) > len(self._manifest.manifest) // 2
                    else ",".join(keys_wanted).encode()
                )
                channels.get(
                    session,
                    channels.channel("map_tiles"),
                    keys,
                    handler=self.on_tiles_reply,
                    payload=payload,
                    robot=robot,
                )

            self.ask_tiles = ask
            subs = [
                # history + recovery: a missed delta or graph is fetched from the map node's cache
                channels.subscriber(session, channels.channel("map"), keys, self.on_map, robot=robot),
                channels.subscriber(session, channels.channel("scene_graph"), keys, self.on_graph, robot=robot),
                # history: the tokens of Inspectors that are already up arrive as PUTs at once
                channels.liveliness_subscriber(session, keys.alive_inspectors(), self.on_presence),
            ]
            with HandoverService(
                session,
                keys,
                self.store,
                robot,
                stats=self.stats,
                signing_key=self.signing_key,
                budgets=self.budgets,
                on_ack=self.on_ack,
            ) as service:
                self.service = service
                if self.latest is not None:
                    service.publish(self.latest)
                next_repair = time.monotonic()
                while not stop.is_set():
                    if time.monotonic() >= next_repair:
                        next_repair = time.monotonic() + 2.0
                        self.repair_chunks()
                    if self.ask_for_wanted():
                        self._changed.set()  # the answer, or a retry, is checked on the next turn
                    self.presence_tick()
                    if not self._changed.wait(0.2):
                        continue
                    self._changed.clear()
                    try:
                        bundle, seq = self.make_version()
                    except Exception as exc:  # a bad map or graph must not take the link down
                        self.stats.count_error(type(exc).__name__)
                        log.exception("no bundle from the latest graph: %s", exc)
                        continue
                    if bundle is not None:
                        service.publish(bundle)
                    if seq >= 0:  # a restarted map node counts its graphs from 1 again
                        self.graph_seq = seq
                log.info("acks at exit: %s", json.dumps({k: a.bundle_version for k, a in service.acks.items()}))
            for sub in subs:
                sub.undeclare()
