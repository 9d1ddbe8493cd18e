"""`explorer run` end to end on a short simulated recording: outputs, evaluation, and a run
killed with SIGKILL part-way that resumes from its checkpoint to the same result."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from sim_helpers import short_recording

from explorer.config import load_config
from explorer.report import evaluate_run
from explorer.run import RunError, run_offline
from schema import codec
from schema.messages import HandoverBundle

ROOT = Path(__file__).parents[1]
DETERMINISTIC = ["model.ransac_backend=numpy", "track.checkpoint_every_frames=4"]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return short_recording(tmp_path_factory.mktemp("sim") / "mine", seed=11)


@pytest.fixture(scope="module")
def finished_run(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    stats = run_offline(recording, out, load_config(None, DETERMINISTIC), progress=False)
    return out, stats


def _bundle(out: Path) -> HandoverBundle:
    return codec.decode_as((out / "handover.msgpack").read_bytes(), HandoverBundle)


def test_outputs_and_stats(finished_run):
    out, stats = finished_run
    for name in (
        "handover.msgpack",
        "handover.json",
        "map.pcd",
        "semantic_map.pcd",
        "config.yaml",
        "stats.json",
        "fig5.npz",
    ):
        assert (out / name).exists(), name
    assert not (out / "checkpoint").exists()
    bundle = _bundle(out)
    assert json.loads((out / "handover.json").read_text())["bundle_version"] == bundle.bundle_version
    assert stats["segmenter"] == "oracle" and stats["frames"] >= 25 and stats["frame_errors"] == {}
    assert bundle.scene_graph.segmenter.startswith("oracle (simulator ground truth")  # the bundle says so too
    assert stats["counts"]["polygons"] == len(bundle.polygons) >= 1
    assert stats["counts"]["map_points"] > 10_000
    assert set(stats["stage_time"]) >= {"see", "locate", "track", "model", "plan"}
    assert stats["bytes"]["raw_semantic_cloud"] > stats["bytes"]["bundle_without_tiles"]
    for p in bundle.polygons:
        assert abs(np.linalg.norm(p.normal) - 1) < 1e-6 and p.area_m2 > 0


def test_evaluate_writes_metrics_and_plots(finished_run, recording):
    out, _ = finished_run
    metrics, table = evaluate_run(out, recording / "ground_truth.json")
    assert (out / "metrics.json").exists() and "overall" in table
    assert metrics["overall"]["true_positives"] >= 1
    # The run traced the ground truth: every deposit has a verdict, the matched ones (whole or
    # split) are the true positives, and every false positive has its origin.
    assert (out / "miss_trace.json").exists() and "per deposit:" in table
    verdicts = [e["verdict"] for e in metrics["explanations"]["truth"]]
    assert len(verdicts) == metrics["overall"]["n_truth"]
    assert sum(v in ("matched", "split") for v in verdicts) == metrics["overall"]["true_positives"]
    assert (
        len(metrics["explanations"]["false_positives"])
        == metrics["overall"]["n_pred"] - metrics["overall"]["true_positives"]
    )
    assert all(e["reason"] for e in metrics["explanations"]["truth"] + metrics["explanations"]["false_positives"])
    assert sorted(p.name for p in (out / "plots").glob("*.png")) == [
        "condensation.png",
        "confidence_histogram.png",
        "inlier_ratio_vs_size.png",
        "polygon_area.png",
    ]


def test_sigkill_part_way_then_resume_gives_the_same_bundle(finished_run, recording, tmp_path):
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-c",
        "from explorer.cli import app; app()",
        "run",
        "--input",
        str(recording),
        "--out",
        str(out),
        "--quiet",
    ]
    for item in DETERMINISTIC:
        cmd += ["--set", item]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while not (out / "checkpoint" / "manifest.json").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (out / "checkpoint" / "manifest.json").exists() and not (out / "stats.json").exists(), (
        "the run was not killed part-way"
    )
    resumed = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    stats = json.loads((out / "stats.json").read_text())
    assert stats["resumed_at_frame"] and stats["resumed_at_frame"] % 4 == 0
    a, b = _bundle(finished_run[0]), _bundle(out)
    assert len(a.polygons) == len(b.polygons)
    for p, q in zip(a.polygons, b.polygons, strict=True):
        assert (p.deposit_id, p.part, p.mineral, p.n_points) == (q.deposit_id, q.part, q.mineral, q.n_points)
        np.testing.assert_allclose(p.corners, q.corners, atol=1e-9)
        np.testing.assert_allclose(p.normal, q.normal, atol=1e-12)


def test_checkpoint_from_another_config_is_refused(recording, tmp_path):
    cfg = load_config(None, DETERMINISTIC)
    from explorer import map_checkpoint
    from explorer.pipeline import Mapping

    map_checkpoint.save(tmp_path / "checkpoint", Mapping(cfg), "0" * 16, {})
    with pytest.raises(RunError, match="another config"):
        run_offline(recording, tmp_path, cfg, progress=False)


def test_oracle_without_ground_truth_is_a_clear_error(recording, tmp_path):
    bag = tmp_path / "bare" / "bag"
    shutil.copytree(recording / "bag", bag)  # a bag with no ground_truth.json beside it
    with pytest.raises(RunError, match="ground_truth.json"):
        run_offline(bag, tmp_path / "out", load_config(None, []), progress=False)


def _curved_wall_scan(index: int, sensor_y: float):
    """One scan of a cylindrical wall (radius 2 m about the z axis) from (0, sensor_y, 1): a
    10 cm vein along it (L = 2, S = 1) over +-40 degrees of arc, the rest rock."""
    from explorer.locate.project import AUGMENTED_CLOUD_DTYPE
    from explorer.pipeline import PerceivedScan

    rng = np.random.default_rng(index)
    phi, z = (g.ravel() for g in np.meshgrid(np.arange(-1.2, 1.2, 0.01), np.arange(0.0, 2.5, 0.02)))
    world = np.c_[2.0 * np.cos(phi), 2.0 * np.sin(phi), z] + rng.normal(0, 0.003, (phi.size, 3))
    vein = (np.abs(phi) <= np.radians(40)) & (np.abs(z - 1.2) <= 0.05)
    T = np.eye(4)
    T[:3, 3] = [0.0, sensor_y, 1.0]
    cloud = np.zeros(phi.size, AUGMENTED_CLOUD_DTYPE)
    local = world - T[:3, 3]
    cloud["x"], cloud["y"], cloud["z"] = local[:, 0], local[:, 1], local[:, 2]
    cloud["L"][vein], cloud["S"][vein], cloud["c"][vein] = 2, 1, 0.6
    return PerceivedScan(index, 1000 * index, T, cloud, np.ones(phi.size, bool), np.zeros((0, 2)), {})


def test_vein_seen_in_two_pieces_is_one_deposit_in_one_box():
    """A vein occluded in its middle: two Track boxes, one polygon, and the schema's deposit box
    is the union of both (not the first piece's box)."""
    from explorer.locate.project import AUGMENTED_CLOUD_DTYPE
    from explorer.pipeline import Mapping, PerceivedScan, to_schema

    x, z = (g.ravel() for g in np.meshgrid(np.arange(-0.5, 4.0, 0.01), np.arange(0.0, 2.5, 0.02)))
    wall = np.c_[x, np.full(x.size, 2.0), z]  # the wall y = 2, seen from y = 0
    in_vein = np.abs(z - 1.2) <= 0.05
    pieces = [in_vein & (x <= 1.5), in_vein & (x >= 1.9)]  # 0.4 m hidden between them
    cfg = load_config(None, DETERMINISTIC)
    mapping = Mapping(cfg)
    for k in range(3):
        cloud = np.zeros(x.size, AUGMENTED_CLOUD_DTYPE)
        local = wall + np.random.default_rng(k).normal(0, 0.003, wall.shape) - [1.5, 0.0, 1.0]
        cloud["x"], cloud["y"], cloud["z"] = local.T
        for instance, piece in enumerate(pieces, start=1):
            cloud["L"][piece], cloud["S"][piece], cloud["c"][piece] = 2, instance, 0.6
        T = np.eye(4)
        T[:3, 3] = [1.5, 0.0, 1.0]
        mapping.integrate(PerceivedScan(k, 1000 * k, T, cloud, np.ones(x.size, bool), np.zeros((0, 2)), {}))
    boxes = sorted(mapping.deposit_map.iter_boxes(), key=lambda b: b.box_id)
    assert len(boxes) == 2
    polygons = mapping.polygons()
    (poly,) = polygons
    assert poly.member_box_ids == tuple(b.box_id for b in boxes) and poly.deposit_id == boxes[0].box_id
    assert poly.length == pytest.approx(4.49, abs=0.05)  # x from -0.5 to 3.99, the hidden part included
    graph, (wire,) = to_schema(mapping.scene_graph(polygons, mine_id="m"), mapping)
    (deposit,) = graph.deposits
    np.testing.assert_allclose(deposit.box.bbox_min, np.min([b.aabb_min for b in boxes], axis=0))
    np.testing.assert_allclose(deposit.box.bbox_max, np.max([b.aabb_max for b in boxes], axis=0))
    assert (deposit.box.bbox_min[0], deposit.box.bbox_max[0]) == (
        pytest.approx(-0.5, abs=0.03),
        pytest.approx(3.99, abs=0.03),
    )
    assert deposit.box.n_points == sum(b.n_points for b in boxes)
    assert np.all(deposit.box.bbox_min <= wire.bbox_min + 1e-9) and np.all(deposit.box.bbox_max >= wire.bbox_max - 1e-9)


def test_mapping_orients_a_vein_by_the_map_around_it_and_round_trips():
    from explorer.pipeline import Mapping

    cfg = load_config(None, DETERMINISTIC)
    mapping = Mapping(cfg)
    for k, y in enumerate((-0.3, 0.0, 0.3)):
        mapping.integrate(_curved_wall_scan(k, y))
    (poly,) = mapping.polygons()
    # The wall under the vein is symmetric about the x axis: its normal towards the sensors is -x.
    assert np.degrees(np.arccos(poly.normal @ [-1.0, 0, 0])) < 2.0
    assert poly.length == pytest.approx(2 * 2.0 * np.sin(np.radians(40)), abs=0.05)
    # Model reads the accumulated map, so the map is part of the state a resume restores.
    resumed = Mapping(cfg)
    resumed.restore(mapping.state())
    (again,) = resumed.polygons()
    np.testing.assert_array_equal(again.normal, poly.normal)
    np.testing.assert_array_equal(again.corners, poly.corners)
    # Without the map the vein's own plane is the horizontal plane of the arc. (Both rules that
    # read the map off: the strip rule, and the curved-patch rule, which would take the arc, 10 cm
    # tall against its 0.47 m sagitta, for a thin patch and orient it by the map too.)
    bare = Mapping(load_config(None, [*DETERMINISTIC, "model.strip_max_elongation=0", "model.split_min_flatness=0"]))
    bare.restore(mapping.state())
    assert np.degrees(np.arccos(abs(bare.polygons()[0].normal @ [-1.0, 0, 0]))) > 45
