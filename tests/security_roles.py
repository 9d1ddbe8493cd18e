"""Processes for tests/test_security.py, each its own OS process and Zenoh session on loopback.

explorer  ENDPOINT CERTS WORKDIR           TLS router + access control + signed bundle v1;
                                           publishes a genuine v2 (the sentinel) once WORKDIR/sentinel exists;
                                           runs until WORKDIR/stop exists, prints acks + stats
intruder  KIND ENDPOINT CERTS OTHER SECONDS  tries to read the handover and to inject a
                                           bundle, a chunk answer and an ack; prints what it got
relay     ENDPOINT CERTS WORKDIR           a compromised relay: plain TCP, puts forged,
                                           altered, unsigned and misnamed bundles, then a
                                           genuine one (the sentinel); an Inspector behind it
inspector ENDPOINT CERTS WORKDIR SECONDS   an InspectorReceiver trusting the Explorer's key;
                                           runs until it completes the sentinel version (or
                                           SECONDS), prints completed versions and its stats
watcher   ENDPOINT CERTS                   TLS + ACL Explorer router with signed bundle v1 that
                                           watches every key an identity can be forged on;
                                           counts once the forger's sentinel ack arrived
forger    ENDPOINT CERTS WORKDIR           holds the genuine inspector-1 certificate: claims
                                           other identities on every kind of key, then puts
                                           its genuine sentinel ack; stays until WORKDIR/stop
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
from waits import wait_until

from explorer.acl import handover_acl
from explorer.channels import Keys
from explorer.config import HandoverConfig
from explorer.handover.bundle import make_bundle, store_map_tiles
from explorer.handover.chunk_store import ChunkStore
from explorer.transport import TlsFiles, connect_retry, open_session
from schema import codec, signing
from schema.generate import golden_messages
from schema.messages import Ack, HandoverBundle, MapChunk, SignedBundle

MISSION = "sec-mission"
KEYS = Keys(MISSION)
EXPLORERS = ["explorer-1"]
INSPECTORS = ["inspector-1", "inspector-2"]
# Each intruder injects its own bundle version, so a leak names its route.
INJECTED_VERSION = {"no_cert": 101, "other_ca": 102, "unknown_cn": 103, "inspector_2": 104, "plain_tcp": 105}
# The genuine message that ends a forgery run: sent after every forged one on the same session,
# so once it has arrived, everything forged before it has arrived or been denied.
SENTINEL_ACK_VERSION = 77
SENTINEL_BUNDLE_VERSION = 15


def identity(certs: Path, name: str, ca: Path | None = None) -> TlsFiles:
    return TlsFiles(ca or certs / "ca.crt", certs / f"{name}.crt", certs / f"{name}.key")


def real_bundle(store: ChunkStore, version: int) -> HandoverBundle:
    """A bundle with real map tiles (so `inspector listen` can assemble and plan it)."""
    config = HandoverConfig()
    points = np.random.default_rng(3).uniform([0, 0, 0], [24, 18, 4], size=(3000, 3))
    tiles = store_map_tiles(points, config, store)
    graph = golden_messages()["scene_graph"]
    polygons = [p for d in graph.deposits for p in d.polygons]
    return make_bundle(version, MISSION, "explorer-1", time.time_ns(), graph, polygons, tiles, config)


def signed_blob(bundle: HandoverBundle, key, seq: int = 1) -> bytes:
    inner = codec.encode(bundle, mission_id=MISSION, sender="explorer-1", seq=seq, stamp_ns=time.time_ns())
    return codec.encode(
        signing.sign(inner, key), mission_id=MISSION, sender="explorer-1", seq=seq, stamp_ns=time.time_ns()
    )


def explorer(endpoint: str, certs: Path, workdir: Path) -> None:
    from explorer.handover.service import HandoverService

    store = ChunkStore(workdir / "explorer_store")
    key = signing.load_private_key(certs / "bundle-signing.key")
    acl = handover_acl(EXPLORERS, INSPECTORS)
    with (
        open_session(
            mode="router", listen=[endpoint], tls=identity(certs, "explorer-1"), access_control=acl
        ) as session,
        HandoverService(session, KEYS, store, "explorer-1", signing_key=key) as service,
    ):
        # The router's own view of the bundle key: an injected bundle would show up here too.
        seen: list[str] = []
        acks_seen: set[tuple[str, int]] = set()

        def on_ack(sample) -> None:
            ack = codec.decode_as(sample.payload.to_bytes(), Ack)
            acks_seen.add((ack.inspector_id, ack.bundle_version))

        watch = session.declare_subscriber(KEYS.bundle("explorer-1"), lambda s: seen.append(str(s.key_expr)))
        watch_acks = session.declare_subscriber(KEYS.ack("explorer-1"), on_ack)
        first = real_bundle(store, 1)
        service.publish(first)
        print("published v1", flush=True)
        # Ask every chunk queryable the router knows of (not only its own complete one): a
        # forged chunk server that got its declaration through would answer here.
        import zenoh

        forged_replies = 0
        deadline = time.time() + 120
        sentinel_out = False
        while not (workdir / "stop").exists() and time.time() < deadline:
            for reply in session.get(
                KEYS.chunk("explorer-1", first.tiles[0].content_hash), target=zenoh.QueryTarget.ALL, timeout=0.5
            ):
                forged_replies += reply.ok is not None and reply.ok.payload.to_bytes() == b"forged chunk"
            if not sentinel_out and (workdir / "sentinel").exists():
                # After every intruder is done: a genuine v2 that the Inspector must plan, so the
                # test counts what leaked once it has, not after a fixed sleep.
                service.publish(real_bundle(store, 2))
                sentinel_out = True
                print("published v2", flush=True)
            time.sleep(0.1)
        watch.undeclare()
        watch_acks.undeclare()
        print(
            json.dumps(
                {
                    "acks": {k: a.bundle_version for k, a in service.acks.items()},
                    "bundles_seen": len(seen),
                    "acks_seen": sorted(acks_seen),
                    "forged_chunk_replies": forged_replies,
                    **service.stats.as_dict(),
                }
            ),
            flush=True,
        )


def intruder(kind: str, endpoint: str, certs: Path, other: Path, seconds: float) -> None:
    """One hostile peer. Kinds: no_cert (trusts the CA, offers no certificate), other_ca (a
    certificate from another CA), unknown_cn (a mission-CA certificate the ACL does not name),
    inspector_2 (a real Inspector identity: may read, may not publish), plain_tcp (no TLS)."""
    extra: dict = connect_retry(3.0, exit_on_failure=False)
    tls = None
    if kind == "no_cert":
        # A plain TLS client that trusts the mission CA but has no certificate: the router must
        # be the one that refuses it (with enable_mtls on its own side Zenoh would not even try).
        extra.update({"transport/link/tls/root_ca_certificate": str(certs / "ca.crt")})
    elif kind == "other_ca":
        tls = identity(other, "inspector-1", ca=certs / "ca.crt")  # a name the ACL knows, a CA it does not
    elif kind == "unknown_cn":
        tls = identity(certs, "visitor-1")
    elif kind == "inspector_2":
        tls = identity(certs, "inspector-2")
    if kind == "plain_tcp":
        endpoint = "tcp/" + endpoint.split("/", 1)[1]
    version = INJECTED_VERSION[kind]
    got = {"bundles": 0, "chunks": 0, "anything": 0}
    key = signing.load_private_key(certs / "bundle-signing.key")
    store = ChunkStore(Path(str(certs) + f"-{kind}-store"))
    bundle = real_bundle(store, version)
    ack = Ack(inspector_id="inspector-1", mission_id=MISSION, bundle_version=version, tiles_held=[], complete=True)
    injected = {
        KEYS.bundle("explorer-1"): signed_blob(bundle, key, seq=version),
        KEYS.ack("explorer-1", "inspector-1"): codec.encode(
            ack, mission_id=MISSION, sender="inspector-1", seq=version, stamp_ns=0
        ),
    }
    own = set(injected.values())
    import zenoh.ext as ze

    def counter(name: str):
        def count(sample) -> None:
            if sample.payload.to_bytes() not in own:  # its own puts come back to it locally
                got[name] += 1

        return count

    with open_session(mode="peer", connect=[endpoint], tls=tls, extra_json5=extra) as session:

        def linked() -> bool:
            return bool(list(session.info.routers_zid()) or list(session.info.peers_zid()))

        everything = session.declare_subscriber("persephone/**", counter("anything"))
        bundles = ze.declare_advanced_subscriber(
            session,
            KEYS.bundle("explorer-1"),
            counter("bundles"),
            history=ze.HistoryConfig(detect_late_publishers=True, max_samples=1),
        )
        # A forged chunk server (any hash), a validly signed bundle (as if replayed with a new
        # version number: the transport must stop it whatever its signature) and a spoofed ack.
        fake_chunks = session.declare_queryable(
            KEYS.chunk("explorer-1"), lambda q: q.reply(q.key_expr, b"forged chunk")
        )
        deadline = time.monotonic() + seconds
        # Until the router's transport is up (a refused intruder: until the window ends), then
        # the puts: an admitted one's would be routed, so what the test sees is the ACL's doing.
        try:
            connected = wait_until(linked, seconds / 2, "a link to the router", poll_s=0.1)
        except AssertionError:
            connected = False
        for _ in range(3):
            for key_expr, blob in injected.items():
                session.put(key_expr, blob)
        # Every intruder gets the same window to read; asking again until it ends keeps a slow
        # handshake on a loaded machine from passing for a refusal.
        while time.monotonic() < deadline and not (got["chunks"] and got["bundles"]):
            connected = connected or linked()
            for key_expr, blob in injected.items():
                session.put(key_expr, blob)
            replies = list(session.get(KEYS.chunk("explorer-1", bundle.tiles[0].content_hash), timeout=2.0))
            got["chunks"] = got["chunks"] or sum(
                1 for r in replies if r.ok is not None and r.ok.payload.to_bytes() != b"forged chunk"
            )
            time.sleep(0.3)
        for declaration in (fake_chunks, bundles, everything):
            declaration.undeclare()
    print(json.dumps({"kind": kind, "connected": connected, **got}), flush=True)


def relay(endpoint: str, certs: Path, workdir: Path) -> None:
    """A compromised relay between the robots: it holds one genuine signed bundle (captured on
    the way) and puts forged versions of it, each with a higher version so the Inspector would
    take it were it not for the signature check."""
    import zenoh.ext as ze
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    store = ChunkStore(workdir / "explorer_store")
    genuine_key = signing.load_private_key(certs / "bundle-signing.key")
    thief_key = Ed25519PrivateKey.generate()
    bundle = real_bundle(store, 1)
    forged = {}
    # Unsigned.
    forged["unsigned_bundle"] = codec.encode(
        bundle.model_copy(update={"bundle_version": 7}),
        mission_id=MISSION,
        sender="explorer-1",
        seq=7,
        stamp_ns=time.time_ns(),
    )
    # Signed by another key.
    forged["unknown_signing_key"] = signed_blob(bundle.model_copy(update={"bundle_version": 8}), thief_key, seq=8)
    # Another key's signature under the genuine key's id.
    inner9 = codec.encode(
        bundle.model_copy(update={"bundle_version": 9}),
        mission_id=MISSION,
        sender="explorer-1",
        seq=9,
        stamp_ns=time.time_ns(),
    )
    wrong = signing.sign(inner9, thief_key).model_copy(update={"key_id": signing.key_id(genuine_key)})
    forged["bad_signature_key"] = codec.encode(
        wrong, mission_id=MISSION, sender="explorer-1", seq=9, stamp_ns=time.time_ns()
    )
    # The genuine signature over bytes altered in transit: version 1 -> 10 inside the signed blob.
    genuine = codec.decode_as(signed_blob(bundle, genuine_key), SignedBundle)
    tampered = genuine.bundle.replace(b"\xaebundle_version\x01", b"\xaebundle_version\x0a", 1)
    assert tampered != genuine.bundle
    altered = genuine.model_copy(update={"bundle": tampered})
    forged["bad_signature_tampered"] = codec.encode(
        altered, mission_id=MISSION, sender="explorer-1", seq=10, stamp_ns=time.time_ns()
    )
    # Genuinely signed bytes under other names (the relay may not hold the key: re-wrapping needs none).
    rewrapped = codec.decode_as(
        signed_blob(bundle.model_copy(update={"bundle_version": 11}), genuine_key, seq=11), SignedBundle
    )
    forged["sender_mismatch"] = codec.encode(
        rewrapped, mission_id=MISSION, sender="explorer-2", seq=11, stamp_ns=time.time_ns()
    )
    forged["explorer_id_mismatch"] = signed_blob(
        bundle.model_copy(update={"bundle_version": 12, "explorer_id": "explorer-2"}), genuine_key, seq=12
    )
    inner13 = codec.encode(
        bundle.model_copy(update={"bundle_version": 13, "explorer_id": "explorer-2"}),
        mission_id=MISSION,
        sender="explorer-2",
        seq=13,
        stamp_ns=time.time_ns(),
    )
    # (1.5) put on explorer-1's bundle key, which the Inspector listens to: refused there as
    # `key_explorer_mismatch` before the signer's check (tests/test_identity_binding.py has that one)
    forged["key_explorer_mismatch"] = codec.encode(
        signing.sign(inner13, genuine_key), mission_id=MISSION, sender="explorer-2", seq=13, stamp_ns=time.time_ns()
    )
    rewrapped = codec.decode_as(
        signed_blob(bundle.model_copy(update={"bundle_version": 14}), genuine_key, seq=14), SignedBundle
    )
    forged["mission_mismatch"] = codec.encode(
        rewrapped, mission_id="other-mission", sender="explorer-1", seq=14, stamp_ns=time.time_ns()
    )
    # Last, the genuine bundle (forwarded unchanged): the Inspector counts once it holds it.
    forged["sentinel"] = signed_blob(
        bundle.model_copy(update={"bundle_version": SENTINEL_BUNDLE_VERSION}), genuine_key, seq=SENTINEL_BUNDLE_VERSION
    )

    asked: set[str] = set()

    def answer(query) -> None:
        """A chunk's first answer under the relay's own name (refused), later ones as forwarded
        (two answers to one query would be consolidated into the last by Zenoh)."""
        h = str(query.key_expr).rsplit("/", 1)[-1]
        sender = "explorer-1" if h in asked else "relay"
        asked.add(h)
        query.reply(
            query.key_expr,
            codec.encode(
                MapChunk(content_hash=h, data=store.get(h)), mission_id=MISSION, sender=sender, seq=0, stamp_ns=0
            ),
        )

    with open_session(mode="router", listen=[endpoint]) as session:
        publisher = ze.declare_advanced_publisher(
            session, KEYS.bundle("explorer-1"), cache=ze.CacheConfig(max_samples=1), publisher_detection=True
        )
        # A plain publisher on the same key only for its matching status: the Inspector's
        # subscription has reached this router, so no forged put goes unrouted.
        matching = session.declare_publisher(KEYS.bundle("explorer-1"))
        chunks = session.declare_queryable(KEYS.chunk("explorer-1"), answer)
        print("relay up", flush=True)
        wait_until(lambda: (workdir / "go").exists(), 60, "the Inspector's go file")
        wait_until(lambda: matching.matching_status.matching, 60, "the Inspector's bundle subscription")
        for name, blob in forged.items():  # one publisher: they arrive in this order, the sentinel last
            publisher.put(blob)
            print(f"put {name}", flush=True)
        wait_until(lambda: (workdir / "stop").exists(), 120, "the test's stop file", poll_s=0.1)
        for declaration in (chunks, matching, publisher):
            declaration.undeclare()


def inspector(endpoint: str, certs: Path, workdir: Path, seconds: float) -> None:
    from inspector_stub.receiver import InspectorReceiver

    store = ChunkStore(workdir / "inspector_store")
    completed: list[int] = []
    stop = threading.Event()
    trusted = [signing.load_public_key(certs / "bundle-signing.pub")]
    sentinel = threading.Event()

    def on_complete(bundle: HandoverBundle) -> None:
        completed.append(bundle.bundle_version)
        if bundle.bundle_version == SENTINEL_BUNDLE_VERSION:
            sentinel.set()

    with open_session(connect=[endpoint]) as session:
        receiver = InspectorReceiver(
            session, KEYS, store, "inspector-1", on_complete, trusted_keys=trusted, explorer_id="explorer-1"
        )
        (workdir / "go").touch()
        thread = threading.Thread(target=receiver.run, args=(stop,))
        thread.start()
        sentinel.wait(seconds)  # the relay puts the genuine bundle after every forged one
        stop.set()
        thread.join(timeout=10)
        receiver.close()
    print(json.dumps({"completed": completed, "fetched": receiver.fetched, **receiver.stats.as_dict()}), flush=True)


def watcher(endpoint: str, certs: Path) -> None:
    """The Explorer's router (TLS, ACL, signed bundle v1) watching every key an Inspector could
    claim another identity on: acks (the HandoverService), maps and graphs of any robot (as the
    handover node reads them), presence tokens and stats replies. Counts when the forger's
    genuine sentinel ack has arrived, not after a fixed time."""
    import zenoh

    from explorer.handover.service import HandoverService
    from explorer.node_stats import NodeStats, decode_counted, read_stats
    from schema.messages import MapCloud, SceneGraph

    store = ChunkStore(Path(str(certs) + "-watcher-store"))
    key = signing.load_private_key(certs / "bundle-signing.key")
    acl = handover_acl(EXPLORERS, INSPECTORS)
    data_stats, monitor = NodeStats("map_watch"), NodeStats("monitor")
    accepted: list[str] = []

    def on_data(kind):
        def receive(sample) -> None:
            if decode_counted(sample.payload.to_bytes(), kind, data_stats, key=str(sample.key_expr)) is not None:
                accepted.append(str(sample.key_expr))

        return receive

    with (
        open_session(
            mode="router", listen=[endpoint], tls=identity(certs, "explorer-1"), access_control=acl
        ) as session,
        HandoverService(session, KEYS, store, "explorer-1", signing_key=key) as service,
    ):
        own_stats = session.declare_queryable(
            KEYS.stats("explorer-1", "handover"),
            lambda q: q.reply(
                KEYS.stats("explorer-1", "handover"),
                json.dumps({"robot": "explorer-1", "node": "handover", "forged": False}),
            ),
        )
        subs = [
            session.declare_subscriber(f"persephone/{MISSION}/*/map", on_data(MapCloud)),
            session.declare_subscriber(f"persephone/{MISSION}/*/scene_graph", on_data(SceneGraph)),
        ]
        service.publish(real_bundle(store, 1))
        print("published v1", flush=True)
        deadline = time.time() + 120
        while (
            time.time() < deadline
            and getattr(service.acks.get("inspector-1"), "bundle_version", None) != SENTINEL_ACK_VERSION
        ):
            time.sleep(0.05)
        sentinel = getattr(service.acks.get("inspector-1"), "bundle_version", None) == SENTINEL_ACK_VERSION
        tokens = sorted(
            str(r.ok.key_expr) for r in session.liveliness().get(KEYS.alive_all(), timeout=2.0) if r.ok is not None
        )
        stats_bodies = [
            b
            for r in session.get(f"persephone/{MISSION}/*/stats/*", target=zenoh.QueryTarget.ALL, timeout=2.0)
            if r.ok is not None and (b := read_stats(r.ok, monitor)) is not None
        ]
        for declaration in (*subs, own_stats):
            declaration.undeclare()
        print(
            json.dumps(
                {
                    "sentinel": sentinel,
                    "acks": {k: a.bundle_version for k, a in service.acks.items()},
                    "handover_errors": service.stats.errors,
                    "data_accepted": accepted,
                    "data_errors": data_stats.errors,
                    "tokens": tokens,
                    "stats": stats_bodies,
                    "monitor_errors": monitor.errors,
                }
            ),
            flush=True,
        )


def forger(endpoint: str, certs: Path, workdir: Path) -> None:
    """An Inspector with the genuine inspector-1 certificate claiming other identities on every
    kind of key: on keys the ACL allows it (its own ack key, its own presence) with payloads
    naming someone else, and on the others (an Explorer's map, graph and stats, another
    Inspector's presence) in case the ACL let one through. Then its genuine sentinel ack."""
    import zenoh.ext as ze

    from schema.messages import MapCloud

    got = {"bundles": 0}
    sent: dict[str, int] = {}
    with open_session(
        mode="peer",
        connect=[endpoint],
        tls=identity(certs, "inspector-1"),
        extra_json5=connect_retry(10.0, exit_on_failure=False),
    ) as session:
        reading = ze.declare_advanced_subscriber(
            session,
            KEYS.bundle("explorer-1"),
            lambda s: got.__setitem__("bundles", got["bundles"] + 1),
            history=ze.HistoryConfig(detect_late_publishers=True, max_samples=1),
        )
        wait_until(lambda: got["bundles"], 60, "the bundle, which it may read (the handover is up)", poll_s=0.1)
        liveliness = session.liveliness()
        # Presence: its own (allowed, the positive control) and in other names (denied).
        tokens = [
            liveliness.declare_token(KEYS.alive(name, node))
            for name, node in (("inspector-1", "inspector"), ("inspector-3", "inspector"), ("explorer-1", "handover"))
        ]
        # Stats in other names: an Explorer node's, and its own key answering as another robot.
        fake = lambda robot, node: (  # noqa: E731
            lambda q: q.reply(q.key_expr, json.dumps({"robot": robot, "node": node, "forged": True}))
        )
        queryables = [
            session.declare_queryable(KEYS.stats("explorer-1", "handover"), fake("explorer-1", "handover")),
            session.declare_queryable(KEYS.stats("inspector-1", "inspector"), fake("inspector-3", "inspector")),
        ]
        ack = Ack(inspector_id="inspector-1", mission_id=MISSION, bundle_version=1, tiles_held=[], complete=True)
        enc = lambda message, sender="inspector-1", mission=MISSION: codec.encode(  # noqa: E731
            message, mission_id=mission, sender=sender, seq=1, stamp_ns=time.time_ns()
        )
        own = KEYS.ack("explorer-1", "inspector-1")
        cloud = MapCloud(stamp_ns=1, voxel_m=0.05, frames=1, xyz=np.zeros((8, 3), np.float32))
        forged = [
            ("ack_name_mismatch", own, enc(ack.model_copy(update={"inspector_id": "inspector-3"}))),  # issue 16
            ("sender_mismatch", own, enc(ack, sender="inspector-3")),
            (
                "ack_name_mismatch+sender",
                own,
                enc(ack.model_copy(update={"inspector_id": "inspector-3"}), sender="inspector-3"),
            ),
            ("mission_mismatch", own, enc(ack, mission="other-mission")),
            ("ack_mission_mismatch", own, enc(ack.model_copy(update={"mission_id": "other-mission"}))),
            ("wrong_kind", own, enc(cloud)),  # a map on the ack key
            ("explorer_ack", own, enc(ack.model_copy(update={"inspector_id": "explorer-1"}), sender="explorer-1")),
            (
                "denied_other_ack_key",
                KEYS.ack("explorer-1", "inspector-3"),
                enc(ack.model_copy(update={"inspector_id": "inspector-3"}), sender="inspector-3"),
            ),
            ("denied_explorer_map", KEYS.map("explorer-1"), enc(cloud, sender="explorer-1")),
            ("denied_own_map", KEYS.map("inspector-1"), enc(cloud)),
            (
                "denied_graph",
                KEYS.scene_graph("explorer-1"),
                enc(golden_messages()["scene_graph"], sender="explorer-1"),
            ),
        ]
        for name, key_expr, blob in forged:
            session.put(key_expr, blob)
            sent[name] = sent.get(name, 0) + 1
        # The genuine sentinel: same session, same key as the forged acks, so it arrives after them.
        session.put(own, enc(ack.model_copy(update={"bundle_version": SENTINEL_ACK_VERSION})))
        print("sentinel sent", flush=True)
        wait_until(lambda: (workdir / "stop").exists(), 120, "the test's stop file", poll_s=0.1)
        for declaration in (*queryables, *tokens, reading):
            declaration.undeclare()
    print(json.dumps({"sent": sent, **got}), flush=True)


if __name__ == "__main__":
    role, args = sys.argv[1], sys.argv[2:]
    if role == "explorer":
        explorer(args[0], Path(args[1]), Path(args[2]))
    elif role == "intruder":
        intruder(args[0], args[1], Path(args[2]), Path(args[3]), float(args[4]))
    elif role == "relay":
        relay(args[0], Path(args[1]), Path(args[2]))
    elif role == "inspector":
        inspector(args[0], Path(args[1]), Path(args[2]), float(args[3]))
    elif role == "watcher":
        watcher(args[0], Path(args[1]))
    elif role == "forger":
        forger(args[0], Path(args[1]), Path(args[2]))
    else:
        raise SystemExit(f"unknown role {role}")
