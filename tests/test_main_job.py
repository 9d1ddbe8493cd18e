"""The main job (`explorer demo`, explorer/mainjob/) end to end on a short simulated mission:
the Explorer's processes and an Inspector as separate processes over loopback Zenoh (plain, and once
more with --secure: mutual TLS, access control, signed bundles), then the
received bundle scored and drawn. Checks the outputs exist and agree with each other, that the
HTML report renders in headless Chromium with every image loaded, and that the Rerun file reads
back with the entities the docs promise."""

from __future__ import annotations

import json
import re
import shutil

import pytest
from chromium import CHROMIUM, SKIP_REASON, image_check
from sim_helpers import short_config

from explorer.config import load_config
from explorer.mainjob import recording_key, run_main_job

pytestmark = pytest.mark.slow

# numpy RANSAC: deterministic, so the secured run must hand over the very same bundle content.
MISSION_SETTINGS = ["nodes.publish_every_frames=10", "model.ransac_backend=numpy"]


def _bundle_digest(out) -> str:
    from explorer.handover.bundle import content_digest
    from schema import codec
    from schema.messages import HandoverBundle

    bundle = codec.decode_as(
        (out / "explorer_state" / "handover" / "latest_bundle.msgpack").read_bytes(), HandoverBundle
    )
    return content_digest(bundle.scene_graph, bundle.polygons, bundle.tiles)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("mainjob")


@pytest.fixture(scope="module")
def job(root):
    cfg = load_config(None, MISSION_SETTINGS)
    return run_main_job(
        cfg,
        short_config(duration_s=3.0, seed=5),
        cache_dir=root / "cache",
        out=root / "run",
        timeout_s=200,
        n_keyframes=2,
        progress=False,
    )


def test_outputs_exist_and_agree(job):
    out = job.out
    for name in (
        "summary.txt",
        "summary.json",
        "metrics.json",
        "config.yaml",
        "mission.rrd",
        "link_timeline.json",
        "report/report.html",
        "report/top_view.png",
        "report/keyframes.png",
        "report/confidence_histogram.png",
        "report/condensation.png",
        "report/polygon_area.png",
        "report/inlier_ratio_vs_size.png",
        "inspector/plan.json",
        "inspector/bundle.json",
        "inspector/map.pcd",
        "inspector/inspector_stats.json",
        "explorer_state/handover/latest_bundle.msgpack",
    ):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["received_equals_sent"]
    assert summary["segmenter"].startswith("oracle")
    assert set(summary["link"]["nodes"]) == {"perceive", "map", "handover"}  # every node left its final stats
    assert summary["counts"]["scans_integrated"] > 10 and summary["counts"]["polygons"] > 0
    assert len(summary["inspector_poses"]) == summary["counts"]["polygons"]
    assert summary["bytes"]["raw_over_bundle"] > 100
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["overall"]["n_truth"] > 0 and metrics["overall"]["true_positives"] > 0
    text = (out / "summary.txt").read_text()
    for needle in ("segmenter: oracle", "deposits found vs ground truth", "raw/bundle", "link", "stand-off poses"):
        assert needle in text
    # the recording was cached under its digest; a second job would reuse it
    assert (out.parent / "cache" / recording_key(short_config(duration_s=3.0, seed=5)) / "ground_truth.json").exists()


@pytest.mark.skipif(CHROMIUM is None, reason=SKIP_REASON)
def test_html_report_renders_with_every_image(job, tmp_path):
    n, broken = image_check(job.out / "report" / "report.html", tmp_path / "chromium")
    assert n >= 6 and broken == [], (n, broken)
    # the check itself sees a missing picture
    copy = tmp_path / "broken"
    shutil.copytree(job.out / "report", copy)
    (copy / "top_view.png").unlink()
    assert image_check(copy / "report.html", tmp_path / "chromium")[1] == ["top_view.png"]


def test_rerun_recording_reads_back(job):
    from explorer.rerun_log import rrd_entities

    entities = rrd_entities(job.out / "mission.rrd")
    summary = json.loads((job.out / "summary.json").read_text())
    paths = set(entities)
    for required in (
        "/world/map",
        "/world/scene_graph/edges",
        "/world/scene_graph/nodes",
        "/scene_graph",
        "/world/camera",
        "/world/camera/image",
        "/world/inspector",
        "/world/inspector_heading",
        "/world/inspector_tour",
    ):
        assert required in paths, sorted(paths)
    polygons = {p for p in paths if re.fullmatch(r"/world/deposits/\d+_\d+", p)}
    assert len(polygons) == summary["counts"]["polygons"]
    assert all(f"{p}/normal" in paths for p in polygons)
    assert any(p.startswith("/world/camera/confidence/") for p in paths)
    assert any("Points3D:positions" in c for c in entities["/world/map"])
    assert any("LineStrips3D:strips" in c for c in entities[next(iter(polygons))])
    assert any("Arrows3D:vectors" in c for c in entities[next(iter(polygons)) + "/normal"])
    assert any("Transform3D:translation" in c for c in entities["/world/inspector"])
    assert "visit" in entities["/world/inspector"] and "frame" in entities["/world/camera/image"]
    assert any("GraphEdges:edges" in c for c in entities["/scene_graph"])


def test_secure_main_job_hands_over_the_same_bundle(job, root):
    """`explorer demo --secure`: its own CA, certificates and signing key, mutual TLS, access
    control and signed bundles; the Inspector receives and plans the same result."""
    cfg = load_config(None, MISSION_SETTINGS)
    secure = run_main_job(
        cfg,
        short_config(duration_s=3.0, seed=5),
        cache_dir=root / "cache",
        out=root / "secure",
        timeout_s=200,
        n_keyframes=0,
        progress=False,
        secure=True,
    )
    summary, plain = (json.loads((r.out / "summary.json").read_text()) for r in (secure, job))
    assert summary["link"]["endpoint"].startswith("tls/127.0.0.1:") and summary["link"]["security"].startswith(
        "mutual TLS"
    )
    assert plain["link"]["security"].startswith("none")
    assert summary["received_equals_sent"]
    for name in ("ca.crt", "explorer-1.crt", "inspector-1.crt", "bundle-signing.pub"):
        assert (secure.out / "tls" / name).is_file(), name
    listen, serve = (secure.out / "logs" / "commands.txt").read_text().splitlines()
    assert "--tls-cert" in listen and "--explorer-key" in listen
    # Every process started under the secure profile (a piece lost on the way would be refused),
    # serve's nodes too; the plain run is a lab run and says so in every process's log.
    assert "--secure" in listen.split() and "--secure" in serve.split()
    for node in ("handover", "map", "perceive"):
        config = load_config(secure.out / "explorer_state" / "config" / f"{node}.yaml")
        assert config.security.profile == "secure", node
    for log in ("inspector.log", "explorer.log"):
        assert "NOT SECURED" not in (secure.out / "logs" / log).read_text(), log
        assert "WARNING: NOT SECURED (no TLS files" in (job.out / "logs" / log).read_text(), log
    # The Inspector checked every bundle's signature: it was given the key and refused none.
    assert "signatures are NOT checked" not in (secure.out / "logs" / "inspector.log").read_text()
    assert not summary["link"]["inspector"].get("errors")
    assert (
        summary["evaluation"]["overall"]["true_positives"] > 0
        and len(summary["inspector_poses"]) == summary["counts"]["polygons"] > 0
    )
    # The same scene graph, polygons and map tiles as the plain run: security changed the link only.
    assert _bundle_digest(secure.out) == _bundle_digest(job.out)
    assert summary["inspector_poses"] == plain["inspector_poses"]
