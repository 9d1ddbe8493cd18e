"""CLIPSeg inside the pipeline, not only in the `test_see_*` files: the Explorer's processes
(`explorer serve`) with `--segmenter clipseg` on a tiny exported bundle (random weights, the
real onnxruntime three-graph path) over a short recording, replayed at real rate under the live
policy, and an Inspector: a bundle comes out, names CLIPSeg, and every scan reached the map
whether or not its image was segmented. Accuracy is not asserted (random weights)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from ports import free_port
from sim_helpers import short_recording

from explorer.mission import Mission as MissionSpec
from schema import codec
from schema.messages import HandoverBundle

pytestmark = pytest.mark.slow

ROOT = Path(__file__).parents[1]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return short_recording(tmp_path_factory.mktemp("sim") / "mine", seed=11, duration_s=3.0)


def test_serve_with_clipseg_at_real_rate_hands_over_a_bundle(recording, tiny_clipseg_bundle, tmp_path, supervisor):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    state, out = tmp_path / "state", tmp_path / "inspector"
    out.mkdir()
    mission = MissionSpec(
        "m-clip",
        endpoint,
        state,
        overrides=(
            "see.segmenter=clipseg",
            f"see.model_dir={json.dumps(str(tiny_clipseg_bundle))}",
            "nodes.publish_every_frames=10",
        ),
        logs=tmp_path,
        cwd=ROOT,
    )
    mission.inspector(out, overrides=["inspector.footprint_m=0.4"]).start(supervisor)
    serve = mission.serve(recording, 1, exit_when_acked="inspector-1", timeout_s=240)
    try:
        served = subprocess.run(serve.cmd, cwd=ROOT, capture_output=True, text=True, timeout=330)
    finally:
        supervisor.stop("inspector")
    assert served.returncode == 0, served.stderr[-4000:]
    bundle = codec.decode_as((state / "handover" / "latest_bundle.msgpack").read_bytes(), HandoverBundle)
    assert bundle.scene_graph.segmenter.startswith("clipseg-onnx") and "RANDOM" in bundle.scene_graph.segmenter, (
        bundle.scene_graph.segmenter
    )
    assert bundle.tiles, "the map reached the bundle"
    perceive = json.loads((state / "stats" / "perceive.json").read_text())
    mapper = json.loads((state / "stats" / "map.json").read_text())
    assert perceive["policy"] == "live" and perceive["segmented"] >= 1, perceive
    sent = perceive["segmented"] + perceive["geometry_only"]
    assert mapper["frames"] == sent, (mapper, perceive)  # every scan reached the map, segmented or not
    assert (out / "plan.json").is_file()
