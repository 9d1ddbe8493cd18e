"""The handover across a broken link between two network namespaces (deploy/netns/linkctl.py):
20% loss each way, a 2 Mbit/s cap and three 15 s outages during the transfer. Every chunk
arrives verified, nothing twice, and the bytes that crossed stay within 1.3x of the payload.
And a real mission (tests/mission.py) whose link goes down after the Inspector got a first
version: the Explorer keeps mapping and cutting versions, and when the link returns the
Inspector catches up on the latest one. Figures are printed (and appended to FAULT_FIGURES)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mission import INSPECTOR, Mission
from sim_helpers import short_config

from explorer.handover.chunk_store import ChunkStore
from explorer.sim.run import simulate

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(ROOT / "deploy" / "netns"))
import linkctl  # noqa: E402

ROLES = Path(__file__).with_name("handover_roles.py")
OK, WHY = linkctl.available()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(not OK, reason=f"link-fault tests need network namespaces: {WHY}")]


def _role(link, role: str, endpoint: str, workdir: Path, n_tiles: int, timeout_s: float) -> subprocess.Popen:
    cmd = [sys.executable, str(ROLES), role, endpoint, str(workdir), str(n_tiles), str(timeout_s)]
    return link.popen(role, cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_handover_survives_loss_rate_cap_and_outages(tmp_path):
    n_tiles = 40
    with linkctl.TwoHostLink() as link:
        endpoint = f"tcp/{link.explorer.address}:7447"
        link.set_loss(20, 20)
        link.set_rate("2mbit")
        explorer = _role(link, "explorer", endpoint, tmp_path, n_tiles, 400)
        assert explorer.stdout.readline().strip() == "published v1"
        payload = ChunkStore(tmp_path / "explorer_store").stats().bytes
        t0 = time.monotonic()
        inspector = _role(link, "inspector", endpoint, tmp_path, n_tiles, 400)
        outages = link.schedule_outages(start_s=3.0, every_s=22.0, duration_s=15.0, count=3)
        out, err = inspector.communicate(timeout=460)
        elapsed = time.monotonic() - t0
        link.wait_outages(timeout=60)
        crossed = link.accepted_bytes("inspector")
        explorer_out, explorer_err = explorer.communicate(timeout=60)
    assert inspector.returncode == 0, err[-3000:]
    result = json.loads(out.strip().splitlines()[-1])
    report = f"payload {payload} B, crossed {crossed} B ({crossed / payload:.3f}x), {elapsed:.0f} s, outages {len(outages)}, stats {result}"
    print(report)
    _figures("loss_rate_outages", {"payload_bytes": payload, "crossed_bytes": crossed, "ratio": round(crossed / payload, 3), "seconds": round(elapsed, 1),
                                   "outages": len(outages), "fetched": result["fetched"]})
    assert result["completed"] == [1], report
    assert len(outages) == 3 and outages[-1][1] - t0 < elapsed, "all three outages fell during the transfer"
    held = ChunkStore(tmp_path / "inspector_store").list()
    assert held == ChunkStore(tmp_path / "explorer_store").list()
    assert result["fetched"] == n_tiles, "a chunk was fetched twice"
    assert crossed <= 1.3 * payload, report
    assert json.loads(explorer_out.strip().splitlines()[-1])["acks"] == {"inspector-1": 1}


def _figures(name: str, figures: dict) -> None:
    line = json.dumps({"test": name, **figures})
    print(line)
    if os.environ.get("FAULT_FIGURES"):
        with open(os.environ["FAULT_FIGURES"], "a") as f:
            f.write(line + "\n")


def test_explorer_maps_on_while_the_link_is_down_and_the_inspector_catches_up(tmp_path):
    recording = tmp_path / "mine"
    simulate(short_config(duration_s=3.0, seed=5), recording, progress=False)
    with linkctl.TwoHostLink() as link:
        on = {role: ["ip", "netns", "exec", link.side(role).netns] for role in ("explorer", "inspector")}
        wrap = {"handover": on["explorer"], "map": on["explorer"], "perceive": on["explorer"], "inspector": on["inspector"]}
        mission = Mission(recording, tmp_path / "mission", f"tcp/{link.explorer.address}:7447", wrap=wrap, observer=on["explorer"])
        try:
            mission.start_all()
            first = mission.wait_for(lambda: (mission.stats("handover") or {}).get("acked", {}).get(INSPECTOR), 90, "a first acked version")
            link.set_link(False)
            down = time.monotonic()
            mission.event("link down", "link", inspector_holds=first)
            # The Explorer goes on: every scan is mapped and new versions are cut while the Inspector is away.
            mapper, handover = mission.wait_for(mission.explorer_done, 120, "the Explorer's last bundle with the link down")
            time.sleep(max(0.0, 5.0 - (time.monotonic() - down)))  # a real outage: at least 5 s
            link.set_link(True)
            up = time.monotonic()
            mission.event("link up", "link", bundle_version=handover["bundle_version"])
            end = mission.wait_done(timeout=90)
            recovered_s = time.monotonic() - up
            crossed = link.accepted_bytes("inspector")
        finally:
            mission.stop_all()
    bundle = mission.bundle()
    payload = sum(t.n_bytes for t in bundle.tiles)
    held = ChunkStore(mission.out / "chunks")
    fetched_bytes = held.stats().bytes
    figures = {"inspector_had": first, "versions_cut_while_down": handover["bundle_version"] - first, "down_s": round(up - down, 1),
               "link_up_to_ack_s": round(recovered_s, 1), "final_version": bundle.bundle_version, "frames": mapper["frames"],
               "crossed_bytes": crossed, "chunk_bytes_held": fetched_bytes, "final_tiles_bytes": payload, "ratio_to_chunks": round(crossed / fetched_bytes, 3),
               "mission_s": end["seconds"], "events": mission.events}
    _figures("link_down_mapping_continues", figures)
    assert handover["bundle_version"] > first, f"no version was cut while the link was down: {figures}"
    assert mapper["frames"] == 30 and end["map"]["scans_lost"] == 0, figures
    view = mission.inspector_view()
    assert view["bundle_version"] == bundle.bundle_version and view["tiles"] == [(t.tile_key, t.content_hash) for t in bundle.tiles]
    assert set(held.list()) >= {t.content_hash for t in bundle.tiles}
