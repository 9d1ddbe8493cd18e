"""The handover across a broken link between two network namespaces (deploy/netns/linkctl.py):
20% loss each way, a 2 Mbit/s cap and three 15 s outages during the transfer. Every chunk
arrives verified, nothing twice, and the bytes that crossed stay within 1.3x of the payload."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from explorer.handover.chunk_store import ChunkStore

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(ROOT / "deploy" / "netns"))
import linkctl  # noqa: E402

ROLES = Path(__file__).with_name("handover_roles.py")
OK, WHY = linkctl.available()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(not OK, reason=f"link-fault tests need network namespaces: {WHY}")]


def _role(
    link, role: str, endpoint: str, workdir: Path, n_tiles: int, timeout_s: float, certs: Path | None = None
) -> subprocess.Popen:
    cmd = [sys.executable, str(ROLES), role, endpoint, str(workdir), str(n_tiles), str(timeout_s)] + (
        ["1", str(certs)] if certs else []
    )
    return link.popen(role, cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("secured", [False, True], ids=["tcp", "mtls-acl-signed"])
def test_handover_survives_loss_rate_cap_and_outages(tmp_path, secured):
    """Secured: the same over mutual TLS, with the router's access control and signed bundles
    (docs/security.md): a new TLS handshake after each outage, and still within the byte bound."""
    n_tiles = 40
    with linkctl.TwoHostLink() as link:
        certs = None
        if secured:
            certs = tmp_path / "certs"
            subprocess.run(
                [str(ROOT / "deploy" / "tls" / "make-certs"), str(certs), "--san", f"IP:{link.explorer.address}"],
                check=True,
                capture_output=True,
                timeout=60,
            )
        endpoint = f"{'tls' if secured else 'tcp'}/{link.explorer.address}:7447"
        link.set_loss(20, 20)
        link.set_rate("2mbit")
        explorer = _role(link, "explorer", endpoint, tmp_path, n_tiles, 400, certs)
        assert explorer.stdout.readline().strip() == "published v1"
        payload = ChunkStore(tmp_path / "explorer_store").stats().bytes
        t0 = time.monotonic()
        inspector = _role(link, "inspector", endpoint, tmp_path, n_tiles, 400, certs)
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
    assert result["completed"] == [1], report
    assert not {"unsigned_bundle", "bad_signature", "unknown_signing_key"} & result["errors"].keys(), report
    assert len(outages) == 3 and outages[-1][1] - t0 < elapsed, "all three outages fell during the transfer"
    held = ChunkStore(tmp_path / "inspector_store").list()
    assert held == ChunkStore(tmp_path / "explorer_store").list()
    assert result["fetched"] == n_tiles, "a chunk was fetched twice"
    assert crossed <= 1.3 * payload, report
    assert json.loads(explorer_out.strip().splitlines()[-1])["acks"] == {"inspector-1": 1}
