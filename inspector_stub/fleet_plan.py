"""One tour over every Explorer's areas this Inspector plans (issue 23 part 2). Pure: bundles in,
a `StandoffPlan` out, no I/O (`inspector_stub/fleet.py` is the shell that receives the bundles).

Each Explorer assigns its own areas among the live Inspectors (`HandoverBundle.assignments`,
docs/fleet.md, Assignment); the Inspector takes, from the latest complete bundle of every
Explorer, the areas assigned to it (with `plan_others`, everybody else's after its own) and
plans their polygons as one tour: its own areas first by their Explorer's priority rank
(rank r of every Explorer together, nearest first), then the others'. A bundle's polygons are
put in the mission frame by its `alignment` (`world_from_odom`, schema 1.5); a bundle whose
alignment was refused is not planned (its areas are listed under `refused`). Every target
names its source, (Explorer, deposit id), in `sources`.

A deposit two Explorers saw is planned once (`config.merge`, explorer/fleet/merge.py): the
polygons of every Explorer, all areas, are merged in the mission frame first, the better-observed
Explorer's polygons of each group are kept and name every source, the others' dropped. Every
Inspector merges the same bundles the same way, so a deposit is planned by exactly one of them:
the one the keeper's area is assigned to.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from explorer.config import InspectorConfig
from inspector_stub.node import areas_to_plan, standoff_target
from inspector_stub.standoff import plan_targets
from schema.messages import (
    ExplorerVersion,
    HandoverBundle,
    InspectionPolygon,
    StandoffPlan,
)


@dataclass
class ExplorerShare:
    """What one Explorer's bundle gives this Inspector: the areas assigned to it by id (None: the
    bundle assigns none by id) and the areas it plans (own first)."""

    bundle_version: int
    assigned_areas: list[int] | None
    planned_areas: list[int]
    refused: str = ""  # why the bundle is not planned ('' = planned)


@dataclass
class FleetPlan:
    plan: StandoffPlan
    shares: dict[str, ExplorerShare] = field(default_factory=dict)


def world_from_odom(bundle: HandoverBundle) -> np.ndarray | None:
    """(4, 4) float64 T_world_odom of the bundle, the identity when it states no alignment
    (its frame is the mission's), None when its alignment was refused."""
    if bundle.alignment is None:
        return np.eye(4)
    if bundle.alignment.status == "refused":
        return None
    return np.asarray(bundle.alignment.world_from_odom, np.float64)


def polygon_in_world(polygon: InspectionPolygon, t_world_odom: np.ndarray) -> InspectionPolygon:
    """The polygon with its corners, centroid, normal and box moved by T_world_odom (metres)."""
    if np.array_equal(t_world_odom, np.eye(4)):
        return polygon
    r, t = t_world_odom[:3, :3], t_world_odom[:3, 3]
    corners = polygon.corners @ r.T + t
    lo, hi = polygon.bbox_min, polygon.bbox_max
    box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]) @ r.T + t
    return polygon.model_copy(
        update={
            "corners": corners,
            "centroid": polygon.centroid @ r.T + t,
            "normal": polygon.normal @ r.T,
            "bbox_min": box.min(axis=0),
            "bbox_max": box.max(axis=0),
        }
    )


def merged_sources(
    bundles: Mapping[str, HandoverBundle], config: InspectorConfig
) -> dict[tuple[str, int, int], list[tuple[str, int]]] | None:
    """(explorer, deposit_id, part) of every polygon to plan -> the (explorer, deposit_id) sources it
    stands for, keeper first, over every Explorer whose alignment is usable, all areas; a polygon
    not in it is another Explorer's deposit seen better. None when merging is off or there is one
    Explorer (nothing to merge: every polygon is planned as it comes)."""
    from explorer.fleet.merge import bundle_sightings, merge_sightings

    usable = {e: t for e in sorted(bundles) if (t := world_from_odom(bundles[e])) is not None}
    if not config.merge.enabled or len(usable) < 2:
        return None
    sightings = [s for e, t in usable.items() for s in bundle_sightings(bundles[e], t, e)]
    out = {}
    for group in merge_sightings(sightings, config.merge):
        for i in group.keep:
            out[(sightings[i].explorer_id, sightings[i].deposit_id, sightings[i].part)] = group.sources
    return out


def plan_fleet(bundles: Mapping[str, HandoverBundle], inspector_id: str, config: InspectorConfig) -> FleetPlan:
    """One plan over the latest complete bundle of each Explorer (`bundles`: Explorer id ->
    bundle, at least one). Targets in visit order, positions in the mission frame (metres);
    `StandoffPlan.bundle_version` is the highest version, `bundles` every Explorer's."""
    if not bundles:
        raise ValueError("plan_fleet needs at least one Explorer's bundle")
    explorers = sorted(bundles)
    # (explorer, polygon in the mission frame, its area's priority rank, whether the area is own)
    polygons: list[tuple[str, InspectionPolygon, int, bool]] = []
    shares: dict[str, ExplorerShare] = {}
    sources = merged_sources(bundles, config)
    for explorer in explorers:
        bundle = bundles[explorer]
        own, planned = areas_to_plan(bundle, inspector_id, config)
        t = world_from_odom(bundle)
        if t is None:
            shares[explorer] = ExplorerShare(bundle.bundle_version, own, [], refused=bundle.alignment.reason)
            continue
        shares[explorer] = ExplorerShare(bundle.bundle_version, own, planned)
        ranks = {a.area_id: a.priority_rank for a in bundle.scene_graph.areas}
        everything = own is None  # an Explorer that assigns nothing by id: all of it, as its own
        wanted, mine = set(planned), set(own or [])
        for p in bundle.polygons:
            if sources is not None and (explorer, p.deposit_id, p.part) not in sources:
                continue  # another Explorer saw this deposit better: planned from its polygon
            if everything or p.area_id in wanted:
                polygons.append(
                    (explorer, polygon_in_world(p, t), ranks.get(p.area_id, -1), everything or p.area_id in mine)
                )
    # Own areas by rank (every Explorer's rank r together), then the others' after the largest own
    # rank; a polygon of no area (-1) last.
    shift = 1 + max((r for _, _, r, own in polygons if own), default=0)
    ranks = [r if r < 0 or own else shift + r for _, _, r, own in polygons]
    segmenters = sorted({bundles[e].scene_graph.segmenter for e in explorers} - {""})
    plan = StandoffPlan(
        mission_id=bundles[explorers[0]].mission_id,
        inspector_id=inspector_id,
        bundle_version=max(b.bundle_version for b in bundles.values()),
        segmenter="; ".join(segmenters)[:200],
        bundles=[ExplorerVersion(explorer_id=e, bundle_version=bundles[e].bundle_version) for e in explorers],
    )
    if not polygons:
        return FleetPlan(plan, shares)
    targets = plan_targets(
        np.array([p.centroid for _, p, _, _ in polygons]),
        np.array([p.normal for _, p, _, _ in polygons]),
        np.array([p.corners for _, p, _, _ in polygons]),
        np.array(ranks),
        config.eta_m,
        config.footprint_m,
    )
    out = []
    for t in targets:
        explorer, p, _, _ = polygons[t.index]
        named = (sources or {}).get((explorer, p.deposit_id, p.part), [(explorer, p.deposit_id)])
        out.append(standoff_target(t, p, config.eta_m, named))
    return FleetPlan(plan.model_copy(update={"targets": out}), shares)
