"""The handover protocol between two OS processes over loopback TCP: a late Inspector gets the
cached bundle, fetches every chunk by hash, verifies it, and acknowledges; restarted, it
fetches nothing it already holds."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from ports import free_port

from explorer.handover.chunk_store import ChunkStore

ROLES = Path(__file__).with_name("handover_roles.py")
ROOT = Path(__file__).parents[1]



def _start(role: str, endpoint: str, workdir: Path, n_tiles: int = 6, versions: int = 1) -> subprocess.Popen:
    cmd = [sys.executable, str(ROLES), role, endpoint, str(workdir), str(n_tiles), "90", str(versions)]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _last_json(proc: subprocess.Popen, timeout: float) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_late_inspector_fetches_verifies_acks_and_resumes(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    explorer = _start("explorer", endpoint, tmp_path)
    try:
        assert explorer.stdout.readline().strip() == "published v1"
        time.sleep(1.0)  # the Inspector joins after the bundle was put: it needs the cache
        inspector = _last_json(_start("inspector", endpoint, tmp_path), 90)
        assert inspector["completed"] == [1] and inspector["fetched"] == 6 and inspector["errors"] == {}
        served = _last_json(explorer, 90)
        assert served["acks"] == {"inspector-1": 1}
        explorer_files = ChunkStore(tmp_path / "explorer_store").list()
        assert ChunkStore(tmp_path / "inspector_store").list() == explorer_files
    finally:
        explorer.kill()
    # A restarted Inspector against a restarted Explorer: everything is held, nothing crosses.
    explorer = _start("explorer", endpoint, tmp_path)
    try:
        explorer.stdout.readline()
        again = _last_json(_start("inspector", endpoint, tmp_path), 90)
        assert again["completed"] == [1] and again["fetched"] == 0
    finally:
        explorer.kill()


def test_second_version_sends_only_the_changed_tiles(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    explorer = _start("explorer", endpoint, tmp_path, n_tiles=8, versions=2)
    try:
        assert explorer.stdout.readline().strip() == "published v1"
        inspector = _last_json(_start("inspector", endpoint, tmp_path, versions=2), 120)
        served = _last_json(explorer, 120)
    finally:
        explorer.kill()
    assert inspector["completed"] == [1, 2] and served["acks"] == {"inspector-1": 2}
    # v1: 8 chunks; v2 changed one tile and added one: exactly 2 more crossed.
    assert inspector["fetched_at"] == {"1": 8, "2": 10}


def test_inspector_killed_mid_transfer_fetches_only_what_it_lacks(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    n_tiles = 150
    explorer = _start("explorer", endpoint, tmp_path, n_tiles=n_tiles)
    try:
        assert explorer.stdout.readline().strip() == "published v1"
        store = ChunkStore(tmp_path / "inspector_store")
        first = _start("inspector", endpoint, tmp_path)
        deadline = time.time() + 60
        while len(store) < 5 and time.time() < deadline:
            time.sleep(0.005)
        first.send_signal(signal.SIGKILL)
        first.wait()
        held = len(ChunkStore(tmp_path / "inspector_store"))  # reopening also clears a torn write
        assert 0 < held < n_tiles, f"held {held}: the kill did not land mid-transfer"
        again = _last_json(_start("inspector", endpoint, tmp_path), 120)
        assert again["completed"] == [1]
        assert again["fetched"] == n_tiles - held
        assert sorted(ChunkStore(tmp_path / "inspector_store").list()) == sorted(ChunkStore(tmp_path / "explorer_store").list())
    finally:
        explorer.kill()
