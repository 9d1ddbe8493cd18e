"""`explorer node perceive`: See + Locate per frame, one `AugmentedCloud` (the whole scan, with
semantics where it projected) and one `Odometry` (the LiDAR's pose at the scan's stamp) put per
paired frame on `persephone/<mission>/<robot>/{cloud,odom}`.

Input: a rosbag2 replay, paced by the recording's stamps times `nodes.replay_rate` (0 = as fast
as the pipeline goes). The node waits for the map node's presence before it starts, so no scan
goes out unheard.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from explorer.config import MissionConfig
from explorer.nodes.common import node_session, wait_for_node
from explorer.pipeline import PerceivedScan, Perception, PipelineError
from explorer.transport import NodeStats
from schema import codec
from schema.messages import AugmentedCloud, Odometry

log = logging.getLogger(__name__)


def scan_messages(scan: PerceivedScan, prompts: list[str]) -> tuple[AugmentedCloud, Odometry]:
    c = scan.cloud
    cloud = AugmentedCloud(
        stamp_ns=scan.stamp_ns, frame_id="lidar", prompts=prompts, xyz=np.stack([c["x"], c["y"], c["z"]], axis=1),
        confidence=c["c"], label=c["L"], instance=c["S"], rgb=c["rgb"], in_image=scan.in_image,
    )
    T = scan.T_world_lidar
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    odom = Odometry(stamp_ns=scan.stamp_ns, frame_id="map", child_frame_id="lidar", position=T[:3, 3], orientation_xyzw=q / np.linalg.norm(q))
    return cloud, odom


def run_perceive(config: MissionConfig, bag_input: Path, stop: threading.Event, wait_s: float = 60.0) -> NodeStats:
    import zenoh

    from explorer.datasets.rosbag import RosbagDataset
    from explorer.run import make_segmenter, resolve_input

    stats = NodeStats("perceive")
    bag, truth = resolve_input(bag_input)
    perception = Perception(config, make_segmenter(config, truth))
    robot = config.robot_id
    with node_session(config, "perceive", "client", stats) as (session, keys):
        if not wait_for_node(session, keys, robot, "map", wait_s, stop):
            raise RuntimeError(f"no map node for {robot} after {wait_s:.0f} s")
        block = zenoh.CongestionControl.BLOCK  # on the robot itself a scan is never dropped for speed
        cloud_pub = session.declare_publisher(keys.cloud(robot), congestion_control=block)
        odom_pub = session.declare_publisher(keys.odometry(robot), congestion_control=block)
        rate = config.nodes.replay_rate
        t_wall0 = t_bag0 = None
        with RosbagDataset(bag, slop_s=config.locate.sync_slop_s) as dataset:
            for index, frame in enumerate(dataset.frames()):
                if stop.is_set():
                    break
                if rate > 0:
                    t_wall0 = t_wall0 or time.monotonic()
                    t_bag0 = t_bag0 or frame.cloud.stamp_ns
                    delay = (frame.cloud.stamp_ns - t_bag0) * 1e-9 / rate - (time.monotonic() - t_wall0)
                    if delay > 0 and stop.wait(delay):
                        break
                try:
                    scan = perception.perceive(frame, index)
                except (PipelineError, ValueError) as exc:
                    stats.count_error(type(exc).__name__)
                    log.warning("frame %d skipped: %s", index, exc)
                    continue
                cloud, odom = scan_messages(scan, perception.prompts)
                for pub, message in ((odom_pub, odom), (cloud_pub, cloud)):
                    blob = codec.encode(message, mission_id=config.mission_id, sender=robot, seq=index, stamp_ns=time.time_ns())
                    pub.put(blob)
                    stats.count_out(len(blob))
        log.info("replay of %s done: %d frames sent", bag, stats.sent // 2)
        time.sleep(0.5)  # let the last samples leave before the session closes
        for pub in (cloud_pub, odom_pub):
            pub.undeclare()
    return stats
