"""The handover across a broken link between two network namespaces (deploy/netns/linkctl.py):
20% loss each way, a 2 Mbit/s cap and three 15 s outages during the transfer. Every chunk
arrives verified, nothing twice, and the bytes that crossed stay within 1.3x of the payload.

The outages follow the transfer's progress, not the clock: each starts once the Inspector holds
another quarter of the chunks, so all three fall during the transfer however fast it runs."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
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


def outages_by_progress(
    link, store: Path, n_tiles: int, count: int, duration_s: float, stop: threading.Event, timeout_s: float
) -> tuple[threading.Thread, list[tuple[float, float, int]]]:
    """In the background: outage k (1..count) of `duration_s` once the Inspector's store holds
    k / (count + 1) of the `n_tiles` chunks. Fills the returned list with (down, up, chunks held
    when it went down), monotonic times; gives up at `stop` or after `timeout_s`."""
    log: list[tuple[float, float, int]] = []

    def worker() -> None:
        deadline = time.monotonic() + timeout_s
        for k in range(1, count + 1):
            want = k * n_tiles // (count + 1)
            while (held := len(ChunkStore(store))) < want:
                if stop.wait(0.2) or time.monotonic() > deadline:
                    return
            down = time.monotonic()
            link.set_link(False)
            stop.wait(duration_s)
            link.set_link(True)
            log.append((down, time.monotonic(), held))

    thread = threading.Thread(target=worker, daemon=True)
    thread.start()
    return thread, log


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
        stop = threading.Event()
        outage_thread, outages = outages_by_progress(link, tmp_path / "inspector_store", n_tiles, 3, 15.0, stop, 400)
        try:
            out, err = inspector.communicate(timeout=460)
        finally:
            stop.set()
            outage_thread.join(timeout=60)
        elapsed = time.monotonic() - t0
        crossed = link.accepted_bytes("inspector")
        explorer_out, explorer_err = explorer.communicate(timeout=60)
    assert inspector.returncode == 0, err[-3000:]
    result = json.loads(out.strip().splitlines()[-1])
    report = f"payload {payload} B, crossed {crossed} B ({crossed / payload:.3f}x), {elapsed:.0f} s, outages {len(outages)}, stats {result}"
    print(report)
    assert result["completed"] == [1], report
    assert not {"unsigned_bundle", "bad_signature", "unknown_signing_key"} & result["errors"].keys(), report
    assert len(outages) == 3, f"three outages during the transfer, not {outages}; {report}"
    assert all(0 < held < n_tiles for _, _, held in outages), outages  # each cut a transfer under way
    held = ChunkStore(tmp_path / "inspector_store").list()
    assert held == ChunkStore(tmp_path / "explorer_store").list()
    assert result["fetched"] == n_tiles, "a chunk was fetched twice"
    assert crossed <= 1.3 * payload, report
    assert json.loads(explorer_out.strip().splitlines()[-1])["acks"] == {"inspector-1": 1}
