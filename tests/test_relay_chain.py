"""Store-and-forward over two breadcrumb relays in network namespaces (deploy/netns/chain.py):
Explorer - relay-1 - relay-2 - Inspector, 10 % loss and 4 Mbit/s on every hop, and one hop up
at a time (E-R1, then R1-R2, then R2-I, then back R2-R1 and R1-E), so no end-to-end path ever
exists. The Inspector completes and verifies the Explorer's signed version of the mission and
plans it; its ack reaches the Explorer over the windows back; relay-1, killed with -9 after
its window and restarted, serves relay-2 from its store and fetches nothing again; every hop
carries at most 1.3x the payload towards the Inspector. The figures go to docs/relay.md."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from relay_roles import run_chain

from explorer.config import InspectorConfig
from explorer.handover.chunk_store import ChunkStore
from inspector_stub.node import plan_bundle

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(ROOT / "deploy" / "netns"))
import chain as chainctl  # noqa: E402

ROLES = Path(__file__).with_name("relay_roles.py")
OK, WHY = chainctl.available()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(not OK, reason=f"relay chain tests need network namespaces: {WHY}")]

WINDOW_S = 12.0


def test_two_relays_with_disjoint_windows_loss_and_rate_cap(tmp_path):
    windows = chainctl.disjoint_windows(3, WINDOW_S, gap_s=1.0, back=True)
    assert chainctl.end_to_end_time(windows, 3) == 0.0  # one hop up at a time
    run = run_chain(tmp_path, windows, relays=2, loss_pct=10, rate="4mbit", kill_relay_after_window=0)
    report, bundle, out = run["report"], run["bundle"], run["out"]
    (tmp_path / "report.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report))
    assert run["inspector_rc"] == 0, (tmp_path / "inspector.log").read_text()[-3000:]
    # The Inspector holds the Explorer's signed version, every chunk verified, and planned it.
    got = json.loads((out / "bundle.json").read_text())
    assert got == json.loads(bundle.model_dump_json()), "the Inspector's bundle is not the Explorer's"
    held = ChunkStore(out / "chunks")
    assert all(held.verify(t.content_hash) for t in bundle.tiles)
    plan = json.loads((out / "plan.json").read_text())
    assert plan == json.loads(plan_bundle(bundle, "inspector-1", InspectorConfig()).model_dump_json())
    inspector_stats = json.loads((out / "inspector_stats.json").read_text())
    assert inspector_stats["fetched"] == len(bundle.tiles) and not inspector_stats["errors"], inspector_stats
    # It completed in the R2-I window, and the ack came back over the windows after it.
    assert windows[2].start_s < report["completed_s"] < windows[2].end_s, report
    assert run["explorer"].get("acks") == {"inspector-1": 1}, run["explorer"]
    assert run["explorer"]["live"] == ["inspector-1"]
    # relay-1 had everything before it was killed; restarted, it fetched nothing again.
    first, status = run["relay_1_before_kill"], run["relays"]
    assert first["complete"] and first["chunks_fetched"] == len(bundle.tiles)
    assert status["relay-1"]["chunks_fetched"] == 0 and status["relay-1"]["complete"]
    assert status["relay-1"]["acks"] == {"inspector-1": 1} == status["relay-2"]["acks"]
    assert status["relay-2"]["chunks_fetched"] == len(bundle.tiles)
    # No hop carried the payload much more than once towards the Inspector.
    assert all(r <= 1.3 for r in report["hop_ratio"].values()), report
