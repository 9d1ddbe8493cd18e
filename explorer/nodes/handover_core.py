"""The handover node's core: `MapTiles` deltas and `SceneGraph`s in, `HandoverBundle` versions
out, with no Zenoh in it.

It keeps a table of tiles (`TileTable`: tile key -> revision, point digest, chunk ref, persisted
in `nodes.state_dir/handover/tiles.json`), encodes only the tiles a delta changed into
content-addressed chunks in `nodes.state_dir/handover/chunks` and reuses the chunk of every other
tile, and makes a new `HandoverBundle` version whenever the content changed (`next_version`).
When a delta's manifest names a tile at a revision the table does not hold (a missed delta, a
restart of either node) `ask_for_wanted` returns the `Ask` for those tiles on `map_tiles`, and
the version is made once they are in (`take_tiles` with the answer). The latest bundle is kept
on disk (re-published by the shell on restart). Which live Inspector plans which area comes from
`presence` (`InspectorPresence`, fed by the shell from liveliness tokens) and
`explorer/plan/assign.py`. Its counters and progress are a typed `HandoverStatus` (`status()`).

Threads: `take_tiles` / `take_graph` may run on a transport thread beside the loop's
`next_version`: the incoming tiles and graph are swapped under a lock; `changed` is set by
whatever may make a new version.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time

import numpy as np

from explorer.config import MissionConfig
from explorer.files import write_atomic
from explorer.fleet.align import Alignment, frame_alignment, surveyed
from explorer.handover.budget import handover_budgets
from explorer.handover.bundle import assignment_digest, content_digest, make_bundle
from explorer.handover.chunk_store import ChunkStore
from explorer.handover.presence import InspectorPresence
from explorer.handover.tile_table import TileTable
from explorer.nodes.outputs import Ask
from explorer.plan.assign import assign_areas
from explorer.status import HandoverStatus, NodeStats
from schema import codec
from schema.errors import SchemaError
from schema.messages import HandoverBundle, InspectorAreas, MapTiles, SceneGraph

log = logging.getLogger(__name__)


class HandoverCore:
    def __init__(self, config: MissionConfig):
        self.config = config
        # The surveyed start (align.world_from_odom) rides on every bundle. This node runs no
        # map-to-map registration (it holds no other Explorer's map; docs/fleet.md, Frames: the
        # fleet Inspector, or `explorer run` offline, does): an unsurveyed start is published as
        # refused / not_registered, so nothing plans the map in a frame it is not in unregistered.
        self.alignment = frame_alignment(
            surveyed(config.align)
            if config.align.surveyed
            else Alignment(np.eye(4), "refused", "not_registered", "start not surveyed; no live registration")
        )
        self.stats = NodeStats("handover")
        root = config.nodes.state_dir / "handover"
        root.mkdir(parents=True, exist_ok=True)
        self.store = ChunkStore(root / "chunks")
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
        self._asked_at = -1e9
        self._graph: SceneGraph | None = None
        self.changed = threading.Event()  # something came that may make a new version
        # The map node puts its tiles and graph with the same seq; a bundle pairs only equal seqs
        # (the tiles may arrive after their graph).
        self._map_seq = self._graph_seq = -1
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

    def on_ack(self, inspector_id: str) -> None:
        """An Inspector's ack came in (straight, or carried back by relays, docs/relay.md): it
        is live; one not live before makes a new version due."""
        if self.presence.heard(inspector_id):
            self.changed.set()

    def presence_tick(self) -> None:
        """Wake the loop when the live set changed (an id dropped after reassign_after_s)."""
        live = self.presence.live()
        if live != self._live_last:
            self._live_last = live
            self.changed.set()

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
        self.changed.set()

    def take_graph(self, graph: SceneGraph, seq: int) -> None:
        """A `SceneGraph` (`seq`: its envelope's, the map node's graph version, paired with the
        tiles of the same seq)."""
        with self._lock:
            self._graph, self._graph_seq = graph, seq
        self.changed.set()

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
            alignment=self.alignment,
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

    def ask_for_wanted(self, now: float | None = None) -> Ask | None:
        """The question for the wanted tiles on the map node's `map_tiles` queryable, again every
        second while some stay wanted (an answer lost under load is asked for again); None when
        nothing is to be asked now. It names the tiles, or none (all of them, a snapshot) when
        it would name most of the manifest."""
        now = time.monotonic() if now is None else now
        if not self.wanted or now - self._asked_at < 1.0:
            return None
        self._asked_at = now
        wanted = list(self.wanted)
        whole = self._manifest is not None and len(wanted) > len(self._manifest.manifest) // 2
        return Ask("map_tiles", payload=b"" if whole else ",".join(wanted).encode())

    def next_version(self) -> HandoverBundle | None:
        """`make_version` for the node's loop: a bad map or graph is counted under its error
        and logged, never raised (it must not take the link down); the graph version it used
        is kept for the status."""
        try:
            bundle, seq = self.make_version()
        except Exception as exc:  # noqa: BLE001 - see above
            self.stats.count_error(type(exc).__name__)
            log.exception("no bundle from the latest graph: %s", exc)
            return None
        if seq >= 0:  # a restarted map node counts its graphs from 1 again
            self.graph_seq = seq
        return bundle

    def status(self, acked: dict[str, int] | None = None) -> HandoverStatus:
        """The typed status (`acked`: Inspector id -> the bundle version it acked, the shell's)."""
        return self.stats.status(
            HandoverStatus,
            robot=self.config.robot_id,
            bundle_version=self.latest.bundle_version if self.latest else 0,
            chunks=len(self.store),
            graph_seq=self.graph_seq,
            tiles_encoded=self.tiles.tiles_encoded,
            tiles_reused=self.tiles.tiles_reused,
            tiles_wanted=len(self.wanted),
            acked=acked or {},
            inspectors=self.presence.summary(),
            assignments={a.inspector_id: a.area_ids for a in self.latest.assignments} if self.latest else {},
        )
