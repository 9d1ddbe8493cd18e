"""Processes for tests/test_handover_protocol.py: an Explorer serving a bundle and its chunks,
and an Inspector fetching them, each in its own OS process and Zenoh session. Given a folder of
deploy/tls/make-certs output (7th argument), both run secured: mutual TLS, the router's access
control, signed bundles checked by the Inspector (docs/security.md)."""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

from explorer.acl import handover_acl
from explorer.channels import Keys
from explorer.handover.chunk_store import ChunkStore
from explorer.transport import TlsFiles, open_session
from schema.generate import golden_messages
from schema.messages import HandoverBundle, MapTileRef

MISSION = "golden-mission"


def make_bundle(store: ChunkStore, version: int, n_tiles: int, seed: int) -> HandoverBundle:
    rng = np.random.default_rng(seed)
    tiles = []
    for i in range(n_tiles):
        data = rng.bytes(20_000 + 997 * i)
        tiles.append(
            MapTileRef(
                tile_key=f"{i}_0_0",
                content_hash=store.put(data),
                codec="test",
                n_points=1,
                n_bytes=len(data),
                max_error_m=0.01,
            )
        )
    bundle = golden_messages()["handover_bundle"]
    return bundle.model_copy(update={"bundle_version": version, "tiles": tiles})


def second_version(store: ChunkStore, first: HandoverBundle) -> HandoverBundle:
    """v2 after more exploration: the last tile changed, a new one appeared, the rest untouched."""
    tiles = list(first.tiles[:-1])
    for key, seed in ((first.tiles[-1].tile_key, 100), (f"{len(first.tiles)}_0_0", 101)):
        data = np.random.default_rng(seed).bytes(30_000)
        tiles.append(
            MapTileRef(
                tile_key=key,
                content_hash=store.put(data),
                codec="test",
                n_points=1,
                n_bytes=len(data),
                max_error_m=0.01,
            )
        )
    return first.model_copy(update={"bundle_version": 2, "tiles": tiles})


def _wait_ack(service, version: int, deadline: float) -> None:
    while time.time() < deadline:
        ack = service.acks.get("inspector-1")
        if ack is not None and ack.bundle_version >= version:
            return
        time.sleep(0.05)


def _identity(certs: Path, name: str) -> TlsFiles:
    return TlsFiles(certs / "ca.crt", certs / f"{name}.crt", certs / f"{name}.key")


def explorer(
    endpoint: str, workdir: Path, n_tiles: int = 6, timeout_s: float = 60, versions: int = 1, certs: Path | None = None
) -> None:
    from explorer.handover.service import HandoverService
    from schema.signing import load_private_key

    store = ChunkStore(workdir / "explorer_store")
    secure = (
        {"tls": _identity(certs, "explorer-1"), "access_control": handover_acl(["explorer-1"], ["inspector-1"])}
        if certs
        else {}
    )
    key = load_private_key(certs / "bundle-signing.key") if certs else None
    with (
        open_session(listen=[endpoint], **secure) as session,
        HandoverService(session, Keys(MISSION), store, "explorer-1", signing_key=key) as service,
    ):
        deadline = time.time() + timeout_s
        first = make_bundle(store, 1, n_tiles, seed=1)
        service.publish(first)
        print("published v1", flush=True)
        _wait_ack(service, 1, deadline)
        if versions >= 2:
            service.publish(second_version(store, first))
            print("published v2", flush=True)
            _wait_ack(service, 2, deadline)
        print(
            json.dumps({"acks": {k: a.bundle_version for k, a in service.acks.items()}, **service.stats.as_dict()}),
            flush=True,
        )


def inspector(
    endpoint: str, workdir: Path, n_tiles: int = 0, timeout_s: float = 60, versions: int = 1, certs: Path | None = None
) -> None:
    from inspector_stub.receiver import InspectorReceiver
    from schema.signing import load_public_key

    store = ChunkStore(workdir / "inspector_store")
    stop = threading.Event()
    completed: list[int] = []

    fetched_at: dict[int, int] = {}

    def on_complete(bundle: HandoverBundle) -> None:
        completed.append(bundle.bundle_version)
        fetched_at[bundle.bundle_version] = receiver.fetched
        if bundle.bundle_version >= versions:
            stop.set()

    started = time.monotonic()
    trusted = [load_public_key(certs / "bundle-signing.pub")] if certs else None
    with open_session(connect=[endpoint], tls=_identity(certs, "inspector-1") if certs else None) as session:
        receiver = InspectorReceiver(session, Keys(MISSION), store, "inspector-1", on_complete, trusted_keys=trusted)
        thread = threading.Thread(target=receiver.run, args=(stop,))
        thread.start()
        thread.join(timeout=timeout_s)
        stop.set()
        if completed:
            # The ack is out; the Explorer role leaves once it holds the ack of its last version:
            # until its presence token is gone, so this session does not close on an ack in flight.
            explorer_alive = Keys(MISSION).alive("explorer-1", "handover")
            deadline = time.monotonic() + 30
            while list(session.liveliness().get(explorer_alive, timeout=1.0)) and time.monotonic() < deadline:
                time.sleep(0.1)
        receiver.close()
        print(
            json.dumps(
                {
                    "completed": completed,
                    "fetched": receiver.fetched,
                    "fetched_keys": receiver.fetched_keys,
                    "fetched_at": fetched_at,
                    "seconds": time.monotonic() - started,
                    "versions": [v.model_dump(mode="json") for v in receiver.versions],
                    **receiver.stats.as_dict(),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    role, endpoint, workdir = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    n_tiles, timeout_s = (int(sys.argv[4]), float(sys.argv[5])) if len(sys.argv) > 5 else (6, 60.0)
    versions = int(sys.argv[6]) if len(sys.argv) > 6 else 1
    certs = Path(sys.argv[7]) if len(sys.argv) > 7 else None
    {"explorer": explorer, "inspector": inspector}[role](endpoint, workdir, n_tiles, timeout_s, versions, certs)
