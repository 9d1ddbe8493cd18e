"""A fleet Inspector's ROS 2 outputs (issue 23 part 2; pure functions, no I/O; docs/fleet.md).

One plan over several Explorers, shown in one frame: the mission frame `config.frame_id`.

- Poses and path: the whole tour, in the mission frame, on the Inspector's usual topics.
- Markers: one MarkerArray (one DELETEALL first), each planned polygon in the mission frame, in
  the namespaces `<explorer>/deposit_outline`, `<explorer>/deposit_normal`,
  `<explorer>/deposit_label` (the Explorer as a ROS name): two Explorers' deposit ids never collide.
- Map: each Explorer's tiles as they came, in that Explorer's own frame `<explorer>/odom`, on
  `<tiles_topic>/<explorer>/t_<i>_<j>_<k>` with its own index and overview topics; a static
  transform on `/tf_static` (`tf2_msgs/msg/TFMessage`) gives, per Explorer whose alignment is not
  refused, T_world_odom from the mission frame to `<explorer>/odom` (`world_from_odom`, the
  identity when the bundle states none), so every map lands in the mission frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from explorer.config import Ros2OutputConfig
from inspector_stub.fleet_plan import polygon_in_world, world_from_odom
from inspector_stub.ros2_out import (
    MARKER_ARRAY,
    PATH,
    POSE_ARRAY,
    RosMessage,
    TileCloud,
    TiledMapOutput,
    _t,
    header,
    output_namespace,
    polygon_markers,
    pose_array,
    ros_namespace,
    standoff_path,
    topic_name,
)
from schema.messages import HandoverBundle, StandoffPlan

TF_MESSAGE = "tf2_msgs/msg/TFMessage"
TF_STATIC_TOPIC = "/tf_static"


def explorer_frame(explorer: str) -> str:
    """The frame an Explorer's map is in: its odometry frame, named by the Explorer."""
    return f"{ros_namespace(explorer)}/odom"


def explorer_config(explorer: str, config: Ros2OutputConfig) -> Ros2OutputConfig:
    """The map output settings of one Explorer: its topics under `<topic>/<explorer>`, its frame."""
    token = ros_namespace(explorer)
    return config.model_copy(
        update={
            "frame_id": explorer_frame(explorer),
            "tiles_topic": f"{config.tiles_topic}/{token}",
            "tiles_index_topic": f"{config.tiles_index_topic}/{token}",
            "overview_topic": f"{config.overview_topic}/{token}",
        }
    )


def _quaternion_xyzw(r: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (3, 3)."""
    w = np.sqrt(max(0.0, 1.0 + np.trace(r))) / 2.0
    if w > 1e-6:
        return ((r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w), w)
    i = int(np.argmax(np.diag(r)))
    j, k = (i + 1) % 3, (i + 2) % 3
    q = np.zeros(4)
    q[i] = np.sqrt(max(0.0, 1.0 + r[i, i] - r[j, j] - r[k, k])) / 2.0
    q[j] = (r[j, i] + r[i, j]) / (4 * q[i])
    q[k] = (r[k, i] + r[i, k]) / (4 * q[i])
    q[3] = (r[k, j] - r[j, k]) / (4 * q[i])
    return tuple(float(v) for v in q)  # type: ignore[return-value]


def alignment_transforms(bundles: Mapping[str, HandoverBundle], config: Ros2OutputConfig, stamp_ns: int):
    """tf2_msgs/msg/TFMessage: mission frame -> `<explorer>/odom` for every Explorer whose
    alignment is not refused, sorted by Explorer."""
    stamped = []
    for explorer in sorted(bundles):
        t = world_from_odom(bundles[explorer])
        if t is None:
            continue
        qx, qy, qz, qw = _quaternion_xyzw(t[:3, :3])
        stamped.append(
            _t("geometry_msgs/msg/TransformStamped")(
                header=header(config.frame_id, stamp_ns),
                child_frame_id=explorer_frame(explorer),
                transform=_t("geometry_msgs/msg/Transform")(
                    translation=_t("geometry_msgs/msg/Vector3")(x=float(t[0, 3]), y=float(t[1, 3]), z=float(t[2, 3])),
                    rotation=_t("geometry_msgs/msg/Quaternion")(x=qx, y=qy, z=qz, w=qw),
                ),
            )
        )
    return _t(TF_MESSAGE)(transforms=stamped)


def fleet_plan_messages(
    plan: StandoffPlan, bundles: Mapping[str, HandoverBundle], config: Ros2OutputConfig, stamp_ns: int
) -> list[RosMessage]:
    """Poses, path and markers of a fleet plan (`plan.targets[i].sources[0]` names the Explorer
    whose polygon was planned), and the Explorers' frames on /tf_static."""
    ns, frame = output_namespace(plan.inspector_id, config), config.frame_id
    polygons = {e: {(p.deposit_id, p.part): p for p in b.polygons} for e, b in bundles.items()}
    by_explorer: dict[str, list] = {}
    for target in sorted(plan.targets, key=lambda t: t.order):
        explorer = target.sources[0].explorer_id if target.sources else ""
        polygon = polygons.get(explorer, {}).get((target.deposit_id, target.part))
        t = world_from_odom(bundles[explorer]) if polygon is not None else None
        if polygon is None or t is None:
            raise ValueError(f"the plan targets {explorer}'s polygon {target.deposit_id}.{target.part}, which it lacks")
        by_explorer.setdefault(explorer, []).append(polygon_in_world(polygon, t))
    arrays = [polygon_markers([], frame, stamp_ns)]  # the DELETEALL
    for explorer, polygons in sorted(by_explorer.items()):
        arrays.append(
            polygon_markers(
                polygons,
                frame,
                stamp_ns,
                config.normal_arrow_m,
                config.outline_width_m,
                config.label_height_m,
                ns_prefix=ros_namespace(explorer),
                delete_all=False,
            )
        )
    markers = _t(MARKER_ARRAY)(markers=[m for a in arrays for m in a.markers])
    return [
        RosMessage(topic_name(ns, config.poses_topic), POSE_ARRAY, pose_array(plan, frame, stamp_ns)),
        RosMessage(topic_name(ns, config.path_topic), PATH, standoff_path(plan, frame, stamp_ns)),
        RosMessage(topic_name(ns, config.markers_topic), MARKER_ARRAY, markers),
        RosMessage(TF_STATIC_TOPIC, TF_MESSAGE, alignment_transforms(bundles, config, stamp_ns)),
    ]


class FleetMapOutput:
    """Every Explorer's map as its own tiled output (`TiledMapOutput`: only changed tiles put),
    in its own frame and topics (`explorer_config`)."""

    def __init__(self, config: Ros2OutputConfig):
        self.config = config
        self.outputs: dict[str, TiledMapOutput] = {}

    def messages(
        self,
        inspector_id: str,
        tiles: Mapping[str, Sequence[TileCloud]],
        bundles: Mapping[str, HandoverBundle],
        stamp_ns: int,
    ) -> list[RosMessage]:
        out = []
        for explorer in sorted(tiles):
            output = self.outputs.setdefault(explorer, TiledMapOutput(explorer_config(explorer, self.config)))
            out += output.messages(inspector_id, list(tiles[explorer]), stamp_ns, bundles[explorer].bundle_version)
        return out

    def commit(self) -> None:
        for output in self.outputs.values():
            output.commit()
