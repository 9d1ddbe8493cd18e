"""`explorer node handover`: the Explorer's link to Inspectors, and its Zenoh router.

Takes the map node's latest `MapCloud` and `SceneGraph` (advanced subscribers with history, so
a restarted handover node catches up), tiles the map into content-addressed chunks in
`nodes.state_dir/handover/chunks`, and publishes a new `HandoverBundle` version whenever the
content changed (`HandoverService`: cached bundle, chunk queryable, acks). Unchanged tiles keep
their hash, so a new version costs an Inspector only the tiles that changed. The latest bundle
is kept on disk and re-published on restart.
"""

from __future__ import annotations

import json
import logging
import threading
import time

import numpy as np

from explorer.config import MissionConfig
from explorer.handover.bundle import content_digest, make_bundle, store_map_tiles
from explorer.handover.chunk_store import ChunkStore
from explorer.handover.service import HandoverService
from explorer.nodes.common import node_session
from explorer.track.checkpoint import write_atomic
from explorer.transport import NodeStats, decode_counted
from schema import codec
from schema.errors import SchemaError
from schema.messages import HandoverBundle, MapCloud, SceneGraph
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
                self.digest = content_digest(self.latest.scene_graph, self.latest.polygons, self.latest.tiles)
            except SchemaError as exc:  # a torn or foreign file: start a fresh history, say so
                log.warning("ignoring %s: %s", self.latest_path, exc)
        self._map: MapCloud | None = None
        self._graph: SceneGraph | None = None
        self._changed = threading.Event()
        # The map node puts map and graph with the same seq; a bundle pairs only equal seqs
        # (the large map may arrive after its graph).
        self._map_seq = self._graph_seq = -1
        self.service: HandoverService | None = None
        self.graph_seq = 0  # envelope seq (= the map node's graph version) of the last graph used
        self._lock = threading.Lock()
        self._reported_lost: set[str] = set()

    def on_map(self, sample) -> None:
        decoded = decode_counted(sample.payload.to_bytes(), MapCloud, self.stats, key=str(sample.key_expr))
        if decoded is not None and not np.all(np.isfinite(decoded.message.xyz)):
            # The schema admits NaN in a map; a tile cannot hold one. Keep the last good map.
            self.stats.count_error("non_finite_map")
            log.warning("dropped map seq %d: NaN or inf points", decoded.envelope.seq)
            return
        if decoded is not None:
            with self._lock:
                self._map = decoded.message  # type: ignore[assignment]
                self._map_seq = decoded.envelope.seq
            self._changed.set()

    def on_graph(self, sample) -> None:
        decoded = decode_counted(sample.payload.to_bytes(), SceneGraph, self.stats, key=str(sample.key_expr))
        if decoded is not None:
            with self._lock:
                self._graph = decoded.message  # type: ignore[assignment]
                self._graph_seq = decoded.envelope.seq
            self._changed.set()

    def make_version(self) -> tuple[HandoverBundle | None, int]:
        """A new bundle from the latest graph and its map (None when nothing changed), and the
        map node's graph version that was considered (-1: no matching graph and map yet)."""
        with self._lock:
            graph, map_msg, seq = self._graph, self._map, self._graph_seq
            if graph is None or map_msg is None or self._map_seq != seq:
                return None, -1
        tiles = store_map_tiles(map_msg.xyz, self.config.handover, self.store)
        polygons = [p for d in graph.deposits for p in d.polygons]
        digest = content_digest(graph, polygons, tiles)
        if digest == self.digest:
            return None, seq
        version = (self.latest.bundle_version if self.latest else 0) + 1
        bundle = make_bundle(version, self.config.mission_id, self.config.robot_id, time.time_ns(), graph, polygons, tiles, self.config.handover)
        write_atomic(self.latest_path, codec.encode(bundle, mission_id=bundle.mission_id, sender=bundle.explorer_id, seq=version, stamp_ns=bundle.created_ns))
        previous = {t.content_hash for t in self.latest.tiles} if self.latest else set()
        reused = sum(1 for t in tiles if t.content_hash in previous)
        log.info("bundle v%d: %d polygons, %d tiles (%d unchanged from v%d)", version, len(polygons), len(tiles), reused, version - 1)
        self.latest, self.digest = bundle, digest
        return bundle, seq

    def repair_chunks(self) -> int:
        """Chunks of the latest bundle the store lost (a corrupt file is removed when it is read)
        are re-encoded from the map they were cut from: tiles are a pure function of the map,
        so the hashes come out the same. Returns how many came back; counts what stays lost."""
        if self.latest is None:
            return 0
        missing = self.store.missing([t.content_hash for t in self.latest.tiles])
        if not missing:
            return 0
        with self._lock:
            map_msg = self._map if self._map_seq == self.graph_seq else None
        if map_msg is not None:
            store_map_tiles(map_msg.xyz, self.config.handover, self.store)
        back = len(missing) - len(self.store.missing(missing))
        for _ in range(back):
            self.stats.count_error("chunk_repaired")
        lost = set(self.store.missing(missing)) - self._reported_lost
        if lost:
            self._reported_lost |= lost
            self.stats.count_error("chunk_lost")
            log.error("bundle v%d: %d chunks lost from the store and not re-creatable", self.latest.bundle_version, len(missing) - back)
        if back:
            log.warning("bundle v%d: re-created %d lost chunks", self.latest.bundle_version, back)
        return back

    def run(self, stop: threading.Event) -> None:
        import zenoh.ext as ze

        robot = self.config.robot_id
        extra = lambda: {"bundle_version": self.latest.bundle_version if self.latest else 0, "chunks": len(self.store),  # noqa: E731
                         "graph_seq": self.graph_seq, "acked": {k: a.bundle_version for k, a in self.service.acks.items()} if self.service else {}}
        with node_session(self.config, "handover", "router", self.stats, extra) as (session, keys):
            history = ze.HistoryConfig(detect_late_publishers=True, max_samples=1)
            recovery = ze.RecoveryConfig(heartbeat=True)  # a missed map or graph is fetched from the map node's cache
            subs = [
                ze.declare_advanced_subscriber(session, keys.map(robot), self.on_map, history=history, recovery=recovery),
                ze.declare_advanced_subscriber(session, keys.scene_graph(robot), self.on_graph, history=history, recovery=recovery),
            ]
            with HandoverService(session, keys, self.store, robot, stats=self.stats, signing_key=self.signing_key) as service:
                self.service = service
                if self.latest is not None:
                    service.publish(self.latest)
                next_repair = time.monotonic()
                while not stop.is_set():
                    if time.monotonic() >= next_repair:
                        next_repair = time.monotonic() + 2.0
                        self.repair_chunks()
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
