"""`inspector listen`: receive the handover, then plan.

For every complete bundle version: the map is assembled from its verified tiles into
OUT/map.pcd, each polygon gets its stand-off pose v = c + eta * n (heading -n) and coverage
viewpoints, and the plan is written as OUT/plan.msgpack (`StandoffPlan`) and OUT/plan.json,
with the Inspector config it was made with in OUT/config.yaml; with `inspector.ros2.enabled`
the plan and the planned polygons also go out as latched ROS 2 messages on Zenoh, and the map
as one latched cloud per tile, put only when the tile changed (inspector_stub/ros2_io.py,
docs/ros2.md). OUT/versions.json lists, per
version this process completed, the tiles it names, the chunks that crossed the link for it and
the hashes that were already held (`VersionRecord`), so what a new version cost can be checked.
Chunks persist in OUT/chunks, so a restarted Inspector fetches only what it lacks.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import numpy as np
import yaml

from explorer import channels, notify
from explorer.channels import Keys
from explorer.config import InspectorConfig
from explorer.files import write_atomic
from explorer.handover.chunk_store import ChunkStore
from explorer.pcd import write_pcd
from explorer.status import InspectorStatus
from explorer.transport import TlsFiles, connect_retry, open_session
from inspector_stub.map_tiles import decode_map_tiles, join_tiles
from inspector_stub.receiver import InspectorReceiver, VersionRecord
from inspector_stub.ros2_out import TileCloud
from inspector_stub.standoff import plan_targets
from schema import codec
from schema.messages import DepositSource, HandoverBundle, StandoffPlan, StandoffTarget, Viewpoint

log = logging.getLogger(__name__)


def areas_to_plan(
    bundle: HandoverBundle, inspector_id: str, config: InspectorConfig, inspector_index: int | None = None
) -> tuple[list[int] | None, list[int]]:
    """(own, planned): the areas the bundle assigns to `inspector_id` (None when it assigns
    none by id) and the areas this Inspector plans, own first.

    A bundle that assigns by id (schema 1.3, `HandoverBundle.assignments`) decides: this
    Inspector's areas, then with `config.plan_others` everybody else's; `inspector_index` is
    then ignored. Otherwise (an older Explorer, or no Inspector seen): the areas whose
    `assigned_inspector` is `inspector_index`, or every area when it is None."""
    all_areas = sorted(a.area_id for a in bundle.scene_graph.areas)
    own = bundle.areas_of(inspector_id)
    if own is not None:
        return own, own + ([a for a in all_areas if a not in own] if config.plan_others else [])
    if inspector_index is not None:
        return None, sorted(a.area_id for a in bundle.scene_graph.areas if a.assigned_inspector == inspector_index)
    return None, all_areas


def standoff_target(planned, polygon, standoff_m: float, sources: list | None = None) -> StandoffTarget:
    """The plan's entry for one `plan_targets` result `planned` on `polygon` (its deposit, part and
    area), `sources` = (explorer, deposit id) pairs it was planned for (a fleet; None: none named)."""
    return StandoffTarget(
        deposit_id=polygon.deposit_id,
        part=polygon.part,
        area_id=polygon.area_id,
        order=planned.order,
        position=planned.position,
        orientation_xyzw=planned.orientation_xyzw,
        heading=planned.heading,
        standoff_m=standoff_m,
        viewpoints=[Viewpoint(position=v, orientation_xyzw=planned.orientation_xyzw) for v in planned.viewpoints],
        sources=[DepositSource(explorer_id=e, deposit_id=d) for e, d in sources or []],
    )


def plan_bundle(
    bundle: HandoverBundle, inspector_id: str, config: InspectorConfig, inspector_index: int | None = None
) -> StandoffPlan:
    """Stand-off plan for the polygons of the areas this Inspector plans (`areas_to_plan`), in
    visit order: its own areas by priority, then (plan_others) the others' by priority, each
    with a short tour. Polygons of no area (area_id -1) are planned only when the bundle
    assigns nothing by id and no index is given (everything). Targets are named by (deposit_id,
    part), the Explorer's persistent ids: the same deposit has the same id in every bundle
    version (docs/schema.md), so progress can be carried between versions by id."""
    own, planned = areas_to_plan(bundle, inspector_id, config, inspector_index)
    ranks = {a.area_id: a.priority_rank for a in bundle.scene_graph.areas}
    if own is not None:  # others' areas after every own one: ranks shifted past the largest
        shift = 1 + max(ranks.values(), default=0)
        ranks = {a: r + (0 if a in own else shift) for a, r in ranks.items()}
    everything = own is None and inspector_index is None
    wanted = set(planned)
    polygons = [p for p in bundle.polygons if everything or p.area_id in wanted]
    if not polygons:
        return StandoffPlan(
            mission_id=bundle.mission_id,
            inspector_id=inspector_id,
            bundle_version=bundle.bundle_version,
            segmenter=bundle.scene_graph.segmenter,
        )
    planned = plan_targets(
        np.array([p.centroid for p in polygons]),
        np.array([p.normal for p in polygons]),
        np.array([p.corners for p in polygons]),
        np.array([ranks.get(p.area_id, -1) for p in polygons]),
        config.eta_m,
        config.footprint_m,
    )
    targets = [standoff_target(t, polygons[t.index], config.eta_m) for t in planned]
    return StandoffPlan(
        mission_id=bundle.mission_id,
        inspector_id=inspector_id,
        bundle_version=bundle.bundle_version,
        segmenter=bundle.scene_graph.segmenter,
        targets=targets,
    )


def assemble_map(bundle: HandoverBundle, store: ChunkStore) -> np.ndarray:
    """(N, 3) float32 world-frame map from the bundle's tiles (each hash re-checked on read)."""
    return join_tiles(decode_map_tiles(bundle, store))


def write_plan(out: Path, bundle: HandoverBundle, plan: StandoffPlan, points: np.ndarray) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_pcd(out / "map.pcd", {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]})
    write_atomic(
        out / "plan.msgpack",
        codec.encode(
            plan, mission_id=plan.mission_id, sender=plan.inspector_id, seq=plan.bundle_version, stamp_ns=time.time_ns()
        ),
    )
    write_atomic(out / "plan.json", plan.model_dump_json(indent=1).encode())
    write_atomic(out / "bundle.json", bundle.model_dump_json(indent=1).encode())


def write_versions(out: Path, versions: list[VersionRecord]) -> None:
    """OUT/versions.json: a JSON list of `VersionRecord`, one per version this process completed
    (rewritten after each; a restarted Inspector starts a new list)."""
    write_atomic(out / "versions.json", json.dumps([v.model_dump(mode="json") for v in versions], indent=1).encode())


def load_versions(out: Path) -> list[VersionRecord]:
    """OUT/versions.json back as records."""
    return [VersionRecord.model_validate(v) for v in json.loads((out / "versions.json").read_text())]


def write_inspector_config(out: Path, config: InspectorConfig) -> Path:
    """The config the plan is made with, at OUT/config.yaml as a mission file holding only the
    inspector section (`inspector listen --config OUT/config.yaml` repeats it)."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "config.yaml"
    write_atomic(path, yaml.safe_dump({"inspector": config.model_dump(mode="json")}, sort_keys=False).encode())
    return path


def _report_link(session, endpoint: str, stop: threading.Event, every_s: float = 0.5, remind_s: float = 30.0) -> None:
    """Log when the Explorer's router comes and goes (the session retries on its own, silently),
    and remind every `remind_s` while it is not there."""
    connected, since = False, time.monotonic()
    while not stop.wait(every_s):
        try:
            routers = list(session.info.routers_zid())
        except Exception:  # noqa: BLE001 - the session is closing
            return
        if bool(routers) != connected:
            connected, since = bool(routers), time.monotonic()
            if connected:
                log.info("connected to the Explorer's router at %s (%s)", endpoint, routers[0])
                notify.status(f"connected to the Explorer's router at {endpoint}")
            else:
                log.warning("lost the Explorer's router at %s: waiting for it to come back", endpoint)
                notify.status(f"waiting for the Explorer's router at {endpoint}")
        elif not connected and time.monotonic() - since >= remind_s:
            since = time.monotonic()
            log.warning("still waiting for the Explorer's router at %s (is `explorer serve` running there?)", endpoint)


def listen(
    endpoint: str,
    mission: str,
    out: Path,
    inspector_id: str,
    config: InspectorConfig,
    stop: threading.Event,
    exit_after_version: int | None = None,
    inspector_index: int | None = None,
    tls: TlsFiles | None = None,
    trusted_keys: list | None = None,
    zenoh_config: Path | None = None,
    explorer_id: str | None = None,
) -> dict:
    """Run until `stop`, or until a version >= exit_after_version has been planned. Returns stats.
    `tls`: this Inspector's identity for a `tls/` endpoint (mutual TLS); `trusted_keys`: the
    Explorer's bundle-signing public keys (only bundles they signed are accepted), `explorer_id`
    the Explorer they belong to (a bundle naming another is refused);
    `zenoh_config`: a Zenoh JSON5 file the session starts from (deploy/zenoh/inspector.json5:
    lease, keep-alive, connect retry), its endpoints replaced by `endpoint`."""
    store = ChunkStore(out / "chunks")
    write_inspector_config(out, config)
    write_versions(out, [])  # not a previous process's list
    planned: list[int] = []
    ros2 = None
    if config.ros2.enabled:
        from inspector_stub.ros2_io import Ros2Publisher

        ros2 = Ros2Publisher(config.ros2)

    def publish_ros2(bundle: HandoverBundle, plan: StandoffPlan, tiles: list[TileCloud], points: np.ndarray) -> None:
        from inspector_stub.ros2_out import plan_messages

        try:
            ros2.publish(plan_messages(plan, bundle.polygons, points, config.ros2, bundle.created_ns))
            ros2.publish_map(inspector_id, tiles, bundle.created_ns, bundle.bundle_version)
        except Exception as exc:  # an output that fails must not stop the planning: counted, logged
            receiver.stats.count_error(f"ros2_{type(exc).__name__}")
            log.warning("ROS 2 outputs of v%d not published: %s", bundle.bundle_version, exc)

    def on_complete(bundle: HandoverBundle) -> None:
        tiles = decode_map_tiles(bundle, store)
        points = join_tiles(tiles)
        plan = plan_bundle(bundle, inspector_id, config, inspector_index)
        own, areas = areas_to_plan(bundle, inspector_id, config, inspector_index)
        receiver.versions[-1] = receiver.versions[-1].model_copy(update={"assigned_areas": own, "planned_areas": areas})
        write_plan(out, bundle, plan, points)
        write_versions(out, receiver.versions)
        if ros2 is not None:
            publish_ros2(bundle, plan, tiles, points)
        planned.append(bundle.bundle_version)
        done = receiver.versions[-1]
        log.info(
            "bundle v%d planned: %d targets, map %d points, %d tiles (%d chunks fetched for it, %d already held), areas %s (own %s) -> %s",
            bundle.bundle_version,
            len(plan.targets),
            len(points),
            done.tiles,
            done.fetched,
            len(done.held),
            areas,
            "all, none assigned by id" if own is None else own,
            out,
        )
        if exit_after_version is not None and bundle.bundle_version >= exit_after_version:
            stop.set()

    keys = Keys(mission)
    log.info("waiting for the Explorer's router at %s (mission %s, as %s)", endpoint, mission, inspector_id)
    with open_session(
        mode="peer",
        connect=[endpoint],
        tls=tls,
        base=zenoh_config,
        extra_json5=connect_retry(),
    ) as session:
        threading.Thread(target=_report_link, args=(session, endpoint, stop), name="link-watch", daemon=True).start()
        receiver = InspectorReceiver(
            session,
            keys,
            store,
            inspector_id,
            on_complete,
            trusted_keys=trusted_keys,
            explorer_id=explorer_id,
            accepted_path=out / "accepted_bundles.json",
            max_bundle_age_s=config.max_bundle_age_s,
        )

        def status() -> InspectorStatus:  # one shape: the stats reply and inspector_stats.json
            return InspectorStatus(
                **receiver.stats.as_dict(),
                robot=inspector_id,
                fetched=receiver.fetched,
                completed_version=receiver.completed_version,
                planned_versions=list(planned),
                assigned_areas=receiver.versions[-1].assigned_areas if receiver.versions else None,
                planned_areas=receiver.versions[-1].planned_areas if receiver.versions else [],
                ros2=ros2.stats() if ros2 is not None else None,
            )

        def serve_stats(query) -> None:  # like every Explorer node: counters on <id>/stats/inspector
            channels.reply(
                query, channels.channel("stats"), keys.stats(inspector_id, "inspector"), json.dumps(status().as_wire())
            )

        stats_queryable = channels.queryable(
            session, channels.channel("stats"), keys, serve_stats, robot=inspector_id, node="inspector"
        )
        # Ready once the session is open and the receiver listens, not once the router is reached:
        # the Inspector may boot long before the Explorer is in radio range (systemd would time
        # out the start); the link's state follows as STATUS= from _report_link.
        notify.ready(f"{inspector_id} listening, waiting for the Explorer's router at {endpoint}")
        try:
            receiver.run(stop)
            time.sleep(0.5)  # the ack of the last version leaves before the session closes
        finally:
            notify.stopping()
            stats_queryable.undeclare()
            receiver.close()
            if ros2 is not None:
                ros2.close()
    result = status().as_wire()
    write_atomic(out / "inspector_stats.json", json.dumps(result, indent=1).encode())
    return result
