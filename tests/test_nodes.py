"""The Explorer's processes (handover router, map, perceive: `explorer serve`) and an Inspector
(`inspector listen`), each a separate OS process with its own Zenoh session over loopback, on a
short simulated recording: the Inspector's plan has v = c + eta * n for every polygon of the
Explorer's last bundle; a restarted Inspector fetches nothing it holds; a handover node
restarted alone serves the whole last version from its store to an Inspector that starts after
the Explorer finished."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ports import free_port
from sim_helpers import short_recording

from explorer.config import InspectorConfig, load_config
from explorer.handover.chunk_store import ChunkStore
from schema import codec
from schema.messages import HandoverBundle, StandoffPlan

ROOT = Path(__file__).parents[1]
# Every process starts from the committed two-machine configurations (deploy/zenoh/).
EXPLORER_ZENOH = f"nodes.zenoh_config={ROOT / 'deploy' / 'zenoh' / 'explorer.json5'}"
INSPECTOR_ZENOH = ["--zenoh-config", str(ROOT / "deploy" / "zenoh" / "inspector.json5")]



@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return short_recording(tmp_path_factory.mktemp("sim") / "mine", seed=5)


def _start_listen(endpoint: str, out: Path, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "inspector_stub", "listen", "--connect", endpoint, "--mission", "m-test", "--out", str(out), *INSPECTOR_ZENOH,
           "--set", "inspector.footprint_m=0.4", *extra]
    out.mkdir(parents=True, exist_ok=True)
    # A file, not a pipe: nobody reads a pipe while it runs, and a full one would block its logging.
    return subprocess.Popen(cmd, cwd=ROOT, stdout=(out.parent / f"{out.name}.log").open("a"), stderr=subprocess.STDOUT, text=True)


def _serve(recording: Path, endpoint: str, state: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "explorer", "serve", "--input", str(recording), "--rate", "0", "--endpoint", endpoint,
           "--state", str(state), "--mission", "m-test", "--exit-when-acked", "inspector-1", "--set", "nodes.publish_every_frames=10",
           "--set", EXPLORER_ZENOH, "--timeout", "200"]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


def _stop(proc: subprocess.Popen, out: Path) -> str:
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    return (out.parent / f"{out.name}.log").read_text()


def test_serve_and_inspector_in_separate_processes(recording, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    state, out = tmp_path / "state", tmp_path / "inspector"
    listener = _start_listen(endpoint, out)
    try:
        served = _serve(recording, endpoint, state)
    finally:
        log = _stop(listener, out)
    assert served.returncode == 0, served.stderr[-4000:]
    assert listener.returncode == 0, log[-3000:]
    # the perceive node says what made its confidence maps: here the oracle, not a learned model
    assert "segmenter: oracle (simulator ground truth" in served.stdout + served.stderr
    last = codec.decode_as((state / "handover" / "latest_bundle.msgpack").read_bytes(), HandoverBundle)
    assert last.polygons and last.tiles
    plan = codec.decode_as((out / "plan.msgpack").read_bytes(), StandoffPlan)
    assert plan.bundle_version == last.bundle_version  # serve stopped only once the last one was acked
    polygons = {(p.deposit_id, p.part): p for p in last.polygons}
    assert len(plan.targets) == len(polygons)
    for t in plan.targets:
        p = polygons[(t.deposit_id, t.part)]
        np.testing.assert_allclose(t.position, p.centroid + 1.0 * p.normal, atol=1e-9)
        np.testing.assert_allclose(t.heading, -p.normal, atol=1e-12)
        assert t.viewpoints
    assert [t.order for t in plan.targets] == list(range(len(plan.targets)))
    assert set(ChunkStore(out / "chunks").list()) >= {t.content_hash for t in last.tiles}
    assert json.loads((out / "plan.json").read_text())["bundle_version"] == last.bundle_version
    assert (out / "map.pcd").stat().st_size > 1000
    # Each process wrote the config it ran with next to its outputs, the CLI overrides in it.
    for node in ("handover", "map", "perceive"):
        used = load_config(state / "config" / f"{node}.yaml")
        assert (used.mission_id, used.nodes.publish_every_frames, used.nodes.state_dir) == ("m-test", 10, state), node
    assert load_config(out / "config.yaml").inspector == InspectorConfig(footprint_m=0.4)

    # Restart everything on the same state: the mapper restores its checkpoint and skips the
    # replayed scans, the handover node serves its stored bundle, the Inspector fetches nothing.
    listener = _start_listen(endpoint, out)
    try:
        again = _serve(recording, endpoint, state)
    finally:
        _stop(listener, out)
    assert again.returncode == 0, again.stderr[-4000:]
    stats = json.loads((out / "inspector_stats.json").read_text())
    assert stats["fetched"] == 0, stats
    assert codec.decode_as((state / "handover" / "latest_bundle.msgpack").read_bytes(), HandoverBundle).bundle_version == last.bundle_version

    # The mission is over. Only the handover node is started again on the state (no map node, so
    # no map to re-cut tiles from), then a fresh Inspector with an empty folder: it gets the last
    # version from the router's cache and every chunk from the handover node's on-disk store.
    late = tmp_path / "late-inspector"
    handover = subprocess.Popen([sys.executable, "-m", "explorer", "node", "handover", "--endpoint", endpoint, "--state", str(state), "--mission", "m-test",
                                 "--set", EXPLORER_ZENOH], cwd=ROOT, stdout=(tmp_path / "handover.log").open("w"), stderr=subprocess.STDOUT)
    try:
        listener = _start_listen(endpoint, late, "--exit-after-version", str(last.bundle_version))
        try:
            listener.wait(timeout=120)
        finally:
            log = _stop(listener, late)  # it exits by itself once it planned the last version
    finally:
        handover.send_signal(signal.SIGINT)
        handover.wait(timeout=30)
    assert listener.returncode == 0, log[-3000:]
    stats = json.loads((late / "inspector_stats.json").read_text())
    assert stats["planned_versions"] == [last.bundle_version] and stats["fetched"] == len(last.tiles), stats
    served = json.loads((state / "stats" / "handover.json").read_text())
    assert served["graph_seq"] == 0 and served["bundle_version"] == last.bundle_version, served  # no graph came: all from the store
    late_plan = codec.decode_as((late / "plan.msgpack").read_bytes(), StandoffPlan)
    assert [t.model_dump_json() for t in late_plan.targets] == [t.model_dump_json() for t in plan.targets]
