"""A real mission (tests/mission.py) across the two-namespace link (deploy/netns/linkctl.py)
whose link goes down after the Inspector got a first version: the Explorer keeps mapping and
cutting versions, and when the link returns the Inspector catches up on the latest one, fetching
only what it lacks, and ends with the bundle an undisturbed run of the same recording ends with.
Figures are printed (and appended to FAULT_FIGURES; docs/reliability.md)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest
from mission import INSPECTOR, Mission, digest, report_figures
from ports import free_port
from sim_helpers import short_recording, topic_messages

from explorer.handover.chunk_store import ChunkStore

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(ROOT / "deploy" / "netns"))
import linkctl  # noqa: E402

OK, WHY = linkctl.available()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(not OK, reason=f"link-fault tests need network namespaces: {WHY}")]


def test_explorer_maps_on_while_the_link_is_down_and_the_inspector_catches_up(tmp_path):
    recording = short_recording(tmp_path / "mine", seed=5)
    with linkctl.TwoHostLink() as link:
        on = {role: ["ip", "netns", "exec", link.side(role).netns] for role in ("explorer", "inspector")}
        wrap = {
            "handover": on["explorer"],
            "map": on["explorer"],
            "perceive": on["explorer"],
            "inspector": on["inspector"],
        }
        mission = Mission(
            recording, tmp_path / "mission", f"tcp/{link.explorer.address}:7447", wrap=wrap, observer=on["explorer"]
        )
        try:
            mission.start_all()
            first = mission.wait_for(
                lambda: (mission.stats("handover") or {}).get("acked", {}).get(INSPECTOR), 90, "a first acked version"
            )
            link.set_link(False)
            down = time.monotonic()
            mission.event("link down", "link", inspector_holds=first)
            # The Explorer goes on: every scan is mapped and new versions are cut while the Inspector is away.
            mapper, handover = mission.wait_for(
                mission.explorer_done, 120, "the Explorer's last bundle with the link down"
            )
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
    # The same recording with nothing disturbed, over loopback: the same content at the end.
    calm = Mission(recording, tmp_path / "undisturbed", f"tcp/127.0.0.1:{free_port()}")
    try:
        calm.start_all()
        calm.wait_done(timeout=90)
    finally:
        calm.stop_all()
    payload = sum(t.n_bytes for t in bundle.tiles)
    held = ChunkStore(mission.out / "chunks")
    fetched_bytes = held.stats().bytes
    figures = {
        "inspector_had": first,
        "versions_cut_while_down": handover["bundle_version"] - first,
        "down_s": round(up - down, 1),
        "link_up_to_ack_s": round(recovered_s, 1),
        "final_version": bundle.bundle_version,
        "frames": mapper["frames"],
        "crossed_bytes": crossed,
        "chunk_bytes_held": fetched_bytes,
        "final_tiles_bytes": payload,
        "ratio_to_chunks": round(crossed / fetched_bytes, 3),
        "mission_s": end["seconds"],
        "events": mission.events,
    }
    report_figures("link_down_mapping_continues", figures)
    assert handover["bundle_version"] > first, f"no version was cut while the link was down: {figures}"
    # every scan of the recording: the 30 paired ones and the last, which no image pairs with
    assert mapper["frames"] == len(topic_messages(recording / "bag", "/lidar/points")) == 31, figures
    assert end["map"]["scans_lost"] == 0, figures
    view = mission.inspector_view()
    assert view["bundle_version"] == bundle.bundle_version and view["tiles"] == [
        (t.tile_key, t.content_hash) for t in bundle.tiles
    ]
    assert set(held.list()) >= {t.content_hash for t in bundle.tiles}
    assert digest(bundle) == digest(calm.bundle()), "the outage changed what was handed over"
