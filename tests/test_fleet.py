"""A fleet end to end (issue 23): two Explorers drive one network mine, overlapping by 20 m at a
junction; the second is not told its start pose. `explorer run` on both, the second registering
its map to the first's: the alignment is within 0.10 m and 1 degree of the truth, each Explorer's
fidelity (explorer evaluate, mission frame) holds, a deposit both saw is kept once, and maps that
do not overlap are refused with a named reason. One recording and two runs for the whole file."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sim_helpers import topic_messages

from explorer.config import load_config
from explorer.evaluate import Deposit, evaluate
from explorer.fleet.align import REFUSALS, alignment_error, register_maps
from explorer.fleet.merge import bundle_sightings, merge_sightings
from explorer.pcd import read_pcd
from explorer.report import evaluate_run
from explorer.run import run_offline
from explorer.sim.fleet import fleet_mine, simulate_fleet, two_robot_fleet
from schema import codec
from schema.messages import HandoverBundle

pytestmark = pytest.mark.slow

# 320x240 camera at 5 Hz beside a 64 x 1024 LiDAR at 5 Hz: half the default image side, so the
# oracle's pixel scales (tuned at 640x480) are halved with it, and a_min (an area) quartered.
SENSORS = dict(camera_rate_hz=5.0, lidar_beams=64, lidar_columns=1024)
HALF_RESOLUTION = [
    "see.a_min_px=50",
    "see.oracle.erode_px=1",
    "see.oracle.blur_sigma_px=1.5",
    "see.oracle.noise_scale_px=3",
    "see.oracle.miss_scale_px=15",
    "see.oracle.false_blob_scale_px=6",
]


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
    run_offline(out / "alpha", base / "alpha", load_config(None, HALF_RESOLUTION + told), progress=False)
    registered = [
        "align.surveyed=false",
        f"align.reference_run={base / 'alpha'}",
        "align.reference_explorer=alpha",
        "robot_id=bravo",
    ]
    run_offline(out / "bravo", base / "bravo", load_config(None, HALF_RESOLUTION + registered), progress=False)
    return base


def _bundle(run) -> HandoverBundle:
    return codec.decode_as((run / "handover.msgpack").read_bytes(), HandoverBundle)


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
    polygons = {(n, p.deposit_id, p.part): p for n, b in bundles.items() for p in b.polygons}
    targets = [t for i in sorted(owner.values()) for t in plan_fleet(bundles, i, InspectorConfig()).plan.targets]
    planned = []
    for t in targets:
        explorer = t.sources[0].explorer_id
        p = polygons[(explorer, t.deposit_id, t.part)]
        T = np.asarray(bundles[explorer].alignment.world_from_odom)
        planned.append(
            Deposit(
                f"{explorer}.{t.deposit_id}.{t.part}",
                p.mineral,
                T[:3, :3] @ p.centroid + T[:3, 3],
                T[:3, :3] @ p.normal,
                p.corners @ T[:3, :3].T + T[:3, 3],
                0,
            )
        )
    truth = [Deposit.from_dict({**d, "corners": d["rectangle"]}) for d in record["deposits"] if d["seen_by"]]
    overall = evaluate(planned, truth)["overall"]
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
