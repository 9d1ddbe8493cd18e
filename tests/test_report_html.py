"""The HTML report and the top view on a small hand-made mission (fast): the folder is
self-contained and renders in headless Chromium with every picture loaded; the main job refuses
settings it would not honour."""

from __future__ import annotations

import numpy as np
import pytest
from chromium import CHROMIUM, SKIP_REASON, image_check

from explorer.config import load_config
from explorer.html_report import write_html_report
from explorer.mainjob import MainJobError, recording_key, run_main_job
from explorer.plots import plot_top_view
from explorer.sim.config import SimConfig
from schema.messages import HandoverBundle, StandoffPlan


def _empty_scores() -> dict:
    none = {"mean": None, "median": None, "max": None}
    return {
        "n_pred": 0,
        "n_truth": 0,
        "true_positives": 0,
        "precision": None,
        "recall": None,
        "centroid_error_m": none,
        "normal_error_deg": none,
        "iou": none,
    }


def _summary() -> dict:
    return {
        "segmenter": "oracle: test",
        "recording": "nowhere",
        "received_equals_sent": True,
        "bundle_version": 1,
        "evaluation": {"rule": "test", "gate_m": 1.0, "overall": _empty_scores(), "per_mineral": {}, "matches": []},
        "counts": {},
        "bytes": {
            "raw_semantic_cloud": 1000,
            "bundle_graph_and_polygons": 10,
            "map_tiles_compressed": 50,
            "map_raw_float32": 120,
            "raw_over_bundle": 100.0,
            "raw_over_bundle_and_map": 16.7,
            "map_compression": 2.4,
        },
        "link": {
            "endpoint": "tcp/127.0.0.1:1",
            "nodes": {"map": {"node": "map", "received": 1, "errors": {"x <y>": 1}}},
            "inspector": {"node": "inspector"},
        },
        "inspector_poses": [],
        "areas": [],
        "seconds": {"mission": 1.0},
    }


def _empty_bundle() -> HandoverBundle:
    return HandoverBundle.model_validate(
        {
            "bundle_version": 1,
            "mission_id": "m",
            "created_ns": 0,
            "explorer_id": "e",
            "scene_graph": {"mine": {"mine_id": "m", "bbox_min": [0, 0, 0], "bbox_max": [1, 1, 1]}},
            "codec": {"name": "octree", "version": 1, "max_error_m": 0.01, "tile_size_m": 10.0},
        }
    )


@pytest.mark.skipif(CHROMIUM is None, reason=SKIP_REASON)
def test_report_folder_renders_with_its_pictures(tmp_path):
    xyz = np.random.default_rng(0).uniform([0, -2, 0], [20, 2, 3], (2000, 3))
    plot_top_view(
        xyz,
        _empty_bundle(),
        StandoffPlan(mission_id="m", inspector_id="i", bundle_version=1),
        (),
        tmp_path / "top_view.png",
    )
    page = write_html_report(tmp_path, _summary(), [("top_view.png", "top <view>")], "text & <table>")
    html = page.read_text()
    assert "x &lt;y&gt;: 1" in html and "text &amp; &lt;table&gt;" in html  # escaped, not injected
    n, broken = image_check(page, tmp_path / "chromium")
    assert (n, broken) == (1, [])


def test_recording_key_follows_the_config():
    a, b = SimConfig(seed=0, duration_s=5.0), SimConfig(seed=1, duration_s=5.0)
    assert recording_key(a) == recording_key(SimConfig(seed=0, duration_s=5.0))
    assert recording_key(a) != recording_key(b) and recording_key(a).startswith("procedural-seed0-5s-")


def test_main_job_refuses_tls_it_would_not_use(tmp_path):
    cfg = load_config(None, ["nodes.signing_key=/nonexistent.pem"])
    with pytest.raises(MainJobError, match="pass --secure"):
        run_main_job(cfg, out=tmp_path / "run", cache_dir=tmp_path / "cache", progress=False)
