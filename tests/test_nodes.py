"""The Explorer's processes (handover router, map, perceive: `explorer serve`) and an Inspector
(`inspector listen`), each a separate OS process with its own Zenoh session over loopback, on a
short simulated recording: the Inspector's plan has v = c + eta * n for every polygon of the
Explorer's last bundle; each version after the first fetches only the chunks no earlier version
brought, and the Explorer's router sees the Inspector's liveliness token while it runs; a
restarted Inspector fetches nothing it holds; a handover node restarted alone serves the whole
last version from its store to an Inspector that starts after the Explorer finished."""

from __future__ import annotations

import json
import subprocess
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from ports import free_port
from sim_helpers import short_recording

from explorer import mission as mission_spec
from explorer.channels import Keys
from explorer.config import InspectorConfig, load_config
from explorer.handover.chunk_store import ChunkStore
from explorer.mission import Mission as MissionSpec
from explorer.supervisor import Supervisor
from explorer.transport import connect_retry, open_session
from inspector_stub.node import load_versions
from inspector_stub.receiver import VersionRecord
from schema import codec
from schema.messages import HandoverBundle, StandoffPlan

# Separate processes over Zenoh for a whole mission: minutes on 2 cores.
pytestmark = pytest.mark.slow

ROOT = Path(__file__).parents[1]
# Every process starts from the committed two-machine configurations (deploy/zenoh/).
EXPLORER_ZENOH, INSPECTOR_ZENOH = mission_spec.EXPLORER_ZENOH, mission_spec.INSPECTOR_ZENOH
INSPECTOR_ALIVE = Keys("m-test").alive("inspector-1", "inspector")
# 2 m tiles, not the default 10 m: the 60 m LiDAR sees the whole mapped area (~25 x 24 m) from
# every pose of this 3 s drive, so each 10 scans add voxels to every 10 m (and 5 m) tile and no
# tile would be re-used; at 2 m a few sparse tiles (floor stragglers just below z = 0, ceiling
# edges) stay unchanged between versions, which makes the "only changed tiles" check bite.
TILES = "handover.tile_size_m=2.0"


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return short_recording(tmp_path_factory.mktemp("sim") / "mine", seed=5)


def _mission(endpoint: str, state: Path, logs: Path) -> MissionSpec:
    """The mission's processes; each log at `logs/<name>.log`."""
    return MissionSpec(
        "m-test", endpoint, state, overrides=(TILES,), explorer_zenoh=EXPLORER_ZENOH, logs=logs, cwd=ROOT
    )


def _start_listen(supervisor: Supervisor, mission: MissionSpec, out: Path, *extra: str) -> subprocess.Popen:
    """`inspector listen` into `out`, named (and logged, appended) as `out`'s folder name."""
    out.mkdir(parents=True, exist_ok=True)
    listen = mission.inspector(
        out, None, *extra, zenoh_config=INSPECTOR_ZENOH, overrides=["inspector.footprint_m=0.4"], name=out.name
    )
    return listen.start(supervisor)


def _serve(mission: MissionSpec, recording: Path, rate: float = 0.0) -> subprocess.CompletedProcess:
    """`rate`: replay speed (0: as fast as possible). Niced: on this one machine the Explorer's
    perception would otherwise starve the Inspector (a robot with its own CPU in the field)."""
    # every frame segmented at any rate: the restart below replays at rate 0, and scans it
    # integrates again (after the last checkpoint) must be the same as the first run's
    serve = replace(
        mission, overrides=("nodes.publish_every_frames=10", "perceive.policy=every_frame", *mission.overrides)
    ).serve(recording, rate, exit_when_acked="inspector-1", timeout_s=200)
    return subprocess.run(serve.wrapped("nice", "-n", "10").cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


class LivelinessWatch:
    """From a client session of the Explorer's router (as the Explorer's nodes look for each
    other, explorer/nodes/common.py::wait_for_node): polls a liveliness key until a token shows
    or `stop()`; `seen` holds the key expressions of the tokens that answered."""

    def __init__(self, endpoint: str, key: str):
        self.endpoint, self.key = endpoint, key
        self.seen: list[str] = []
        self.alive = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        with open_session(
            mode="client",
            connect=[self.endpoint],
            extra_json5=connect_retry(),
        ) as session:
            while not self._stop.is_set() and not self.alive.is_set():
                try:
                    replies = list(session.liveliness().get(self.key, timeout=1.0))
                except Exception:  # the router is not up (yet, or any more)
                    replies = []
                self.seen = [str(r.ok.key_expr) for r in replies if r.ok is not None]
                if self.seen:
                    self.alive.set()
                self._stop.wait(0.2)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30)


def _presence_after_exit(endpoint: str, timeout_s: float = 30.0) -> list[str]:
    """The Inspector's liveliness tokens the router still shows, polled until there are none,
    once the handover node's own token proves the session routes liveliness queries."""
    handover_alive = Keys("m-test").alive("explorer-1", "handover")
    with open_session(mode="client", connect=[endpoint], extra_json5=connect_retry()) as session:
        deadline = time.monotonic() + timeout_s
        while True:
            router = [r for r in session.liveliness().get(handover_alive, timeout=1.0) if r.ok is not None]
            inspector = [
                str(r.ok.key_expr) for r in session.liveliness().get(INSPECTOR_ALIVE, timeout=1.0) if r.ok is not None
            ]
            if (router and not inspector) or time.monotonic() > deadline:
                assert router, "no liveliness token of the handover node seen"
                return inspector
            time.sleep(0.2)


def _check_versions(records: list[VersionRecord]) -> None:
    """Every record fetched exactly the chunks of its version that the store lacked: those that
    no earlier completed version referenced (nor a superseded one brought, `unused`). The store
    starts empty."""
    before: set[str] = set()
    for r in records:
        new = set(r.hashes) - before
        assert r.fetched == len(new), (r.bundle_version, r.fetched, len(new))  # nothing unchanged crossed again
        assert set(r.held) == set(r.hashes) & before, r.bundle_version
        before |= set(r.hashes) | set(r.unused)


def _stop(supervisor: Supervisor, out: Path) -> str:
    supervisor.stop(out.name)
    return (out.parent / f"{out.name}.log").read_text()


def test_serve_and_inspector_in_separate_processes(recording, tmp_path, supervisor):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    state, out = tmp_path / "state", tmp_path / "inspector"
    mission = _mission(endpoint, state, tmp_path)
    listener = _start_listen(supervisor, mission, out)
    watch = LivelinessWatch(endpoint, INSPECTOR_ALIVE)
    try:
        # At a tenth of real time (30 s) a version comes every ~10 s: the Inspector completes each
        # before the next (as fast as possible, v1 was superseded after 134-137 of its 160 chunks
        # in some runs, leaving no two versions to compare).
        served = _serve(mission, recording, rate=0.1)
    finally:
        watch.stop()
        log = _stop(supervisor, out)
    assert served.returncode == 0, served.stderr[-4000:]
    assert listener.returncode == 0, log[-3000:]
    # the perceive node says what made its confidence maps: here the oracle, not a learned model
    assert "segmenter: oracle (simulator ground truth" in served.stdout + served.stderr
    assert watch.seen == [INSPECTOR_ALIVE]  # the Explorer's router saw the Inspector's presence
    last = codec.decode_as((state / "handover" / "latest_bundle.msgpack").read_bytes(), HandoverBundle)
    assert last.polygons and last.tiles
    plan = codec.decode_as((out / "plan.msgpack").read_bytes(), StandoffPlan)
    assert plan.bundle_version == last.bundle_version  # serve stopped only once the last one was acked
    # ... and so do the bundle and the plan (schema 1.2), so no planner takes it for CLIPSeg's
    assert last.scene_graph.segmenter == plan.segmenter and plan.segmenter.startswith("oracle (simulator ground truth")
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
    # Per version: tiles named, chunks fetched, hashes already held (OUT/versions.json).
    records = load_versions(out)
    print(
        json.dumps(
            {
                "versions": [
                    {
                        "v": r.bundle_version,
                        "tiles": r.tiles,
                        "fetched": r.fetched,
                        "held": len(r.held),
                        "unused": len(r.unused),
                    }
                    for r in records
                ]
            }
        )
    )
    assert [r.bundle_version for r in records] == json.loads((out / "inspector_stats.json").read_text())[
        "planned_versions"
    ]
    assert records[-1].bundle_version == last.bundle_version and records[-1].hashes == sorted(
        {t.content_hash for t in last.tiles}
    )
    _check_versions(records)
    assert sum(r.fetched + len(r.unused) for r in records) == len(
        ChunkStore(out / "chunks").list()
    )  # each chunk crossed once
    assert len(records) >= 2 and any(r.held for r in records[1:]), records  # a later version re-used tiles
    # Each process wrote the config it ran with next to its outputs, the CLI overrides in it.
    for node in ("handover", "map", "perceive"):
        used = load_config(state / "config" / f"{node}.yaml")
        assert (used.mission_id, used.nodes.publish_every_frames, used.nodes.state_dir) == ("m-test", 10, state), node
    assert load_config(out / "config.yaml").inspector == InspectorConfig(footprint_m=0.4)

    # Restart everything on the same state: the mapper restores its checkpoint and skips the
    # replayed scans, the handover node serves its stored bundle, the Inspector fetches nothing.
    _start_listen(supervisor, mission, out)
    try:
        again = _serve(mission, recording)
    finally:
        _stop(supervisor, out)
    assert again.returncode == 0, again.stderr[-4000:]
    stats = json.loads((out / "inspector_stats.json").read_text())
    assert stats["fetched"] == 0, stats
    assert all(r.fetched == 0 and r.held == r.hashes for r in load_versions(out))
    assert (
        codec.decode_as((state / "handover" / "latest_bundle.msgpack").read_bytes(), HandoverBundle).bundle_version
        == last.bundle_version
    )

    # The mission is over. Only the handover node is started again on the state (no map node, so
    # no map to re-cut tiles from), then a fresh Inspector with an empty folder: it gets the last
    # version from the router's cache and every chunk from the handover node's on-disk store.
    late = tmp_path / "late-inspector"
    mission.node("handover").start(supervisor)
    try:
        listener = _start_listen(supervisor, mission, late, "--exit-after-version", str(last.bundle_version))
        try:
            listener.wait(timeout=120)
        finally:
            log = _stop(supervisor, late)  # it exits by itself once it planned the last version
        assert _presence_after_exit(endpoint) == [], "the Inspector's token outlived it"
    finally:
        supervisor.stop("handover")
    assert listener.returncode == 0, log[-3000:]
    stats = json.loads((late / "inspector_stats.json").read_text())
    assert stats["planned_versions"] == [last.bundle_version] and stats["fetched"] == len(last.tiles), stats
    [only] = load_versions(late)
    assert (only.fetched, only.held) == (len(last.tiles), [])
    served = json.loads((state / "stats" / "handover.json").read_text())
    assert served["graph_seq"] == 0 and served["bundle_version"] == last.bundle_version, (
        served
    )  # no graph came: all from the store
    late_plan = codec.decode_as((late / "plan.msgpack").read_bytes(), StandoffPlan)
    assert [t.model_dump_json() for t in late_plan.targets] == [t.model_dump_json() for t in plan.targets]
