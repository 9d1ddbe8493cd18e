"""The handover protocol between two OS processes over loopback TCP: a late Inspector gets the
cached bundle, fetches every chunk by hash (highest-priority areas first), verifies it, and
acknowledges; restarted, it fetches nothing it already holds."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from ports import free_port

from explorer.handover.chunk_store import ChunkStore
from inspector_stub.receiver import fetch_order
from schema.generate import golden_messages
from schema.messages import MapTileRef

ROLES = Path(__file__).with_name("handover_roles.py")
ROOT = Path(__file__).parents[1]


def _start(role: str, endpoint: str, workdir: Path, n_tiles: int = 6, versions: int = 1) -> subprocess.Popen:
    cmd = [sys.executable, str(ROLES), role, endpoint, str(workdir), str(n_tiles), "90", str(versions)]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _last_json(proc: subprocess.Popen, timeout: float) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


# The golden bundle's areas (tests/handover_roles.py tiles it along x, 10 m tiles "i_0_0"):
# area rank 0 spans x 0..4.5 m (tile 0), rank 1 spans x 40..41.5 m (tile 4). The other tiles
# overlap no area and follow by distance to the nearest area centroid: tile 3 (0.75 m from
# area 1), tile 1 (7.75 m from area 0), tile 5 (9.25 m), tile 2 (10.75 m). Not the key order.
GOLDEN_FETCH_ORDER = ["0_0_0", "4_0_0", "3_0_0", "1_0_0", "5_0_0", "2_0_0"]


def _tiles(n: int) -> list[MapTileRef]:
    return [
        MapTileRef(tile_key=f"{i}_0_0", content_hash=f"{i:064x}", codec="test", n_points=1, n_bytes=1, max_error_m=0.01)
        for i in range(n)
    ]


def test_fetch_order_puts_the_highest_priority_area_first():
    bundle = golden_messages()["handover_bundle"]
    assert [t.tile_key for t in fetch_order(bundle.model_copy(update={"tiles": _tiles(6)[::-1]}))] == GOLDEN_FETCH_ORDER
    # Swap the priorities: the far area (x ~ 40 m) is now rank 0, and its tile comes first, then
    # the near area's. Tile 3 ([30, 40) m) only touches the far area's face at x = 40 m: not its tile.
    graph = bundle.scene_graph
    swapped = [a.model_copy(update={"priority_rank": 1 - a.priority_rank}) for a in graph.areas]
    flipped = bundle.model_copy(update={"tiles": _tiles(6), "scene_graph": graph.model_copy(update={"areas": swapped})})
    assert [t.tile_key for t in fetch_order(flipped)][:2] == ["4_0_0", "0_0_0"]
    # A rank-0 area straddling x = 10 m overlaps tiles 0 and 1: both precede rank 1's tile 4.
    wide = [
        a.model_copy(update={"centroid": np.array([10.0, 2.0, 0.875]), "extent": np.array([4.0, 0.1, 0.75])})
        if a.priority_rank == 0
        else a
        for a in graph.areas
    ]
    spanning = bundle.model_copy(update={"tiles": _tiles(6), "scene_graph": graph.model_copy(update={"areas": wide})})
    assert [t.tile_key for t in fetch_order(spanning)][:3] == ["0_0_0", "1_0_0", "4_0_0"]


def test_late_inspector_fetches_verifies_acks_and_resumes(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    explorer = _start("explorer", endpoint, tmp_path)
    try:
        # The Explorer prints this once publish() has put v1 into its publisher's cache, and the
        # Inspector's process starts only now: it joins after the put, so it needs the cache.
        assert explorer.stdout.readline().strip() == "published v1"
        inspector = _last_json(_start("inspector", endpoint, tmp_path), 90)
        assert inspector["completed"] == [1] and inspector["fetched"] == 6 and inspector["errors"] == {}
        assert inspector["fetched_keys"] == GOLDEN_FETCH_ORDER  # highest-priority area's tiles first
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
    # ... and its records say so: v2 names 9 tiles, 7 of them already held.
    v1, v2 = inspector["versions"]
    assert (v1["bundle_version"], v1["tiles"], v1["fetched"], v1["held"]) == (1, 8, 8, [])
    assert (v2["bundle_version"], v2["tiles"], v2["fetched"], len(v2["held"]), v2["unused"]) == (2, 9, 2, 7, [])
    assert set(v2["held"]) <= set(v1["hashes"])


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
        assert sorted(ChunkStore(tmp_path / "inspector_store").list()) == sorted(
            ChunkStore(tmp_path / "explorer_store").list()
        )
    finally:
        explorer.kill()
