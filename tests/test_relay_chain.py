"""Store-and-forward over two breadcrumb relays in network namespaces (deploy/netns/chain.py):
Explorer - relay-1 - relay-2 - Inspector, 10 % loss and 4 Mbit/s on every hop, and one hop up
at a time (E-R1, then R1-R2, then R2-I, then back R2-R1 and R1-E), so no end-to-end path ever
exists. The Inspector completes and verifies the Explorer's signed version of the mission and
plans it; its ack reaches the Explorer over the windows back; relay-1, killed with -9 after
its window and restarted, serves relay-2 from its store and fetches nothing again; every hop
carries at most 1.3x the payload towards the Inspector. The figures go to docs/relay.md."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from relay_roles import EXPLORER, MISSION, build_mission_state

from explorer.config import InspectorConfig
from explorer.handover.chunk_store import ChunkStore
from inspector_stub.node import plan_bundle
from schema import codec
from schema.messages import HandoverBundle

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(ROOT / "deploy" / "netns"))
import chain as chainctl  # noqa: E402

ROLES = Path(__file__).with_name("relay_roles.py")
OK, WHY = chainctl.available()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(not OK, reason=f"relay chain tests need network namespaces: {WHY}")]

WINDOW_S = 12.0
# A short lease: a session over a hop that went down is closed in 3 s, so a relay does not
# keep routing queries to a neighbour that is gone (docs/relay.md, limits).
ZENOH_JSON5 = """{
  transport: { shared_memory: { enabled: false }, link: { tx: { lease: 3000, keep_alive: 4 } } },
  connect: { retry: { period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2 } },
}
"""


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def test_two_relays_with_disjoint_windows_loss_and_rate_cap(tmp_path):
    state = tmp_path / "explorer_state"
    bundle: HandoverBundle = build_mission_state(state)
    base = tmp_path / "zenoh.json5"
    base.write_text(ZENOH_JSON5)
    pub = state / "bundle-signing.pub"
    with chainctl.Chain(["explorer", "relay1", "relay2", "inspector"]) as chain:
        chain.set_loss(10)
        chain.set_rate("4mbit")
        chain.all_down()
        logs = {name: (tmp_path / f"{name}.log").open("w") for name in ("r1", "r1b", "r2", "inspector")}

        def relay(host: int, name: str, log: str) -> subprocess.Popen:
            upstream = f"tcp/{chain.upstream_address(host)}:{7446 + host}"
            cmd = [
                sys.executable,
                "-m",
                "explorer",
                "relay",
                "--upstream",
                upstream,
                "--listen",
                f"tcp/0.0.0.0:{7447 + host}",
            ]
            cmd += ["--mission", MISSION, "--store", str(tmp_path / name), "--explorer-key", str(pub), "--id", name]
            cmd += ["--explorer-id", EXPLORER, "--zenoh-config", str(base), "--set", "relay.ack_repeat_s=2"]
            return chain.popen(host, cmd, cwd=ROOT, env=_env(), stdout=logs[log], stderr=subprocess.STDOUT)

        explorer = chain.popen(
            0,
            [
                sys.executable,
                str(ROLES),
                "explorer",
                f"tcp/{chain.listen_address(0)}:7447",
                str(state),
                "150",
                "-",
                str(base),
            ],
            cwd=ROOT,
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert explorer.stdout.readline().strip() == "published v1"
        r1 = relay(1, "relay-1", "r1")
        r2 = relay(2, "relay-2", "r2")
        out = tmp_path / "inspector"
        inspector = chain.popen(
            3,
            [sys.executable, "-m", "inspector_stub", "listen", "--connect", f"tcp/{chain.upstream_address(3)}:7449"]
            + ["--mission", MISSION, "--out", str(out), "--exit-after-version", "1", "--explorer-key", str(pub)]
            + ["--explorer-id", EXPLORER, "--zenoh-config", str(base)],
            cwd=ROOT,
            env=_env(),
            stdout=logs["inspector"],
            stderr=subprocess.STDOUT,
        )
        time.sleep(3.0)  # every process up, every hop down
        windows = chainctl.disjoint_windows(3, WINDOW_S, gap_s=1.0, back=True)
        assert chainctl.end_to_end_time(windows, 3) == 0.0
        t0 = time.monotonic()
        schedule = chain.run_schedule(windows)
        # relay-1 is killed right after its window with the Explorer, and restarted.
        time.sleep(windows[0].end_s + 0.3)
        r1_first = json.loads((tmp_path / "relay-1" / "stats" / "relay.json").read_text())
        r1.kill()
        r1.wait()
        r1 = relay(1, "relay-1", "r1b")
        assert inspector.wait(timeout=windows[2].end_s + 30) == 0, (tmp_path / "inspector.log").read_text()[-3000:]
        completed_s = time.monotonic() - t0
        explorer_out, explorer_err = explorer.communicate(timeout=windows[-1].end_s + 30)
        acked_s = time.monotonic() - t0
        schedule.join(timeout=30)
        crossed = {k: chain.accepted_bytes(k, "inspector") for k in range(3)}
        back = {k: chain.accepted_bytes(k, "explorer") for k in range(3)}
        for p in (r1, r2):
            p.terminate()
            p.wait(timeout=15)
    status = {n: json.loads((tmp_path / n / "stats" / "relay.json").read_text()) for n in ("relay-1", "relay-2")}
    payload = sum(t.n_bytes for t in bundle.tiles)
    (signed_path,) = (tmp_path / "relay-2" / "bundles").glob("v1-*.msgpack")
    signed = signed_path.read_bytes()
    carried = payload + len(signed)
    report = {
        "payload_bytes": payload,
        "signed_bundle_bytes": len(signed),
        "tiles": len(bundle.tiles),
        "window_s": WINDOW_S,
        "windows": [[w.hop, w.start_s, w.end_s] for w in windows],
        "completed_s": round(completed_s, 1),
        "acked_s": round(acked_s, 1),
        "hop_bytes_to_inspector": crossed,
        "hop_ratio": {k: round(v / carried, 3) for k, v in crossed.items()},
        "hop_bytes_to_explorer": back,
        "relay_1_before_kill": {k: r1_first.get(k) for k in ("chunks_fetched", "complete")},
        "relays": {
            n: {k: s[k] for k in ("chunks_fetched", "chunks_served", "acks", "errors")} for n, s in status.items()
        },
    }
    (tmp_path / "report.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report))
    result = json.loads(explorer_out.strip().splitlines()[-1])
    # The Inspector holds the Explorer's signed version, every chunk verified, and planned it.
    got = json.loads((out / "bundle.json").read_text())
    assert got == json.loads(bundle.model_dump_json()), "the Inspector's bundle is not the Explorer's"
    held = ChunkStore(out / "chunks")
    assert all(held.verify(t.content_hash) for t in bundle.tiles)
    plan = json.loads((out / "plan.json").read_text())
    assert plan == json.loads(plan_bundle(bundle, "inspector-1", InspectorConfig()).model_dump_json())
    inspector_stats = json.loads((out / "inspector_stats.json").read_text())
    assert inspector_stats["fetched"] == len(bundle.tiles) and not inspector_stats["errors"], inspector_stats
    # The ack came back over the windows: the Explorer records it and counts the Inspector live.
    assert result["acks"] == {"inspector-1": 1}, (result, explorer_err[-2000:])
    assert result["live"] == ["inspector-1"]
    # relay-1 had everything before it was killed; restarted, it fetched nothing again.
    assert r1_first["complete"] and r1_first["chunks_fetched"] == len(bundle.tiles)
    assert status["relay-1"]["chunks_fetched"] == 0 and status["relay-1"]["complete"]
    assert status["relay-1"]["acks"] == {"inspector-1": 1} == status["relay-2"]["acks"]
    assert status["relay-2"]["chunks_fetched"] == len(bundle.tiles)
    # No hop carried the payload much more than once towards the Inspector.
    assert all(n <= 1.3 * carried for n in crossed.values()), report
    codec.decode(signed)  # the bytes relay-2 kept are a whole message
