"""Processes for tests/test_handover_protocol.py: an Explorer serving a bundle and its chunks,
and an Inspector fetching them, each in its own OS process and Zenoh session."""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

from explorer.handover.chunk_store import ChunkStore
from explorer.transport import Keys, open_session
from schema.generate import golden_messages
from schema.messages import HandoverBundle, MapTileRef

MISSION = "golden-mission"


def make_bundle(store: ChunkStore, version: int, n_tiles: int, seed: int) -> HandoverBundle:
    rng = np.random.default_rng(seed)
    tiles = []
    for i in range(n_tiles):
        data = rng.bytes(20_000 + 997 * i)
        tiles.append(MapTileRef(tile_key=f"{i}_0_0", content_hash=store.put(data), codec="test", n_points=1, n_bytes=len(data), max_error_m=0.01))
    bundle = golden_messages()["handover_bundle"]
    return bundle.model_copy(update={"bundle_version": version, "tiles": tiles})


def explorer(endpoint: str, workdir: Path, n_tiles: int = 6, timeout_s: float = 60) -> None:
    from explorer.handover.service import HandoverService

    store = ChunkStore(workdir / "explorer_store")
    with open_session(listen=[endpoint]) as session, HandoverService(session, Keys(MISSION), store, "explorer-1") as service:
        service.publish(make_bundle(store, 1, n_tiles, seed=1))
        print("published v1", flush=True)
        deadline = time.time() + timeout_s
        while time.time() < deadline and not service.acks.get("inspector-1", None):
            time.sleep(0.1)
        print(json.dumps({"acks": {k: a.bundle_version for k, a in service.acks.items()}, **service.stats.as_dict()}), flush=True)


def inspector(endpoint: str, workdir: Path, n_tiles: int = 0, timeout_s: float = 60) -> None:
    from inspector_stub.receiver import InspectorReceiver

    store = ChunkStore(workdir / "inspector_store")
    stop = threading.Event()
    completed: list[int] = []

    def on_complete(bundle: HandoverBundle) -> None:
        completed.append(bundle.bundle_version)
        stop.set()

    started = time.monotonic()
    with open_session(connect=[endpoint]) as session:
        receiver = InspectorReceiver(session, Keys(MISSION), store, "inspector-1", on_complete)
        thread = threading.Thread(target=receiver.run, args=(stop,))
        thread.start()
        thread.join(timeout=timeout_s)
        stop.set()
        time.sleep(1.0)  # let the ack leave before the session closes
        receiver.close()
        print(json.dumps({"completed": completed, "fetched": receiver.fetched, "seconds": time.monotonic() - started, **receiver.stats.as_dict()}), flush=True)


if __name__ == "__main__":
    role, endpoint, workdir = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    n_tiles, timeout_s = (int(sys.argv[4]), float(sys.argv[5])) if len(sys.argv) > 5 else (6, 60.0)
    {"explorer": explorer, "inspector": inspector}[role](endpoint, workdir, n_tiles, timeout_s)
