"""Plan stage: the mine -> areas -> deposits scene graph and the inspector assignment."""

from explorer.plan.graph import (
    AreaNode,
    DepositNode,
    MineNode,
    SceneGraph,
    balanced_contiguous_partition,
    build_scene_graph,
    cap_extent,
    group_areas,
    horizontal_length,
    principal_order,
)

__all__ = [
    "AreaNode",
    "DepositNode",
    "MineNode",
    "SceneGraph",
    "balanced_contiguous_partition",
    "build_scene_graph",
    "cap_extent",
    "group_areas",
    "horizontal_length",
    "principal_order",
]
