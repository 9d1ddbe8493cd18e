"""`explorer node map`: Track + Model + Plan on the scans the perceive node puts.

Subscribes to `.../cloud` and `.../odom`, pairs them by stamp, integrates each scan once (a
scan no newer than the last one integrated is a repeat, counted and skipped), checkpoints the
whole persistent map every `track.checkpoint_every_frames` scans to `nodes.state_dir/map/` and
restores it on start. After `nodes.publish_every_frames` new scans, or `nodes.idle_flush_s`
after the last one when something changed, it puts the map (`MapCloud`) and then the scene
graph (`SceneGraph`, polygons inside) on advanced publishers with a cache of one, so a
restarted handover node gets the latest of both.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np
from scipy.spatial.transform import Rotation

from explorer.config import MissionConfig
from explorer.locate.project import AUGMENTED_CLOUD_DTYPE
from explorer.nodes.common import node_session
from explorer.pipeline import Mapping, PerceivedScan, to_schema
from explorer.run import config_digest, load_checkpoint, save_checkpoint
from explorer.transport import NodeStats, decode_counted
from schema import codec
from schema.messages import AugmentedCloud, MapCloud, Odometry

log = logging.getLogger(__name__)


def scan_from_messages(cloud: AugmentedCloud, odom: Odometry, index: int) -> PerceivedScan:
    full = np.zeros(len(cloud.xyz), AUGMENTED_CLOUD_DTYPE)
    full["x"], full["y"], full["z"] = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
    full["c"], full["L"], full["S"], full["rgb"] = cloud.confidence, cloud.label, cloud.instance, cloud.rgb
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(odom.orientation_xyzw).as_matrix()
    T[:3, 3] = odom.position
    # Fig. 5a samples: no ground truth reaches the map node, so "mineral" means labelled here.
    samples = np.stack([cloud.confidence, cloud.label > 0], axis=1).astype(np.float64)[cloud.in_image]
    return PerceivedScan(index, cloud.stamp_ns, T, full, cloud.in_image.copy(), samples[:: max(1, len(samples) // 2000)], {})


class MapNode:
    def __init__(self, config: MissionConfig):
        self.config = config
        self.stats = NodeStats("map")
        self.mapping = Mapping(config, config.nodes.map_voxel_m)
        self.state_dir = config.nodes.state_dir / "map"
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.checkpoint = self.state_dir / "checkpoint.npz"
        self.digest = config_digest(config)
        self.last_stamp = -1
        # Graph versions keep counting across restarts, so the handover node's view stays monotonic.
        self.graph_version = 0
        self.published_at_frame = -1
        restored = load_checkpoint(self.checkpoint, self.mapping, self.digest)
        if restored is not None:
            self.last_stamp = int(restored.get("last_stamp_ns", -1))
            self.graph_version = int(restored.get("graph_version", 0))
            log.info("map restored from %s: %d scans, %d boxes", self.checkpoint, self.mapping.frames_done, len(self.mapping.deposit_map))
        self.inbox: queue.Queue = queue.Queue()
        self._clouds: dict[int, AugmentedCloud] = {}
        self._odoms: dict[int, Odometry] = {}

    def on_cloud(self, sample) -> None:
        decoded = decode_counted(sample.payload.to_bytes(), AugmentedCloud, self.stats)
        if decoded is not None:
            self.inbox.put(decoded.message)

    def on_odom(self, sample) -> None:
        decoded = decode_counted(sample.payload.to_bytes(), Odometry, self.stats)
        if decoded is not None:
            self.inbox.put(decoded.message)

    def _take(self, message) -> PerceivedScan | None:
        """Pair by stamp; returns a scan ready to integrate, if this message completes one."""
        table = self._clouds if isinstance(message, AugmentedCloud) else self._odoms
        table[message.stamp_ns] = message
        stamp = message.stamp_ns
        if stamp in self._clouds and stamp in self._odoms:
            cloud, odom = self._clouds.pop(stamp), self._odoms.pop(stamp)
            # Halves whose partner will never come (older than this pair) are dropped, counted.
            for t in [t for t in (*self._clouds, *self._odoms) if t < stamp]:
                self._clouds.pop(t, None), self._odoms.pop(t, None)
                self.stats.count_error("unpaired")
            if stamp <= self.last_stamp:
                self.stats.count_error("repeated_scan")
                return None
            return scan_from_messages(cloud, odom, self.mapping.frames_done)
        return None

    def publish(self, map_pub, graph_pub) -> None:
        polygons = self.mapping.polygons()
        graph = self.mapping.scene_graph(polygons, mine_id=self.config.mission_id)
        scene_graph, _ = to_schema(graph, self.mapping)
        map_msg = MapCloud(stamp_ns=time.time_ns(), voxel_m=self.config.nodes.map_voxel_m, frames=self.mapping.frames_done, xyz=self.mapping.world_map.points())
        self.graph_version += 1
        for pub, message in ((map_pub, map_msg), (graph_pub, scene_graph)):
            blob = codec.encode(message, mission_id=self.config.mission_id, sender=self.config.robot_id, seq=self.graph_version, stamp_ns=time.time_ns())
            pub.put(blob)
            self.stats.count_out(len(blob))
        self.published_at_frame = self.mapping.frames_done
        log.info("published graph %d: %d deposits, %d areas, map %d points after %d scans",
                 self.graph_version, len(scene_graph.deposits), len(scene_graph.areas), len(map_msg.xyz), self.mapping.frames_done)

    def run(self, stop: threading.Event) -> None:
        import zenoh
        import zenoh.ext as ze

        cfg = self.config.nodes
        every = self.config.track.checkpoint_every_frames
        extra = lambda: {"frames": self.mapping.frames_done, "boxes": len(self.mapping.deposit_map), "graph_version": self.graph_version,  # noqa: E731
                         "published_at_frame": self.published_at_frame}
        with node_session(self.config, "map", "client", self.stats, extra) as (session, keys):
            robot = self.config.robot_id
            cache = ze.CacheConfig(max_samples=1)
            # BLOCK: a multi-MB map is dozens of fragments; with DROP a busy link (TLS costs
            # more per byte) silently loses the last map and the handover never sees it.
            block = zenoh.CongestionControl.BLOCK
            map_pub = ze.declare_advanced_publisher(session, keys.map(robot), cache=cache, publisher_detection=True, congestion_control=block)
            graph_pub = ze.declare_advanced_publisher(session, keys.scene_graph(robot), cache=cache, publisher_detection=True, congestion_control=block)
            subs = [session.declare_subscriber(keys.cloud(robot), self.on_cloud), session.declare_subscriber(keys.odometry(robot), self.on_odom)]
            last_scan = time.monotonic()
            if self.mapping.frames_done:
                self.publish(map_pub, graph_pub)  # a restarted mapper re-announces what it holds
            while not stop.is_set():
                try:
                    message = self.inbox.get(timeout=0.2)
                except queue.Empty:
                    if self.mapping.frames_done > max(self.published_at_frame, 0) and time.monotonic() - last_scan > cfg.idle_flush_s:
                        self.publish(map_pub, graph_pub)
                    continue
                scan = self._take(message)
                if scan is None:
                    continue
                self.mapping.integrate(scan)
                self.last_stamp = scan.stamp_ns
                last_scan = time.monotonic()
                if self.mapping.frames_done % every == 0:
                    save_checkpoint(self.checkpoint, self.mapping, self.digest, {"last_stamp_ns": self.last_stamp, "graph_version": self.graph_version})
                if self.mapping.frames_done - max(self.published_at_frame, 0) >= cfg.publish_every_frames:
                    self.publish(map_pub, graph_pub)
            save_checkpoint(self.checkpoint, self.mapping, self.digest, {"last_stamp_ns": self.last_stamp, "graph_version": self.graph_version})
            for declaration in (*subs, graph_pub, map_pub):
                declaration.undeclare()
