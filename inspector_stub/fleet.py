"""`inspector listen --fleet`: one Inspector, many Explorers (issue 23 part 2, docs/fleet.md).

The Explorers of the mission are found by their handover node's liveliness token
(`alive/<explorer>/handover`) and, when the Inspector trusts named keys (`--explorer-key
NAME=PATH`), are those names from the start (behind relays no token arrives). Each Explorer gets
its own `InspectorReceiver` on its own keys (`<explorer>/handover/...`), with its own chunk store
and state under OUT/explorers/<explorer>/ (chunks/, accepted_bundles.json, versions.json,
bundle.json, registration.json), so each one resumes on its own after a restart. Whenever one Explorer's version is
complete, the latest complete bundle of every Explorer is planned as one tour
(`fleet_plan.plan_fleet`) into OUT/plan.json and OUT/plan.msgpack, the map of every Explorer in
the mission frame into OUT/map.pcd, and OUT/fleet.json says, per Explorer, the version planned
and its areas assigned to and planned by this Inspector. The receivers share one presence token.

An Explorer whose start was not surveyed (alignment refused, `not_registered`) is registered
here to the reference Explorer's map (inspector_stub/fleet_register.py) on one registration
thread, never on a receiver's: its bundle stays unplanned until the registration is accepted,
then everything is planned again in the mission frame; OUT/fleet.json carries each registration
(`registration`), a refusal its reason.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from explorer import channels
from explorer.channels import Keys, parse_key, token_gone
from explorer.config import InspectorConfig
from explorer.files import write_atomic
from explorer.handover.chunk_store import ChunkStore
from explorer.node_stats import NodeStats
from explorer.pcd import write_pcd
from inspector_stub.fleet_plan import FleetPlan, plan_fleet, world_from_odom
from inspector_stub.fleet_register import (
    REGISTRATION_FILE,
    Registration,
    apply_registrations,
    not_surveyed,
    read_registration,
    reference_for,
    register,
    registrations_due,
)
from inspector_stub.map_tiles import decode_map_tiles, join_tiles
from inspector_stub.node import write_versions
from inspector_stub.receiver import InspectorReceiver
from schema import codec
from schema.messages import HandoverBundle

log = logging.getLogger(__name__)


class FleetReceiver:
    """The Inspector's receivers, one per Explorer, on one session. `trusted`: Explorer id ->
    its bundle-signing public keys; empty: no signature checked (a lab run), any Explorer taken.
    With `trusted`, only those Explorers are taken (a token of another is counted
    `untrusted_explorer`). `on_plan(fleet_plan)` runs after each replan."""

    def __init__(
        self,
        session,
        keys: Keys,
        out: Path,
        inspector_id: str,
        config: InspectorConfig,
        trusted: Mapping[str, list] | None = None,
        on_plan: Callable[[FleetPlan], None] | None = None,
        ros2=None,
    ):
        """`ros2`: a `ros2_io.Ros2Publisher` the fleet's outputs go out on (None: none)."""
        self.ros2 = ros2
        self._map_output = None
        if ros2 is not None:
            from inspector_stub.fleet_ros2 import FleetMapOutput

            self._map_output = FleetMapOutput(config.ros2)
        self.session, self.keys, self.out, self.inspector_id, self.config = session, keys, out, inspector_id, config
        self.trusted = dict(trusted or {})
        self.on_plan = on_plan
        self.stats = NodeStats("inspector")
        self.receivers: dict[str, InspectorReceiver] = {}
        self.complete: dict[str, HandoverBundle] = {}  # latest complete bundle per Explorer
        self.registrations: dict[str, Registration] = {}  # latest registration here, per not-surveyed Explorer
        self._register_wake = threading.Event()
        self.stores: dict[str, ChunkStore] = {}
        self.latest_plan: FleetPlan | None = None
        self._lock = threading.Lock()
        self._plan_lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._stop: threading.Event | None = None
        self._token = channels.token(session, keys, inspector_id, "inspector")
        for explorer in sorted(self.trusted):
            self.add(explorer)
        self._discovery = channels.liveliness_subscriber(session, keys.alive_handovers(), self._on_token)

    def folder(self, explorer: str) -> Path:
        return self.out / "explorers" / explorer

    def _on_token(self, sample) -> None:
        if token_gone(sample):
            return  # its receiver stays: the Explorer may come back, its last bundle is still planned
        try:
            explorer = parse_key(str(sample.key_expr)).robot
        except ValueError:
            explorer = None
        if not explorer:
            self.stats.count_error("bad_presence_key")
            return
        if self.trusted and explorer not in self.trusted:
            self.stats.count_error("untrusted_explorer")
            log.warning("Explorer %s is alive but no --explorer-key names it: its handover is not taken", explorer)
            return
        self.add(explorer)

    def add(self, explorer: str) -> None:
        """Start taking `explorer`'s handover (once)."""
        with self._lock:
            if explorer in self.receivers:
                return
            folder = self.folder(explorer)
            folder.mkdir(parents=True, exist_ok=True)
            write_versions(folder, [])  # this process's list
            store = self.stores[explorer] = ChunkStore(folder / "chunks")
            previous = read_registration(folder / REGISTRATION_FILE)
            if previous is not None:
                with self._plan_lock:
                    self.registrations[explorer] = previous  # unchanged maps are not registered again
            receiver = InspectorReceiver(
                self.session,
                self.keys,
                store,
                self.inspector_id,
                lambda bundle, e=explorer: self._completed(e, bundle),
                trusted_keys=self.trusted.get(explorer),
                explorer_id=explorer,
                accepted_path=folder / "accepted_bundles.json",
                max_bundle_age_s=self.config.max_bundle_age_s,
                announce=False,
            )
            self.receivers[explorer] = receiver
            log.info("taking Explorer %s's handover -> %s", explorer, folder)
            if self._stop is not None:
                self._start(explorer, receiver)

    def _start(self, explorer: str, receiver: InspectorReceiver) -> None:
        thread = threading.Thread(target=receiver.run, args=(self._stop,), name=f"rx-{explorer}", daemon=True)
        thread.start()
        self._threads.append(thread)

    def _completed(self, explorer: str, bundle: HandoverBundle) -> None:
        """One Explorer's version is held whole (on its receiver's thread): replan everything, and
        wake the registration thread (a not-surveyed Explorer's map, or the reference's, may have
        changed)."""
        folder = self.folder(explorer)
        write_atomic(folder / "bundle.json", bundle.model_dump_json(indent=1).encode())
        with self._plan_lock:
            self.complete[explorer] = bundle
        self._replan(explorer)
        self._register_wake.set()

    def _replan(self, explorer: str) -> None:
        """Plan the latest complete bundle of every Explorer, registrations applied; `explorer`'s
        versions.json gets its share."""
        with self._plan_lock:
            bundles = apply_registrations(self.complete, self.registrations)
            fleet = plan_fleet(bundles, self.inspector_id, self.config)
            share = fleet.shares[explorer]
            receiver = self.receivers[explorer]
            if receiver.versions:
                receiver.versions[-1] = receiver.versions[-1].model_copy(
                    update={"assigned_areas": share.assigned_areas, "planned_areas": share.planned_areas}
                )
                write_versions(self.folder(explorer), receiver.versions)
            tiles = self._write(fleet, bundles)
            self.latest_plan = fleet
            if self.ros2 is not None:
                self._publish_ros2(fleet, tiles, bundles)
        log.info(
            "Explorer %s v%d planned with %s: %d targets; areas by Explorer %s",
            explorer,
            bundles[explorer].bundle_version,
            {e: b.bundle_version for e, b in sorted(bundles.items())},
            len(fleet.plan.targets),
            {e: s.planned_areas for e, s in sorted(fleet.shares.items())},
        )
        if self.on_plan is not None:
            self.on_plan(fleet)

    def _register_loop(self, stop: threading.Event) -> None:
        """The registration thread: whenever a bundle completes, register every not-surveyed
        Explorer that is due (`registrations_due`), one at a time, and replan after each. The
        receivers go on fetching meanwhile; a registration that fails is counted and logged."""
        while not stop.is_set():
            if not self._register_wake.wait(timeout=0.5):
                continue
            self._register_wake.clear()
            with self._plan_lock:
                bundles = dict(self.complete)
                due = registrations_due(bundles, self.registrations, self.config.registration)
            for explorer, reference in due:
                if stop.is_set():
                    return
                try:
                    record = self._register(explorer, bundles[explorer], reference, bundles[reference])
                except Exception as exc:  # a map that cannot be decoded must not stop the Inspector
                    self.stats.count_error(f"registration_{type(exc).__name__}")
                    log.warning("Explorer %s's map not registered to %s's: %s", explorer, reference, exc)
                    continue
                with self._plan_lock:
                    previous = self.registrations.get(explorer)
                    record.attempts = 1 + (previous.attempts if previous else 0)
                    self.registrations[explorer] = record
                write_atomic(self.folder(explorer) / REGISTRATION_FILE, record.to_json())
                if record.status != "registered":
                    self.stats.count_error(f"alignment_{record.reason}")  # the refusal, by name
                log.info(
                    "Explorer %s v%d %s to %s v%d in %.1f s: %s (fitness %.3f, RMSE %.3f m, %d overlap points)",
                    explorer,
                    record.bundle_version,
                    record.status,
                    reference,
                    record.reference_version,
                    record.seconds,
                    record.detail or "accepted",
                    record.fitness,
                    record.rmse_m,
                    record.overlap_points,
                )
                self._replan(explorer)

    def _register(self, explorer: str, bundle: HandoverBundle, reference: str, ref_bundle: HandoverBundle):
        moving = join_tiles(decode_map_tiles(bundle, self.stores[explorer]))
        fixed = join_tiles(decode_map_tiles(ref_bundle, self.stores[reference]))
        return register(
            explorer, bundle, moving, reference, ref_bundle, fixed, self.config.registration, self.inspector_id
        )

    def _publish_ros2(self, fleet: FleetPlan, tiles: dict, bundles: Mapping[str, HandoverBundle]) -> None:
        """The fleet's ROS 2 outputs (inspector_stub/fleet_ros2.py), `bundles` with this
        Inspector's registrations applied (their /tf_static); a failure is counted, logged."""
        from inspector_stub.fleet_ros2 import fleet_plan_messages

        stamp = max(b.created_ns for b in bundles.values())
        try:
            self.ros2.publish(fleet_plan_messages(fleet.plan, bundles, self.config.ros2, stamp))
            self.ros2.publish_map_messages(self._map_output.messages(self.inspector_id, tiles, bundles, stamp))
            self._map_output.commit()
        except Exception as exc:  # an output that fails must not stop the planning
            self.stats.count_error(f"ros2_{type(exc).__name__}")
            log.warning("fleet ROS 2 outputs not published: %s", exc)

    def _write(self, fleet: FleetPlan, bundles: Mapping[str, HandoverBundle]) -> dict:
        """OUT/plan.*, OUT/map.pcd (every Explorer's map in the mission frame), OUT/fleet.json, from
        `bundles` (registrations applied). Returns each Explorer's decoded tiles (in its own frame)."""
        plan = fleet.plan
        clouds, tiles = [], {}
        for explorer, bundle in sorted(bundles.items()):
            tiles[explorer] = decode_map_tiles(bundle, self.stores[explorer])
            t = world_from_odom(bundle)
            if t is None:
                continue
            points = join_tiles(tiles[explorer]).astype(np.float64)
            clouds.append((points @ t[:3, :3].T + t[:3, 3]).astype(np.float32))
        points = np.concatenate(clouds) if clouds else np.zeros((0, 3), np.float32)
        write_pcd(self.out / "map.pcd", {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]})
        write_atomic(
            self.out / "plan.msgpack",
            codec.encode(
                plan,
                mission_id=plan.mission_id,
                sender=self.inspector_id,
                seq=plan.bundle_version,
                stamp_ns=time.time_ns(),
            ),
        )
        write_atomic(self.out / "plan.json", plan.model_dump_json(indent=1).encode())
        summary = {
            explorer: {
                "bundle_version": share.bundle_version,
                "assigned_areas": share.assigned_areas,
                "planned_areas": share.planned_areas,
                "refused": share.refused,
                **self._registration_summary(explorer, bundles[explorer]),
            }
            for explorer, share in sorted(fleet.shares.items())
        }
        write_atomic(self.out / "fleet.json", json.dumps(summary, indent=1).encode())
        return tiles

    def _registration_summary(self, explorer: str, planned: HandoverBundle) -> dict:
        """fleet.json's `registration` of a not-surveyed Explorer: this Inspector's latest record,
        or why there is none yet."""
        received = self.complete.get(explorer)
        if received is None or not not_surveyed(received):
            return {}
        record = self.registrations.get(explorer)
        if record is not None:
            return {"registration": record.summary()}
        if not self.config.registration.enabled:
            why = "registration is off (inspector.registration.enabled)"
        elif reference_for(self.complete, self.config.registration) is None:
            why = "no reference Explorer's map in the mission frame held yet"
        else:
            why = "registering"
        return {"registration": {"status": "refused", "reason": planned.alignment.reason, "detail": why}}

    def run(self, stop: threading.Event) -> None:
        """Every receiver's loop, each on its thread, and the registration thread, until `stop`."""
        with self._lock:
            self._stop = stop
            for explorer, receiver in sorted(self.receivers.items()):
                self._start(explorer, receiver)
            registrar = threading.Thread(target=self._register_loop, args=(stop,), name="register", daemon=True)
            registrar.start()
            self._threads.append(registrar)
        stop.wait()
        for thread in list(self._threads):
            thread.join(timeout=10)

    @property
    def fetched(self) -> int:
        return sum(r.fetched for r in self.receivers.values())

    def status_fields(self) -> dict:
        """`node` and the counters of every receiver added up with this one's own (as
        `NodeStats.as_dict`: received, sent, bytes, errors by reason, the largest lag)."""
        parts = [self.stats.as_dict(), *(r.stats.as_dict() for r in self.receivers.values())]
        total = {"node": "inspector", "errors": {}, "max_lag_s": max(p["max_lag_s"] for p in parts)}
        for name in ("received", "sent", "bytes_in", "bytes_out"):
            total[name] = sum(p[name] for p in parts)
        for p in parts:
            for reason, n in p["errors"].items():
                total["errors"][reason] = total["errors"].get(reason, 0) + n
        return total

    def close(self) -> None:
        self._discovery.undeclare()
        for receiver in self.receivers.values():
            receiver.close()
        self._token.undeclare()


def listen_fleet(
    endpoints: list[str],
    mission: str,
    out: Path,
    inspector_id: str,
    config: InspectorConfig,
    stop: threading.Event,
    tls=None,
    trusted: Mapping[str, list] | None = None,
    zenoh_config: Path | None = None,
) -> dict:
    """`inspector listen --fleet`: run until `stop`, connected to `endpoints` (each Explorer's
    router, or the mission network's). Returns the stats (also in OUT/inspector_stats.json)."""
    from explorer import notify
    from explorer.status import InspectorStatus
    from explorer.transport import connect_retry, open_session
    from inspector_stub.node import _report_link, write_inspector_config

    out.mkdir(parents=True, exist_ok=True)
    write_inspector_config(out, config)
    keys = Keys(mission)
    planned: list[dict[str, int]] = []
    log.info(
        "fleet Inspector %s: mission %s, routers %s, Explorers %s",
        inspector_id,
        mission,
        endpoints,
        sorted(trusted or {}) or "any",
    )
    with open_session(
        mode="peer", connect=list(endpoints), tls=tls, base=zenoh_config, extra_json5=connect_retry()
    ) as session:
        for endpoint in endpoints[:1]:  # one link watch: the session's routers, whichever answer
            threading.Thread(
                target=_report_link, args=(session, endpoint, stop), name="link-watch", daemon=True
            ).start()
        ros2 = None
        if config.ros2.enabled:
            from inspector_stub.ros2_io import Ros2Publisher

            ros2 = Ros2Publisher(config.ros2)
        fleet = FleetReceiver(
            session,
            keys,
            out,
            inspector_id,
            config,
            trusted,
            on_plan=lambda f: planned.append({e: s.bundle_version for e, s in f.shares.items()}),
            ros2=ros2,
        )

        def status() -> InspectorStatus:
            plan = fleet.latest_plan
            return InspectorStatus(
                **fleet.status_fields(),
                robot=inspector_id,
                fetched=fleet.fetched,
                completed_version=plan.plan.bundle_version if plan else 0,
                planned_versions=[max(p.values()) for p in planned],
                assigned_areas=None,
                planned_areas=[],
                explorers={e: vars(s) for e, s in sorted(plan.shares.items())} if plan else {},
                ros2=ros2.stats() if ros2 is not None else None,
            )

        stats_queryable = channels.queryable(
            session,
            channels.channel("stats"),
            keys,
            lambda q: channels.reply(
                q, channels.channel("stats"), keys.stats(inspector_id, "inspector"), json.dumps(status().as_wire())
            ),
            robot=inspector_id,
            node="inspector",
        )
        notify.ready(f"{inspector_id} listening to the fleet at {', '.join(endpoints)}")
        try:
            fleet.run(stop)
            time.sleep(0.5)  # the last acks leave before the session closes
        finally:
            notify.stopping()
            stats_queryable.undeclare()
            fleet.close()
            if ros2 is not None:
                ros2.close()
    result = status().as_wire()
    write_atomic(out / "inspector_stats.json", json.dumps(result, indent=1).encode())
    return result


def export_fleet_bag(out: Path, bag: Path, overrides: list[str] | None = None) -> dict:
    """`inspector export --ros2-bag` of a fleet folder (OUT/fleet.json): the plan, its markers
    and every Explorer's map as the live fleet output has them (inspector_stub/fleet_ros2.py),
    as an MCAP rosbag2, stamped with the newest bundle's creation time."""
    from inspector_stub.fleet_ros2 import FleetMapOutput, fleet_plan_messages
    from inspector_stub.ros2_io import output_config, write_bag
    from schema.messages import StandoffPlan

    plan = StandoffPlan.model_validate_json((out / "plan.json").read_text())
    bundles = {
        v.explorer_id: HandoverBundle.model_validate_json(
            (out / "explorers" / v.explorer_id / "bundle.json").read_text()
        )
        for v in plan.bundles
    }
    for v in plan.bundles:
        if bundles[v.explorer_id].bundle_version != v.bundle_version:
            raise ValueError(
                f"{out}: plan.json planned {v.explorer_id} v{v.bundle_version}, its bundle.json is another"
            )
    # The registrations this Inspector made of not-surveyed Explorers (OUT/fleet.json), as planned.
    summary = json.loads((out / "fleet.json").read_text())
    done = {
        e: Registration(**{**s["registration"], "tiles": {}, "reference_tiles": {}})
        for e, s in summary.items()
        if "explorer" in s.get("registration", {})
    }
    bundles = apply_registrations(bundles, done)
    config = output_config(out, overrides)
    stamp = max(b.created_ns for b in bundles.values())
    tiles = {e: decode_map_tiles(b, ChunkStore(out / "explorers" / e / "chunks")) for e, b in bundles.items()}
    messages = fleet_plan_messages(plan, bundles, config, stamp)
    messages += FleetMapOutput(config).messages(plan.inspector_id, tiles, bundles, stamp)
    mcap = write_bag(messages, bag, stamp)
    return {
        "bag": str(bag),
        "mcap": str(mcap),
        "bundle_version": plan.bundle_version,
        "topics": {m.topic: m.msgtype for m in messages},
        "targets": len(plan.targets),
        "map_points": sum(len(t.points) for ts in tiles.values() for t in ts),
        "tiles": sum(len(ts) for ts in tiles.values()),
    }
