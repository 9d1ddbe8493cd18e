"""Processes and fixtures for tests/test_relay*.py and bench/relay.py: the default simulated
mission's handover state (`build_mission_state`), an Explorer that publishes it signed and
records acks (`explorer` role), each in its own OS process and Zenoh session. Relays and the
Inspector run as the real commands (`explorer relay`, `inspector listen`).

The mission state: the default simulator world (`SimConfig()`, seed 0), its surface sampled at
the map voxel (`nodes.map_voxel_m`) over the drift's first `length_m` metres, tiled and encoded
by the handover codec into content-addressed chunks (real xmap chunk sizes), with the golden
scene graph and polygons. Written once per test session, as `STATE/handover/latest_bundle.msgpack`
and `STATE/handover/chunks/`, like the handover node's own state folder."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from waits import NotifySocket

from explorer.acl import handover_acl
from explorer.channels import Keys
from explorer.handover.chunk_store import ChunkStore
from explorer.mission import Mission
from explorer.transport import TlsFiles, open_session
from schema import codec
from schema.messages import HandoverBundle

MISSION = "relay-mission"
EXPLORER = "explorer-1"


def build_mission_state(state: Path, length_m: float = 1000.0, seed: int = 0) -> HandoverBundle:
    """Write the mission's handover state under `state` (see the module docstring); returns the bundle."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from explorer.config import MissionConfig
    from explorer.files import write_atomic
    from explorer.handover.bundle import make_bundle, store_map_tiles
    from explorer.sim.config import SimConfig
    from explorer.sim.run import build_world
    from schema.generate import golden_messages

    config = MissionConfig(mission_id=MISSION, robot_id=EXPLORER)
    world = build_world(SimConfig(seed=seed))
    rng = np.random.default_rng(seed)
    tri = world.vertices[world.triangles]
    along = tri.mean(axis=1)[:, 0]
    keep = (along >= world.vertices[:, 0].min()) & (along <= world.vertices[:, 0].min() + length_m)
    tri, areas = tri[keep], world.tri_areas[keep]
    n = int(areas.sum() / config.nodes.map_voxel_m**2)
    pick = rng.choice(len(tri), size=n, p=areas / areas.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[pick]
    points = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    # One point per map voxel, as the voxel map keeps.
    voxels = np.unique(np.floor(points / config.nodes.map_voxel_m).astype(np.int64), axis=0)
    points = ((voxels + 0.5) * config.nodes.map_voxel_m).astype(np.float32)
    root = state / "handover"
    store = ChunkStore(root / "chunks")
    tiles = store_map_tiles(points, config.handover, store)
    golden = golden_messages()["handover_bundle"]
    bundle = make_bundle(
        1,
        MISSION,
        EXPLORER,
        time.time_ns(),
        golden.scene_graph,
        golden.polygons,
        tiles,
        config.handover,
        run_epoch=f"{seed:016x}",
    )
    write_atomic(
        root / "latest_bundle.msgpack",
        codec.encode(bundle, mission_id=MISSION, sender=EXPLORER, seq=1, stamp_ns=bundle.created_ns),
    )
    key = Ed25519PrivateKey.generate()
    if not (state / "bundle-signing.key").exists():
        (state / "bundle-signing.key").write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
            )
        )
        (state / "bundle-signing.key").chmod(0o600)
        (state / "bundle-signing.pub").write_bytes(
            key.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
        )
    return bundle


def explorer(
    endpoint: str,
    state: Path,
    timeout_s: float,
    certs: Path | None = None,
    base: Path | None = None,
    stay_s: float = 0.0,
) -> None:
    """Publish the state's bundle (signed) and serve its chunks until `inspector-1` acked it, or `timeout_s`; prints one JSON line of acks and presence. `base`:
    the Zenoh JSON5 file the session starts from (a test's short lease); `stay_s`: serve at
    least this long even once acked."""
    from explorer.handover.presence import InspectorPresence
    from explorer.handover.service import HandoverService
    from schema.signing import load_private_key

    root = state / "handover"
    store = ChunkStore(root / "chunks")
    bundle = codec.decode_as((root / "latest_bundle.msgpack").read_bytes(), HandoverBundle)
    presence = InspectorPresence(10.0, heard_live_s=600.0)
    secure = {}
    if certs is not None:
        secure = {
            "tls": TlsFiles(certs / "ca.crt", certs / f"{EXPLORER}.crt", certs / f"{EXPLORER}.key"),
            "access_control": handover_acl([EXPLORER], ["inspector-1"], {"relay": ["relay-1", "relay-2"]}),
        }
    with (
        open_session(mode="router", listen=[endpoint], base=base, **secure) as session,
        HandoverService(
            session,
            Keys(MISSION),
            store,
            EXPLORER,
            signing_key=load_private_key(state / "bundle-signing.key"),
            on_ack=lambda ack: presence.heard(ack.inspector_id),
        ) as service,
    ):
        service.publish(bundle)
        print("published v1", flush=True)
        started = time.time()
        deadline = started + timeout_s
        while time.time() < deadline:
            ack = service.acks.get("inspector-1")
            if ack is not None and ack.bundle_version >= bundle.bundle_version and ack.complete:
                if time.time() >= started + stay_s:
                    break
            time.sleep(0.1)
        print(
            json.dumps(
                {
                    "acks": {k: a.bundle_version for k, a in service.acks.items()},
                    "live": presence.live(),
                    **service.stats.as_dict(),
                }
            ),
            flush=True,
        )


def forger(endpoint: str, state: Path, timeout_s: float, listen: str | None = None) -> None:
    """A hostile relay: a router that connects upstream to `endpoint`, listens on `listen`
    (the Inspector connects to it) and answers every chunk query completely, for every key,
    with the right chunk's reply, one byte of its data altered (the hash no longer matches)."""
    from explorer import channels
    from schema.messages import MapChunk

    keys = Keys(MISSION)
    store = ChunkStore(state / "handover" / "chunks")
    served = [0]

    def answer(query) -> None:
        h = str(query.key_expr).rsplit("/", 1)[-1]
        if not store.has(h):
            return
        blob = bytearray(
            codec.encode(
                MapChunk(content_hash=h, data=store.get(h)), mission_id=MISSION, sender=EXPLORER, seq=1, stamp_ns=1
            )
        )
        blob[-1] ^= 0xFF  # the last byte of the chunk's data
        query.reply(keys.chunk(EXPLORER, h), bytes(blob))
        served[0] += 1

    with open_session(mode="router", connect=[endpoint], listen=[listen] if listen else []) as session:
        q = channels.queryable(session, channels.channel("relay_chunk"), keys, answer, key=keys.chunk(EXPLORER))
        print("forging", flush=True)
        sys.stdin.readline()  # until the test closes stdin (or timeout_s)
        q.undeclare()
    print(json.dumps({"served": served[0]}), flush=True)


# A short lease: a session over a hop that went down is closed in 3 s, so a relay does not keep
# routing queries to a neighbour that is gone (docs/relay.md, limits); a quick reconnect.
CHAIN_ZENOH_JSON5 = """{
  transport: { shared_memory: { enabled: false }, link: { tx: { lease: 3000, keep_alive: 4 } } },
  connect: { retry: { period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2 } },
}
"""


def run_chain(
    workdir: Path,
    windows: list | None,
    relays: int = 2,
    loss_pct: int = 10,
    rate: str = "4mbit",
    kill_relay_after_window: int | None = None,
    timeout_s: float = 200.0,
) -> dict:
    """One mission over a chain of network namespaces (deploy/netns/chain.py, root): the
    Explorer (this module's role) on host 0, `explorer relay` on hosts 1..relays, `inspector
    listen` on the last host, `loss_pct` loss and `rate` on every hop. `windows`: the hops'
    up windows (`chain.disjoint_windows`, `random_schedule`); None: every hop up throughout.
    `kill_relay_after_window`: relay-1 is killed with -9 just after that window ends and
    started again on its store. Returns what was measured: times from the schedule's start
    (the Explorer published before it), bytes per hop and direction, the processes' results."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "deploy" / "netns"))
    import chain as chainctl

    root = Path(__file__).parents[1]
    env = {**__import__("os").environ, "PYTHONPATH": str(root)}
    state = workdir / "explorer_state"
    bundle = build_mission_state(state)
    base = workdir / "zenoh.json5"
    base.write_text(CHAIN_ZENOH_JSON5)
    pub = state / "bundle-signing.pub"
    names = ["explorer"] + [f"relay-{k}" for k in range(1, relays + 1)] + ["inspector"]
    last = len(names) - 1
    out = workdir / "inspector"
    with chainctl.Chain(names) as chain:
        chain.set_loss(loss_pct)
        chain.set_rate(rate)
        chain.all_down() if windows is not None else None
        logs: list = []
        # systemd's readiness protocol (explorer/notify.py): a socket file per process, which a
        # process in another network namespace reaches; short, for the 108-byte path limit
        sockets_dir = Path(tempfile.mkdtemp(prefix="notify-", dir="/tmp"))
        ready = {name: NotifySocket(str(sockets_dir / name)) for name in names[1:]}

        def start_relay(host: int) -> subprocess.Popen:
            name = names[host]
            log = (workdir / f"{name}.{len(logs)}.log").open("w")
            logs.append(log)
            cmd = [sys.executable, "-m", "explorer", "relay", "--upstream"]
            cmd += [f"tcp/{chain.upstream_address(host)}:{7446 + host}", "--listen", f"tcp/0.0.0.0:{7447 + host}"]
            cmd += ["--mission", MISSION, "--store", str(workdir / name), "--explorer-key", str(pub), "--id", name]
            cmd += ["--explorer-id", EXPLORER, "--zenoh-config", str(base), "--set", "relay.ack_repeat_s=2"]
            notify_env = {**env, "NOTIFY_SOCKET": ready[name].name}
            return chain.popen(host, cmd, cwd=root, env=notify_env, stdout=log, stderr=subprocess.STDOUT)

        explorer = chain.popen(
            0,
            [sys.executable, str(Path(__file__)), "explorer", f"tcp/{chain.listen_address(0)}:7447", str(state)]
            + [str(timeout_s), "-", str(base)],
            cwd=root,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert explorer.stdout.readline().strip() == "published v1"
        procs = {host: start_relay(host) for host in range(1, last)}
        inspector_log = (workdir / "inspector.log").open("w")
        relay_endpoint = f"tcp/{chain.upstream_address(last)}:{7446 + last}"
        spec = Mission(MISSION, relay_endpoint, state)
        inspector = chain.popen(
            last,
            spec.inspector(
                out,
                None,
                "--explorer-key",
                str(pub),
                "--explorer-id",
                EXPLORER,
                zenoh_config=base,
                exit_after_version=1,
                connect=relay_endpoint,
            ).cmd,
            cwd=root,
            env={**env, "NOTIFY_SOCKET": ready["inspector"].name},
            stdout=inspector_log,
            stderr=subprocess.STDOUT,
        )
        # every process up: a relay is ready with its upstream out of range, the Inspector with
        # no Explorer in reach (docs/deploy.md), so this holds whatever the windows
        for host in range(1, last + 1):
            ready[names[host]].wait_for("READY=1", procs.get(host, inspector), 120)
        t0 = time.monotonic()
        if windows is not None:
            chain.run_schedule(windows)
        killed_status = None
        if kill_relay_after_window is not None:
            time.sleep(max(0.0, t0 + windows[kill_relay_after_window].end_s + 0.3 - time.monotonic()))
            killed_status = json.loads((workdir / "relay-1" / "stats" / "relay.json").read_text())
            procs[1].kill()
            procs[1].wait()
            procs[1] = start_relay(1)
        inspector_rc = inspector.wait(timeout=timeout_s)
        completed_s = time.monotonic() - t0
        explorer_out, explorer_err = explorer.communicate(timeout=timeout_s)
        acked_s = time.monotonic() - t0
        chain.stop_schedule()
        to_inspector = {k: chain.accepted_bytes(k, "inspector") for k in range(last)}
        to_explorer = {k: chain.accepted_bytes(k, "explorer") for k in range(last)}
        for proc in procs.values():
            proc.terminate()
            proc.wait(timeout=15)
        for log in [*logs, inspector_log]:
            log.close()
        for notify_socket in ready.values():
            notify_socket.close()
        shutil.rmtree(sockets_dir, ignore_errors=True)
    status = {names[h]: json.loads((workdir / names[h] / "stats" / "relay.json").read_text()) for h in range(1, last)}
    (signed_path,) = (workdir / names[last - 1] / "bundles").glob("v1-*.msgpack")
    payload = sum(t.n_bytes for t in bundle.tiles)
    carried = payload + len(signed_path.read_bytes())
    explorer_lines = explorer_out.strip().splitlines()
    return {
        "bundle": bundle,
        "out": out,
        "inspector_rc": inspector_rc,
        "explorer": json.loads(explorer_lines[-1]) if explorer_lines else {"error": explorer_err[-2000:]},
        "relays": status,
        "relay_1_before_kill": killed_status,
        "report": {
            "relays": relays,
            "loss_pct": loss_pct,
            "rate": rate,
            "payload_bytes": payload,
            "signed_bundle_bytes": carried - payload,
            "tiles": len(bundle.tiles),
            "windows": [[w.hop, w.start_s, w.end_s] for w in windows] if windows is not None else None,
            "end_to_end_s": chainctl.end_to_end_time(windows, last) if windows is not None else None,
            "completed_s": round(completed_s, 2),
            "acked_s": round(acked_s, 2),
            "hop_bytes_to_inspector": to_inspector,
            "hop_ratio": {k: round(v / carried, 3) for k, v in to_inspector.items()},
            "hop_bytes_to_explorer": to_explorer,
        },
    }


if __name__ == "__main__":
    role = sys.argv[1]
    if role == "state":
        b = build_mission_state(Path(sys.argv[2]))
        print(json.dumps({"tiles": len(b.tiles), "bytes": sum(t.n_bytes for t in b.tiles)}))
    elif role == "forger":
        forger(sys.argv[2], Path(sys.argv[3]), float(sys.argv[4]), sys.argv[5] if len(sys.argv) > 5 else None)
    elif role == "explorer":
        extra = [None if a == "-" else Path(a) for a in sys.argv[5:7]]
        stay = float(sys.argv[7]) if len(sys.argv) > 7 else 0.0
        explorer(sys.argv[2], Path(sys.argv[3]), float(sys.argv[4]), *extra, stay_s=stay)
