"""A fleet end to end (issue 23): two Explorers drive one network mine, overlapping by 20 m at a
junction; the second is not told its start pose. `explorer run` on both, the second registering
its map to the first's: the alignment is within 0.10 m and 1 degree of the truth, each Explorer's
fidelity (explorer evaluate, mission frame) holds, a deposit both saw is kept once, and maps that
do not overlap are refused with a named reason. One recording and two runs for the whole file."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ports import free_port
from sim_helpers import topic_messages

from explorer.config import load_config
from explorer.evaluate import Deposit, evaluate
from explorer.fleet.align import REFUSALS, alignment_error, register_maps
from explorer.fleet.merge import bundle_sightings, merge_sightings
from explorer.pcd import read_pcd
from explorer.report import evaluate_run
from explorer.run import run_offline
from explorer.sim.fleet import HALF_RESOLUTION_OVERRIDES, fleet_mine, simulate_fleet, two_robot_fleet
from inspector_stub.fleet_plan import polygon_in_world
from schema import codec
from schema.messages import HandoverBundle

pytestmark = pytest.mark.slow

ROOT = Path(__file__).parents[1]

# 320x240 camera at 5 Hz beside a 64 x 1024 LiDAR at 5 Hz (the oracle at half resolution:
# HALF_RESOLUTION_OVERRIDES)
SENSORS = dict(camera_rate_hz=5.0, lidar_beams=64, lidar_columns=1024)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    out = tmp_path_factory.mktemp("fleet")
    record = simulate_fleet(two_robot_fleet(fleet_mine(seed=0, **SENSORS), overlap_m=20.0), out, progress=False)
    return out, record


@pytest.fixture(scope="module")
def runs(fleet, tmp_path_factory):
    out, record = fleet
    alpha, bravo = record["robots"]
    assert alpha["start_pose_told"] and not bravo["start_pose_told"]
    base = tmp_path_factory.mktemp("runs")
    told = [f"align.world_from_odom={json.dumps(alpha['T_world_odom'])}", "robot_id=alpha"]
    run_offline(out / "alpha", base / "alpha", load_config(None, [*HALF_RESOLUTION_OVERRIDES, *told]), progress=False)
    registered = [
        "align.surveyed=false",
        f"align.reference_run={base / 'alpha'}",
        "align.reference_explorer=alpha",
        "robot_id=bravo",
    ]
    run_offline(
        out / "bravo", base / "bravo", load_config(None, [*HALF_RESOLUTION_OVERRIDES, *registered]), progress=False
    )
    return base


def _bundle(run) -> HandoverBundle:
    return codec.decode_as((run / "handover.msgpack").read_bytes(), HandoverBundle)


def _scored_targets(targets, bundles, frames, record) -> dict:
    """Planned targets as the polygons they were planned from, moved into the mission frame by
    `frames` (explorer -> T_world_odom), scored against every deposit some Explorer saw (a deposit
    planned twice is a false positive): `evaluate`'s overall figures."""
    polygons = {(n, p.deposit_id, p.part): p for n, b in bundles.items() for p in b.polygons}
    planned = []
    for t in targets:
        explorer = t.sources[0].explorer_id
        p = polygon_in_world(polygons[(explorer, t.deposit_id, t.part)], frames[explorer])
        planned.append(Deposit(f"{explorer}.{t.deposit_id}.{t.part}", p.mineral, p.centroid, p.normal, p.corners, 0))
    truth = [Deposit.from_dict({**d, "corners": d["rectangle"]}) for d in record["deposits"] if d["seen_by"]]
    return evaluate(planned, truth)["overall"]


def test_fleet_recording_shares_its_truth_and_starts_each_odometry_at_its_own_pose(fleet):
    out, record = fleet
    assert record["driven_overlap_m"]["alpha/bravo"] >= 20.0
    ids = [d["id"] for d in record["deposits"]]
    assert ids == list(range(1, len(ids) + 1))
    both = [d for d in record["deposits"] if len(d["seen_by"]) == 2]
    assert len(both) >= 3  # the overlap carries deposits both cameras saw
    shared = {d["id"]: d for d in record["deposits"]}
    for robot in record["robots"]:
        truth = json.loads((out / robot["name"] / "ground_truth.json").read_text())
        assert [d["id"] for d in truth["deposits"]] == robot["deposits_seen"]
        for d in truth["deposits"]:  # one truth: the same deposit, wherever a robot saw it
            assert d["centroid"] == shared[d["id"]]["centroid"] and robot["name"] in shared[d["id"]]["seen_by"]
        odom = topic_messages(out / robot["name"] / "bag", "/odom")[0].pose.pose
        gt = topic_messages(out / robot["name"] / "bag", "/ground_truth/odom")[0].pose.pose
        assert np.allclose([odom.position.x, odom.position.y, odom.position.z, odom.orientation.w], [0, 0, 0, 1])
        assert np.allclose([gt.position.x, gt.position.y], np.asarray(robot["T_world_odom"])[:2, 3], atol=1e-6)
    a, b = (np.asarray(r["T_world_odom"]) for r in record["robots"])
    assert np.linalg.norm(a[:3, 3] - b[:3, 3]) > 10.0  # the start poses really differ


def test_alignment_recovers_the_start_pose_the_pipeline_was_not_given(fleet, runs):
    _, record = fleet
    alignment = _bundle(runs / "bravo").alignment
    assert alignment is not None and alignment.status == "registered" and alignment.reference_explorer == "alpha"
    T_true = np.asarray(record["robots"][1]["T_world_odom"])
    # Error where the maps are used: at the overlap's centre (the junction, in bravo's odometry frame).
    junction = np.linalg.inv(T_true) @ np.r_[np.asarray(record["deposits"][0]["centroid"]), 1.0]
    metres, degrees = alignment_error(np.asarray(alignment.world_from_odom), T_true, junction[:3])
    assert metres <= 0.10 and degrees <= 1.0, (metres, degrees)
    assert _bundle(runs / "alpha").alignment.status == "surveyed"


def test_each_explorers_fidelity_holds_in_the_mission_frame(fleet, runs):
    out, _ = fleet
    for name in ("alpha", "bravo"):
        metrics, _ = evaluate_run(runs / name, out / name / "ground_truth.json")
        overall = metrics["overall"]
        assert overall["recall"] >= 0.9 and overall["precision"] >= 0.9, (name, overall)


def test_a_deposit_both_explorers_saw_is_kept_once(fleet, runs):
    _, record = fleet
    sightings = []
    for name in ("alpha", "bravo"):
        bundle = _bundle(runs / name)
        sightings += bundle_sightings(bundle, np.asarray(bundle.alignment.world_from_odom))
    truth = [Deposit.from_dict({**d, "corners": d["rectangle"]}) for d in record["deposits"] if d["seen_by"]]

    def scored(kept):
        pred = [
            Deposit(f"{s.explorer_id}.{s.deposit_id}.{s.part}", s.mineral, s.centroid, s.normal, s.corners, 0)
            for s in kept
        ]
        return evaluate(pred, truth)["overall"]

    before = scored(sightings)
    merged = merge_sightings(sightings)
    after = scored([sightings[i] for m in merged for i in m.keep])
    # Before merging, every deposit both saw is there twice (an unmatched duplicate each).
    assert before["n_pred"] - before["true_positives"] >= 3
    assert after["precision"] == 1.0 and after["recall"] >= 0.9, after
    assert sum(m.duplicated for m in merged) >= 3
    for m in merged:
        if m.duplicated:
            assert {e for e, _ in m.sources} == {"alpha", "bravo"} and m.sources[0][0] == sightings[
                m.keep[0]
            ].explorer_id


def test_two_inspectors_plan_every_deposit_either_explorer_saw_exactly_once(fleet, runs):
    """The worst case for duplicates: each Explorer gives all its areas to a different Inspector
    (alpha's to inspector-1, bravo's to inspector-2). Both Inspectors merge the same two bundles,
    so a deposit both saw is planned only by the Inspector its better-observed polygon's area
    belongs to; together they plan every deposit either saw once."""
    from explorer.config import InspectorConfig
    from inspector_stub.fleet_plan import plan_fleet
    from schema.messages import InspectorAreas

    _, record = fleet
    owner = {"alpha": "inspector-1", "bravo": "inspector-2"}
    bundles = {}
    for name, inspector in owner.items():
        bundle = _bundle(runs / name)
        areas = sorted(a.area_id for a in bundle.scene_graph.areas)
        split = [
            InspectorAreas(inspector_id=i, area_ids=areas if i == inspector else []) for i in sorted(owner.values())
        ]
        bundles[name] = bundle.model_copy(update={"assignments": split})
    targets = [t for i in sorted(owner.values()) for t in plan_fleet(bundles, i, InspectorConfig()).plan.targets]
    frames = {n: np.asarray(b.alignment.world_from_odom) for n, b in bundles.items()}
    overall = _scored_targets(targets, bundles, frames, record)
    assert overall["precision"] == 1.0 and overall["recall"] >= 0.9, overall  # no deposit twice, hardly one missed
    both = [t for t in targets if {s.explorer_id for s in t.sources} == {"alpha", "bravo"}]
    assert len(both) >= 3
    # Merging off: the duplicates come back.
    off = InspectorConfig(merge={"enabled": False})
    n_off = sum(len(plan_fleet(bundles, i, off).plan.targets) for i in sorted(owner.values()))
    assert n_off >= len(targets) + 3


def test_maps_that_do_not_overlap_are_refused_with_a_named_reason(fleet, runs, tmp_path):
    """Bravo on a route that does not overlap alpha's: in the same mine (seed 0), along B, ending
    30 m before the cross-cut (the fleet's small default sensors: its map is all this needs)."""
    _, record = fleet
    apart = two_robot_fleet(fleet_mine(seed=0), overlap_m=20.0, overlapping=False)
    simulate_fleet(apart.model_copy(update={"robots": apart.robots[1:]}), tmp_path / "sim", progress=False)
    run_offline(tmp_path / "sim" / "bravo", tmp_path / "run", load_config(None, ["robot_id=bravo"]), progress=False)

    def points(folder):
        f = read_pcd(folder / "map.pcd")
        return np.column_stack([f["x"], f["y"], f["z"]]).astype(np.float64)

    T_alpha = np.asarray(record["robots"][0]["T_world_odom"])
    alpha_world = points(runs / "alpha") @ T_alpha[:3, :3].T + T_alpha[:3, 3]
    result = register_maps(points(tmp_path / "run"), alpha_world, load_config().align)
    assert result.status == "refused" and result.reason in REFUSALS, (result.reason, result.detail)


def test_the_live_fleet_inspector_registers_an_explorer_whose_start_was_not_surveyed(fleet, runs, tmp_path, supervisor):
    """Live (issue 23, part 4): two real handover nodes replaying the runs' maps and scene graphs
    (bench/fleet_link.py's replay), alpha told its surveyed start, bravo not (its handover node
    publishes `refused` / `not_registered`), and two `inspector listen --fleet` processes over
    loopback. inspector-1 (planning every area: plan_others) registers bravo's received map to
    alpha's itself: within 0.10 m and 1 degree of the truth at the junction, both Explorers'
    deposits planned in one frame (each once), the registration in fleet.json and bravo's
    registered frame on the export's /tf_static. inspector-2 asks more overlap of a registration
    than any map holds: it refuses bravo (`too_few_points`, counted) and plans alpha's areas only."""
    from rosbags.highlevel import AnyReader
    from typer.testing import CliRunner

    from explorer.mission import EXPLORER_ZENOH, INSPECTOR_ZENOH
    from explorer.mission import Mission as MissionSpec
    from inspector_stub.cli import app
    from schema.messages import StandoffPlan

    _, record = fleet
    mission, stopfile = "m-fleet-live", tmp_path / "stop"
    T_alpha = np.asarray(_bundle(runs / "alpha").alignment.world_from_odom)
    told = {
        "alpha": [f"align.world_from_odom={json.dumps(T_alpha.tolist())}"],
        "bravo": ["align.surveyed=false"],
    }
    missions, feeders = {}, []
    for name, align in told.items():
        missions[name] = spec = MissionSpec(
            mission,
            f"tcp/127.0.0.1:{free_port()}",
            tmp_path / name,
            overrides=(f"robot_id={name}", *align),
            explorer_zenoh=EXPLORER_ZENOH,
            logs=tmp_path,
            cwd=ROOT,
        )
        spec.node("handover", name=f"handover-{name}").start(supervisor)
        log = (tmp_path / f"replay-{name}.log").open("w")
        argv = [sys.executable, str(ROOT / "bench" / "fleet_link.py"), "replay", str(runs / name), spec.endpoint]
        feeders.append(
            subprocess.Popen([*argv, mission, name, str(stopfile)], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        )
    settings = {
        "inspector-1": ["inspector.plan_others=true"],
        "inspector-2": ["inspector.registration.align.min_overlap_points=100000000"],
    }
    outs = {i: tmp_path / i for i in settings}
    for i, overrides in settings.items():
        missions["alpha"].inspector(
            outs[i],
            i,
            "--fleet",
            "--connect",
            missions["bravo"].endpoint,
            zenoh_config=INSPECTOR_ZENOH,
            overrides=overrides,
            name=i,
        ).start(supervisor)

    def registered(out: Path) -> dict | None:
        """fleet.json once this Inspector planned both bundles after registering bravo."""
        try:
            summary = json.loads((out / "fleet.json").read_text())
            plan = StandoffPlan.model_validate_json((out / "plan.json").read_text())
        except (FileNotFoundError, ValueError):
            return None
        done = summary.get("bravo", {}).get("registration", {}).get("explorer")
        return summary if done and len(plan.bundles) == 2 else None

    try:
        deadline, summaries = time.monotonic() + 240, {}
        while time.monotonic() < deadline:
            assert all(p.poll() is None for p in feeders), "a replay ended early"
            summaries = {i: registered(out) for i, out in outs.items()}
            if all(summaries.values()):
                break
            time.sleep(0.5)
        else:
            raise AssertionError(f"the Inspectors never registered bravo: {summaries}")
    finally:
        stopfile.touch()
        supervisor.stop_all()
        for p in feeders:
            p.wait(timeout=30)
    # inspector-2: refused by name, counted, bravo left unplanned.
    refused = summaries["inspector-2"]["bravo"]
    assert refused["registration"]["status"] == "refused" and refused["refused"] == "too_few_points", refused
    assert refused["planned_areas"] == [] and refused["registration"]["by"] == "inspector-2"
    stats = json.loads((outs["inspector-2"] / "inspector_stats.json").read_text())
    assert stats["errors"].get("alignment_too_few_points") == 1, stats["errors"]
    other = StandoffPlan.model_validate_json((outs["inspector-2"] / "plan.json").read_text())
    assert {s.explorer_id for t in other.targets for s in t.sources} <= {"alpha"}
    out, summary = outs["inspector-1"], summaries["inspector-1"]
    registration = summary["bravo"]["registration"]
    print("bravo registered live:", {k: v for k, v in registration.items() if k != "world_from_odom"})
    assert registration["status"] == "registered", registration
    assert registration["reference_explorer"] == "alpha" and registration["by"] == "inspector-1"
    received = HandoverBundle.model_validate_json((out / "explorers" / "bravo" / "bundle.json").read_text())
    assert received.alignment.status == "refused" and received.alignment.reason == "not_registered"
    T_true = np.asarray(record["robots"][1]["T_world_odom"])
    junction = np.linalg.inv(T_true) @ np.r_[np.asarray(record["deposits"][0]["centroid"]), 1.0]
    T_bravo = np.asarray(registration["world_from_odom"])
    metres, degrees = alignment_error(T_bravo, T_true, junction[:3])
    print(f"live registration error at the junction: {metres * 1000:.1f} mm, {degrees:.3f} deg")
    assert metres <= 0.10 and degrees <= 1.0, (metres, degrees)
    # Both Explorers' deposits planned in one frame, each once (this Inspector holds every area).
    plan = StandoffPlan.model_validate_json((out / "plan.json").read_text())
    assert not summary["bravo"]["refused"] and summary["bravo"]["planned_areas"]
    assert {s.explorer_id for t in plan.targets for s in t.sources} == {"alpha", "bravo"}
    bundles = {n: HandoverBundle.model_validate_json((out / "explorers" / n / "bundle.json").read_text()) for n in told}
    overall = _scored_targets(plan.targets, bundles, {"alpha": T_alpha, "bravo": T_bravo}, record)
    assert overall["precision"] == 1.0 and overall["recall"] >= 0.9, overall
    # The export ties bravo's frame to the mission frame by the registration, as the live /tf_static.
    bag = tmp_path / "bag"
    result = CliRunner(env={"COLUMNS": "2000"}).invoke(app, ["export", "--from", str(out), "--ros2-bag", str(bag)])
    assert result.exit_code == 0, result.output
    with AnyReader([bag]) as reader:
        tf = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages() if c.topic == "/tf_static"]
    moved = {t.child_frame_id: t.transform.translation for m in tf for t in m.transforms}
    assert np.allclose([moved["bravo/odom"].x, moved["bravo/odom"].y, moved["bravo/odom"].z], T_bravo[:3, 3])
