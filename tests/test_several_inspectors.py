"""Three Inspectors share the areas and recover from the loss of one (issue 13, part 5): the
Explorer's processes (`explorer serve --exit-when-acked all`) and three `inspector listen`
processes, each its own OS process and Zenoh session over loopback, on a short simulated
recording. Once inspector-2 holds areas it is SIGKILLed; the handover node keeps it live for
`handover.reassign_after_s`, then gives its areas to the two others in a new version, which they
plan and acknowledge, and serve stops. At the end every area of the last bundle is planned by
exactly one live Inspector; no version made within reassign_after_s of the kill moved the killed
one's areas, and the first version the handover node made after dropping it did. Durations are
printed, not asserted (a loaded 2-core machine stretches them): the move is bound to the drop
by order, the drop to the grace by the node's own clock."""

from __future__ import annotations

import json
import re
import signal
import threading
import time
from pathlib import Path

import pytest
from ports import free_port
from sim_helpers import short_recording

from explorer.channels import Keys
from explorer.mission import EXPLORER_ZENOH, INSPECTOR_ZENOH
from explorer.mission import Mission as MissionSpec
from explorer.node_stats import NodeStats, decode_counted
from explorer.transport import connect_retry, open_session
from inspector_stub.node import load_versions
from schema.messages import HandoverBundle, StandoffPlan

pytestmark = pytest.mark.slow

ROOT = Path(__file__).parents[1]
MISSION = "m-three"
INSPECTORS = ["inspector-1", "inspector-2", "inspector-3"]
KILLED = "inspector-2"
REASSIGN_AFTER_S = 4.0
BUNDLE_LINE = re.compile(r"bundle v(\d+): .* areas by Inspector (.*)$")


class BundleWatch:
    """Every bundle version as it arrives on a client session of the Explorer's router:
    (bundle, arrival time.time_ns())."""

    def __init__(self, endpoint: str):
        self.endpoint = endpoint
        self.seen: list[tuple[HandoverBundle, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _on_bundle(self, sample) -> None:
        decoded = decode_counted(
            sample.payload.to_bytes(), HandoverBundle, NodeStats("watch"), key=str(sample.key_expr)
        )
        if decoded is not None:
            self.seen.append((decoded.message, time.time_ns()))

    def _run(self) -> None:
        import zenoh.ext as ze

        with open_session(
            mode="client",
            connect=[self.endpoint],
            extra_json5=connect_retry(),
        ) as session:
            sub = ze.declare_advanced_subscriber(
                session,
                Keys(MISSION).bundle("explorer-1"),
                self._on_bundle,
                history=ze.HistoryConfig(detect_late_publishers=True, max_samples=1),
                recovery=ze.RecoveryConfig(heartbeat=True),
            )
            self._stop.wait()
            sub.undeclare()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30)


def _latest_record(out: Path):
    try:
        records = load_versions(out)
    except (FileNotFoundError, json.JSONDecodeError, ValueError):  # not written yet, or mid-rewrite
        return None
    return records[-1] if records else None


def test_three_inspectors_partition_every_area_and_recover_from_losing_one(tmp_path, supervisor):
    recording = short_recording(tmp_path / "mine", seed=5)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    outs = {i: tmp_path / i for i in INSPECTORS}
    mission = MissionSpec(
        MISSION,
        endpoint,
        tmp_path / "state",
        overrides=(
            "nodes.publish_every_frames=10",
            # 1 m linkage: this drive's deposits form three areas (5 m: fewer than Inspectors).
            "plan.area_linkage_m=1.0",
            f"handover.reassign_after_s={REASSIGN_AFTER_S}",
        ),
        explorer_zenoh=EXPLORER_ZENOH,
        logs=tmp_path,  # serve.log, <inspector id>.log
        cwd=ROOT,
    )
    serve_process = mission.serve(recording, 0, exit_when_acked="all", timeout_s=240).wrapped("nice", "-n", "10")
    serve = serve_process.start(supervisor)
    procs = {}
    for i in INSPECTORS:
        outs[i].mkdir(parents=True, exist_ok=True)
        listen = mission.inspector(
            outs[i], i, zenoh_config=INSPECTOR_ZENOH, overrides=["inspector.footprint_m=0.4"], name=i
        )
        procs[i] = listen.start(supervisor)
    watch = BundleWatch(endpoint)
    kill_ns = None
    try:
        deadline = time.monotonic() + 240
        while kill_ns is None and time.monotonic() < deadline:
            assert serve.poll() is None, (
                f"serve ended before {KILLED} held areas:\n{(tmp_path / 'serve.log').read_text()[-3000:]}"
            )
            record = _latest_record(outs[KILLED])
            if record is not None and record.assigned_areas:
                procs[KILLED].send_signal(signal.SIGKILL)
                kill_ns = time.time_ns()
                killed_areas = record.assigned_areas
                killed_version = record.bundle_version
            time.sleep(0.05)
        assert kill_ns is not None, f"{KILLED} never held an area"
        procs[KILLED].wait(timeout=10)
        assert serve.wait(timeout=240) == 0, (tmp_path / "serve.log").read_text()[-4000:]
    finally:
        supervisor.stop_all()  # the Inspectors, then serve (if it is still running)
        watch.stop()
    serve_log = (tmp_path / "serve.log").read_text()

    # Versions as the router carried them: each assigns every area of its graph exactly once.
    bundles = {b.bundle_version: b for b, _ in watch.seen}
    last = max(bundles.values(), key=lambda b: b.bundle_version)
    for b in bundles.values():
        named = [a for x in b.assignments for a in x.area_ids]
        assert sorted(named) == sorted(a.area_id for a in b.scene_graph.areas) and len(named) == len(set(named))
    three = [b for b in bundles.values() if [x.inspector_id for x in b.assignments] == INSPECTORS]
    assert three, (
        f"no version assigned areas to all three Inspectors: {[(b.bundle_version, b.assignments) for b in bundles.values()]}"
    )
    # The version that moved the killed one's areas, and when it was made.
    after = sorted(
        (
            b
            for b in bundles.values()
            if b.bundle_version > killed_version and KILLED not in {x.inspector_id for x in b.assignments}
        ),
        key=lambda b: b.bundle_version,
    )
    assert after, f"no version without {KILLED} after v{killed_version}"
    moved = after[0]
    delay_s = (moved.created_ns - kill_ns) * 1e-9
    before = bundles.get(moved.bundle_version - 1) or bundles[killed_version]
    # The handover node's own account: when it saw the token go, when it dropped the Inspector,
    # and the versions it made after that (log lines in serve's output, in order).
    lines = serve_log.splitlines()
    gone = next(n for n, line in enumerate(lines) if f"Inspector {KILLED}'s liveliness is gone" in line)
    dropped = next(
        n for n, line in enumerate(lines) if f"Inspector {KILLED} gone for" in line and "no longer live" in line
    )
    grace_s = float(re.search(r"gone for ([\d.]+) s", lines[dropped]).group(1))
    made_after = [m for line in lines[dropped:] if (m := BUNDLE_LINE.search(line))]
    stamp = lambda n: time.mktime(time.strptime(lines[n][:19], "%Y-%m-%d %H:%M:%S")) + int(lines[n][20:23]) / 1000  # noqa: E731
    print(
        f"\n{KILLED} killed holding areas {killed_areas} (v{killed_version}); token gone at the handover node "
        f"{stamp(gone) - kill_ns * 1e-9:.2f} s after the kill, dropped {grace_s:.1f} s after that (reassign_after_s {REASSIGN_AFTER_S}); "
        f"v{moved.bundle_version} moved its areas, made {delay_s:.2f} s after the kill; {len(bundles)} versions seen, last v{last.bundle_version}"
    )
    assert gone < dropped and grace_s >= REASSIGN_AFTER_S
    assert all(
        KILLED in {x.inspector_id for x in b.assignments}
        for b in bundles.values()
        if killed_version <= b.bundle_version and b.created_ns < kill_ns + REASSIGN_AFTER_S * 1e9
    ), "areas moved within the grace"
    assert (
        made_after
        and int(made_after[0].group(1)) == moved.bundle_version
        and f"'{KILLED}'" not in made_after[0].group(2)
    ), "the first version made after the drop must move the killed one's areas"
    assert all(
        KILLED not in {x.inspector_id for x in b.assignments}
        for b in bundles.values()
        if b.bundle_version >= moved.bundle_version
    )
    old = {a: x.inspector_id for x in before.assignments for a in x.area_ids}
    new = {a: x.inspector_id for x in moved.assignments for a in x.area_ids}
    assert [x.inspector_id for x in moved.assignments] == ["inspector-1", "inspector-3"]
    assert all(new[a] == o for a, o in old.items() if o != KILLED and a in new), "a live Inspector's area moved"
    assert {a for a, o in old.items() if o == KILLED} <= set(new)

    # Every area of the last version planned by exactly one live Inspector, from their OUT folders.
    live = [i for i in INSPECTORS if i != KILLED]
    planned: dict[int, list[str]] = {}
    for i in live:
        plan = StandoffPlan.model_validate_json((outs[i] / "plan.json").read_text())
        record = load_versions(outs[i])[-1]
        assert plan.bundle_version == record.bundle_version == last.bundle_version
        assert record.assigned_areas == last.areas_of(i) == record.planned_areas
        assert {t.area_id for t in plan.targets} <= set(record.planned_areas)
        for a in record.planned_areas:
            planned.setdefault(a, []).append(i)
    assert sorted(planned) == sorted(a.area_id for a in last.scene_graph.areas)
    assert all(len(who) == 1 for who in planned.values()), planned
    with_polygons = {p.area_id for p in last.polygons}
    targets = {
        i: {t.area_id for t in StandoffPlan.model_validate_json((outs[i] / "plan.json").read_text()).targets}
        for i in live
    }
    assert set().union(*targets.values()) == with_polygons and not (targets[live[0]] & targets[live[1]])
    assert (
        f"{live} hold bundle v{last.bundle_version}: stopping" in serve_log
    )  # `--exit-when-acked all`: the two live ones
