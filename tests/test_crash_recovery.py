"""Crash recovery during a real mission over Zenoh (tests/mission.py: handover router, map,
perceive and an Inspector, separate processes): one node is SIGKILLed at a seeded random moment
while perceive is replaying, started again on the same state after a seeded random pause, and
the mission must end with the same bundle (content digest: scene graph, polygons, tile hashes)
as an undisturbed run, held and acknowledged by the Inspector.

The map node checkpoints every 5 scans; perceive caches its last `nodes.scan_cache_frames`
scans, so the restarted map node recovers those after its checkpoint and those put while it was
down: nothing is lost. Without the cache (`scan_cache_frames=0`) the loss is explicit: the scans
after the last checkpoint plus those put during the outage, counted by the map node from the gap
in perceive's frame numbers.

Figures (times, kill moments, scans lost) are printed and, with FAULT_FIGURES=path, appended
there as JSON lines (docs/reliability.md)."""

from __future__ import annotations

import random
import re
import signal
import time

import pytest
from mission import INSPECTOR, Mission, digest, report_figures
from ports import free_port
from sim_helpers import short_recording

from explorer.handover.chunk_store import ChunkStore

pytestmark = pytest.mark.slow
SEED = 20261213


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return short_recording(tmp_path_factory.mktemp("sim") / "mine", seed=5)


@pytest.fixture(scope="module")
def undisturbed(recording, tmp_path_factory):
    mission = Mission(recording, tmp_path_factory.mktemp("undisturbed"), f"tcp/127.0.0.1:{free_port()}")
    try:
        mission.start_all()
        end = mission.wait_done()
    finally:
        mission.stop_all()
    bundle = mission.bundle()
    report_figures(
        "undisturbed",
        {
            "seconds": end["seconds"],
            "frames": end["map"]["frames"],
            "bundle_version": bundle.bundle_version,
            "tiles": len(bundle.tiles),
            "polygons": len(bundle.polygons),
        },
    )
    return {
        "digest": digest(bundle),
        "frames": end["map"]["frames"],
        "seconds": end["seconds"],
        "tiles": {t.content_hash for t in bundle.tiles},
    }


def _kill_and_restart(mission: Mission, node: str, rng: random.Random, frames: tuple[int, int] = (6, 16)) -> dict:
    """SIGKILL `node` once the map holds a random number of scans, restart it after a random pause."""
    at_frame, pause_s = rng.randint(*frames), round(rng.uniform(1.0, 2.5), 2)
    if node == "inspector":  # mid-transfer: once it holds some chunks of a first version
        chunks = mission.out / "chunks"
        mission.wait_for(
            lambda: mission.frames() >= at_frame and chunks.exists() and len(ChunkStore(chunks)) > 0,
            60,
            "inspector chunks",
        )
    else:
        mission.wait_for(lambda: mission.frames() >= at_frame, 60, f"{at_frame} scans in the map")
    before = mission.stats("map") or {}
    mission.kill(node)
    killed_at = time.monotonic()
    time.sleep(pause_s)
    mission.start(node)
    return {
        "node": node,
        "at_frame": at_frame,
        "map_frames_at_kill": before.get("frames"),
        "pause_s": pause_s,
        "killed_at": killed_at,
    }


@pytest.mark.parametrize("node", ["map", "handover", "inspector"])
def test_sigkill_and_restart_mid_mission_ends_with_the_undisturbed_bundle(node, recording, undisturbed, tmp_path):
    rng = random.Random(f"{SEED}-{node}")
    mission = Mission(recording, tmp_path, f"tcp/127.0.0.1:{free_port()}")
    try:
        mission.start_all()
        kill = _kill_and_restart(mission, node, rng)
        end = mission.wait_done()
        recovered_s = round(time.monotonic() - kill.pop("killed_at"), 1)
    finally:
        mission.stop_all()
    bundle = mission.bundle()
    figures = {
        **kill,
        "seed": f"{SEED}-{node}",
        "mission_s": end["seconds"],
        "undisturbed_s": undisturbed["seconds"],
        "kill_to_acked_s": recovered_s,
        "frames": end["map"]["frames"],
        "scans_lost": end["map"]["scans_lost"],
        "map_errors": end["map"]["errors"],
        "bundle_version": bundle.bundle_version,
        "inspector_fetched": end["inspector"]["fetched"],
        "events": mission.events,
    }
    report_figures(f"sigkill_{node}", figures)
    assert end["map"]["frames"] == undisturbed["frames"] and end["map"]["scans_lost"] == 0, figures
    assert digest(bundle) == undisturbed["digest"], f"the bundle differs from the undisturbed run's: {figures}"
    view = mission.inspector_view()
    # The version the handover node had cut and the Inspector acknowledged when the mission was
    # done; the file read after the stop may be a later re-cut of the same content (seen once
    # after a map restart under load), which the digest above already pins.
    assert view["bundle_version"] == end["handover"]["bundle_version"] <= bundle.bundle_version, figures
    assert view["tiles"] == [(t.tile_key, t.content_hash) for t in bundle.tiles]
    assert set(ChunkStore(mission.out / "chunks").list()) >= undisturbed["tiles"]


def test_without_the_scan_cache_a_map_kill_loses_its_checkpoint_interval_and_the_outage(
    recording, undisturbed, tmp_path
):
    """The loss bound made explicit: the scans after the last checkpoint and those put while the
    map node was down are gone, the rest is kept, and the map node counts the gap. A slower
    replay, so the restarted node is back before the recording ends and sees the gap."""
    rng = random.Random(f"{SEED}-nocache")
    mission = Mission(
        recording, tmp_path, f"tcp/127.0.0.1:{free_port()}", rate=0.25, overrides=["nodes.scan_cache_frames=0"]
    )
    try:
        mission.start_all()
        kill = _kill_and_restart(
            mission, "map", rng, frames=(6, 10)
        )  # early: the restarted node must see scans after its gap
        end = mission.wait_done()
    finally:
        mission.stop_all()
    kill.pop("killed_at")
    restored = int(re.search(r"map restored from .*: (\d+) scans", mission.log("map")).group(1))
    frames, lost = end["map"]["frames"], end["map"]["scans_lost"]
    figures = {
        **kill,
        "restored_frames": restored,
        "frames": frames,
        "scans_lost": lost,
        "undisturbed_frames": undisturbed["frames"],
    }
    report_figures("sigkill_map_without_cache", figures)
    checkpoint_every = 5
    # What the map held at the kill and lost: less than one checkpoint interval (+1: a scan
    # may land between reading the stats and the kill).
    assert restored % checkpoint_every == 0 and kill["map_frames_at_kill"] - restored <= checkpoint_every, figures
    # Everything else arrived; what did not is counted.
    assert lost > 0 and frames + lost == undisturbed["frames"], figures


def test_serve_restarts_a_killed_node_and_the_mission_ends_with_the_undisturbed_bundle(
    recording, undisturbed, tmp_path
):
    """`explorer serve` supervises its nodes: the map node SIGKILLed under it is started again
    on its state, and serve still exits 0 once the Inspector holds the last bundle."""
    import psutil

    rng = random.Random(f"{SEED}-serve")
    mission = Mission(recording, tmp_path, f"tcp/127.0.0.1:{free_port()}")
    try:
        mission.start("inspector")
        serve = mission.start_process(
            mission.spec.serve(recording, mission.rate, exit_when_acked=INSPECTOR, timeout_s=200)
        )
        at_frame = rng.randint(6, 16)
        mission.wait_for(lambda: mission.frames() >= at_frame, 90, f"{at_frame} scans in the map")
        (child,) = [p for p in psutil.Process(serve.pid).children() if "map" in p.cmdline()[4:6]]
        child.send_signal(signal.SIGKILL)
        mission.event("SIGKILL", "map", at_frame=at_frame)
        assert serve.wait(timeout=200) == 0, mission.log("serve")[-4000:]
    finally:
        mission.stop_all()
    assert "map exited with -9: starting it again" in mission.log("serve")
    bundle = mission.bundle()
    report_figures(
        "serve_restarts_map", {"at_frame": at_frame, "bundle_version": bundle.bundle_version, "events": mission.events}
    )
    assert digest(bundle) == undisturbed["digest"]
    assert mission.inspector_view()["tiles"] == [(t.tile_key, t.content_hash) for t in bundle.tiles]
