"""Abuse bench (issue 20 part 7): an admitted Inspector attacks the secured Explorer while an
honest Inspector completes its handover.

    PYTHONPATH=. python bench/abuse.py [--seconds 6] [--tiles 60] [--attacker-mbit 4,0] [--repeat 5] [--out runs/abuse.json]
    PYTHONPATH=. python bench/abuse.py --link radio [--link-mbit 4] --seconds 10   # root: each Inspector on its own radio hop

Every role is its own OS process and Zenoh session over loopback with mutual TLS: the Explorer
(a router with the access control of docs/security.md, the real `HandoverService` and
`InspectorPresence` with the handover node's default budgets, a signed bundle of real map
tiles), the attacker holding the genuine `inspector-1` certificate, and the honest
`inspector-2` (an `InspectorReceiver` trusting the Explorer's key). One run undisturbed, then one
per attack, each started before the honest Inspector and lasting `--seconds`; all of it
`--repeat` times, interleaved, and the medians compared (a peer session's open now and then
waits Zenoh's `scouting/delay` of 0.5 s, attacked or not, which one run against one would read
as the attack's cost; a change of the machine's load hits every row alike):

- `oversized`: on its own, allowed ack key, a message over the bound of every kind (the 2.1 MB
  ack of 2 M entries, 5 MB acks, over-long strings and lists, every other kind too);
- `ack_flood`: valid acks in its own name as fast as it can put them;
- `query_flood`: chunk queries as fast as it can ask, for the bundle's chunks and for hashes
  the Explorer does not hold;
- `flap`: its liveliness token declared and undeclared as fast as it can.

`--link loopback` (the default) runs every role on loopback: the honest Inspector's link is as
fast as the machine, its handover a fraction of a second, and the attacker is held to its cap by
its own pacing. `--link radio` (root; deploy/netns/chain.py) puts each role in its own network
namespace, the Explorer between two veth hops, `tc tbf` at `--link-mbit` on the honest
Inspector's hop as a breadcrumb radio would give it; the attacker's hop is shaped to its cap
by the same qdisc (its puts block on a full link, as on a radio) or left at veth speed for
the uncapped row. Each Inspector then has a radio of its own: a shared medium that one sender
fills is jamming, which no protocol bounds (docs/security.md, Limits).

Printed per attack: the Explorer's peak RSS and CPU against the undisturbed run, the honest
Inspector's completion time as a ratio to its undisturbed time, what the attacker sent and what
the Explorer counted, by reason, and what its router dropped before any node saw it (Zenoh's
size filter of `explorer.acl.size_filters`: puts above their kind's bound). Every hostile
message is one of the two: the attacker puts with BLOCK congestion, so none is lost on the way,
and `sent == counted + dropped by the router` is checked.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import resource
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script: bench.results

from bench import results  # noqa: E402

MISSION = "abuse-mission"
ATTACKS = ("oversized", "ack_flood", "query_flood", "flap")
# A put blocked longer than Zenoh's congestion_control/block wait (5 s by default) closes its
# link; below it with a margin.
LINK_BLOCK_WAIT_S = 4.5
# Bytes a message costs on a link at least (Zenoh, TLS, TCP and IP framing of a small message).
OVERHEAD_BYTES = 200


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _tls(certs: Path, name: str):
    from explorer.transport import TlsFiles

    return TlsFiles(certs / "ca.crt", certs / f"{name}.crt", certs / f"{name}.key")


# --- roles --------------------------------------------------------------------------------------


def explorer_role(endpoint: str, certs: Path, workdir: Path, tiles: int) -> None:
    """The secured Explorer: serves one signed bundle until WORKDIR/stop, then prints its counts."""
    from explorer import channels
    from explorer.acl import handover_acl, size_filters
    from explorer.channels import Keys
    from explorer.config import BudgetConfig, HandoverConfig
    from explorer.handover.budget import handover_budgets
    from explorer.handover.bundle import make_bundle, store_map_tiles
    from explorer.handover.chunk_store import ChunkStore
    from explorer.handover.presence import InspectorPresence
    from explorer.handover.service import HandoverService
    from explorer.node_stats import NodeStats
    from explorer.transport import open_session
    from schema import signing
    from schema.generate import golden_messages

    keys = Keys(MISSION)
    config = HandoverConfig()
    store = ChunkStore(workdir / "explorer_chunks")
    # `tiles` tiles of 10 m along a drift, each a few thousand voxels of wall
    rng = np.random.default_rng(1)
    points = np.concatenate(
        [rng.uniform([10 * i, 0, 0], [10 * i + 10, 4, 3], size=(20_000, 3)) for i in range(tiles)]
    ).astype(np.float64)
    refs = store_map_tiles(points, config, store)
    graph = golden_messages()["scene_graph"]
    polygons = [p for d in graph.deposits for p in d.polygons]
    bundle = make_bundle(
        1, MISSION, "explorer-1", time.time_ns(), graph, polygons, refs, config, run_epoch="0123456789abcdef"
    )
    stats = NodeStats("handover")
    budgets = handover_budgets(BudgetConfig())
    presence = InspectorPresence(10.0, stats=stats, budgets=budgets)
    key = signing.load_private_key(certs / "bundle-signing.key")
    acl = handover_acl(["explorer-1"], ["inspector-1", "inspector-2"])
    cpu0 = _cpu_s()
    with (
        open_session(
            mode="router",
            listen=[endpoint],
            tls=_tls(certs, "explorer-1"),
            access_control=acl,
            extra_json5={"low_pass_filter": size_filters()},
        ) as session,
        HandoverService(session, keys, store, "explorer-1", stats=stats, signing_key=key, budgets=budgets) as service,
    ):
        tokens = channels.liveliness_subscriber(session, keys.alive_inspectors(), presence.on_sample)
        service.publish(bundle)
        (workdir / "hashes.json").write_text(json.dumps([t.content_hash for t in bundle.tiles]))
        (workdir / "ready").touch()
        while not (workdir / "stop").exists():
            time.sleep(0.05)
        tokens.undeclare()
        result = {
            "acks": {k: a.bundle_version for k, a in service.acks.items()},
            "presence_events": len(presence.events),
            "cpu_s": _cpu_s() - cpu0,
            "peak_rss_mb": _peak_rss_mb(),
            **stats.as_dict(),
        }
    print(json.dumps(result), flush=True)


def inspector_role(endpoint: str, certs: Path, workdir: Path) -> None:
    """The honest Inspector: completes version 1, prints how long it took from its session."""
    import threading

    from explorer.channels import Keys
    from explorer.handover.chunk_store import ChunkStore
    from explorer.transport import connect_retry, open_session
    from inspector_stub.receiver import InspectorReceiver
    from schema import signing

    stop = threading.Event()
    done: dict = {}

    def on_complete(bundle) -> None:
        done["version"] = bundle.bundle_version
        stop.set()

    key = signing.load_public_key(certs / "bundle-signing.pub")
    t0 = time.monotonic()
    with open_session(
        mode="peer", connect=[endpoint], tls=_tls(certs, "inspector-2"), extra_json5=connect_retry()
    ) as session:
        open_s = time.monotonic() - t0  # a peer's open may wait Zenoh's scouting/delay, 0.5 s
        receiver = InspectorReceiver(
            session, Keys(MISSION), ChunkStore(workdir / "inspector_chunks"), "inspector-2", on_complete,
            trusted_keys=[key],
        )  # fmt: skip
        give_up = threading.Timer(120.0, stop.set)
        give_up.daemon = True  # else the process outlives its handover by the timer's 120 s
        give_up.start()
        receiver.run(stop)
        give_up.cancel()
        seconds = time.monotonic() - t0
        time.sleep(0.5)  # the ack leaves before the session closes
        receiver.close()
    print(
        json.dumps(
            {"completed": done.get("version"), "seconds": seconds, "open_s": open_s, **receiver.stats.as_dict()}
        ),
        flush=True,
    )


def _hostile_messages() -> list[tuple[str, bytes]]:
    """(reason it is hostile, bytes) of every kind, each over its bound or over-long, as the
    attacker puts them on its own ack key."""
    from schema import codec, limits
    from schema.generate import golden_messages
    from schema.messages import SCHEMA_VERSION

    def tree(kind: str, payload: dict) -> bytes:
        return codec.pack_tree(
            {
                "identifier": "persephone.handover",
                "schema_version": SCHEMA_VERSION,
                "kind": kind,
                "mission_id": MISSION,
                "sender": "inspector-1",
                "seq": 1,
                "stamp_ns": time.time_ns(),
                "payload": payload,
            }
        )

    ack = {"inspector_id": "inspector-1", "mission_id": MISSION, "bundle_version": 1, "complete": True}
    out = [
        ("ack of 2,097,052 entries (2.1 MB)", tree("ack", {**ack, "tiles_held": [1] * 2_097_052})),
        ("ack of 5 MB", tree("ack", {**ack, "tiles_held": ["0" * 64] * 75_000})),
        ("ack with a 1 MB name", tree("ack", {**ack, "inspector_id": "x" * 1_000_000})),
        ("ack over-long list", tree("ack", {**ack, "tiles_held": ["0" * 64] * (limits.MAP_TILES + 1)})),
        ("ack over-long string", tree("ack", {**ack, "mission_id": "m" * (limits.NAME_CHARS + 1)})),
    ]
    for kind, message in sorted(golden_messages().items()):
        wire = codec.unpack_tree(codec.encode(message, mission_id=MISSION, sender="inspector-1", seq=1, stamp_ns=1))
        out.append((f"{kind} padded to 5 MB", tree(wire["kind"], {**wire["payload"], "padding": b"\0" * 5_000_000})))
        out.append((f"{kind} on the ack key", tree(wire["kind"], wire["payload"])))
    return out


def attacker_role(
    attack: str, endpoint: str, certs: Path, workdir: Path, seconds: float, mbit: float, link_mbit: float = 0.0
) -> None:
    """inspector-1, genuine certificate, attacking for `seconds` at up to `mbit` Mbit/s of what it
    sends (0: as fast as it can; a radio link caps a real attacker); prints what it sent."""
    import zenoh

    from explorer.acl import size_filters
    from explorer.channels import Keys
    from explorer.transport import connect_retry, open_session
    from schema import codec
    from schema.messages import Ack

    keys = Keys(MISSION)
    sent = 0
    # what the Explorer's router drops itself (Zenoh's low_pass_filter, explorer.acl.size_filters):
    # puts on the ack key above the ack's bound never reach the handover node to be counted there
    ack_limit = next(f["size_limit"] for f in size_filters() if "put" in f["messages"])
    over_filter = 0
    too_big = 0  # kinds of oversized message that cannot cross the attacker's shaped link
    sent_bytes = 0
    t_start = [0.0]

    def pace(n_bytes: int) -> None:
        """Hold the attack to `mbit` (each message costs at least OVERHEAD bytes on a link)."""
        nonlocal sent_bytes
        sent_bytes += max(n_bytes, OVERHEAD_BYTES)
        if mbit > 0:
            ahead = sent_bytes * 8 / (mbit * 1e6) - (time.monotonic() - t_start[0])
            if ahead > 0:
                time.sleep(ahead)

    with open_session(
        mode="peer", connect=[endpoint], tls=_tls(certs, "inspector-1"), extra_json5=connect_retry()
    ) as session:
        time.sleep(1.0)  # the link is up
        (workdir / "attacking").touch()
        t_start[0] = time.monotonic()
        end = time.monotonic() + seconds
        ack_key = keys.ack("explorer-1", "inspector-1")
        if attack == "oversized":
            pub = session.declare_publisher(ack_key, congestion_control=zenoh.CongestionControl.BLOCK)
            # smallest first: a capped attacker gets every kind over its bound through before the MB ones
            messages = sorted(_hostile_messages(), key=lambda m: len(m[1]))
            if link_mbit > 0:
                # On a shaped hop a put that cannot leave within Zenoh's BLOCK wait closes the link
                # and is lost with it: such a message cannot reach the Explorer over this link at all.
                fits = [m for m in messages if len(m[1]) * 8 / (link_mbit * 1e6) < LINK_BLOCK_WAIT_S]
                too_big = len(messages) - len(fits)
                messages = fits
            while time.monotonic() < end:
                for _, blob in messages:
                    if time.monotonic() >= end:
                        break
                    pub.put(blob)
                    sent += 1
                    over_filter += len(blob) > ack_limit
                    pace(len(blob))
                time.sleep(0.5)
            pub.undeclare()
        elif attack == "ack_flood":
            pub = session.declare_publisher(ack_key, congestion_control=zenoh.CongestionControl.BLOCK)
            msg = Ack(inspector_id="inspector-1", mission_id=MISSION, bundle_version=1, complete=True)
            while time.monotonic() < end:
                blob = codec.encode(msg, mission_id=MISSION, sender="inspector-1", seq=sent + 1, stamp_ns=1)
                pub.put(blob)
                sent += 1
                pace(len(blob))
            pub.undeclare()
        elif attack == "query_flood":
            hashes = json.loads((workdir / "hashes.json").read_text()) + [f"{i:064x}" for i in range(16)]
            while time.monotonic() < end:
                for reply in session.get(keys.chunk("explorer-1", hashes[sent % len(hashes)]), timeout=1.0):
                    del reply
                sent += 1
                pace(0)
        elif attack == "flap":
            while time.monotonic() < end:
                token = session.liveliness().declare_token(keys.alive("inspector-1", "inspector"))
                token.undeclare()
                sent += 2
                pace(0)
                pace(0)
        else:
            raise SystemExit(f"unknown attack {attack}")
        # Zenoh drops what is still queued when a session closes: the bench says when all that
        # was put has crossed the attacker's link (run_once, `Network.wait_drained`)
        (workdir / "attack_done").touch()
        _wait(workdir / "close", 300)
    report = {"attack": attack, "sent": sent, "dropped_by_router": over_filter, "too_big_for_link": too_big}
    print(json.dumps(report), flush=True)


# --- the bench ----------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Network:
    """Where the roles run and how they reach the Explorer: loopback (`chain` None), or a
    deploy/netns chain attacker (host 0) - Explorer (host 1) - honest Inspector (host 2),
    hop 0 the attacker's and hop 1 the honest Inspector's radio."""

    ATTACKER, EXPLORER, INSPECTOR = 0, 1, 2

    def __init__(self, chain=None, link_mbit: float = 0.0):
        self.chain = chain
        self.link_mbit = link_mbit

    def explorer_addresses(self) -> list[str]:
        """The Explorer's addresses the Inspectors dial (its certificate must name them)."""
        if self.chain is None:
            return []
        return [self.chain.hops[0].down.address, self.chain.hops[1].up.address]

    def endpoints(self, port: int) -> tuple[str, str, str]:
        """(the Explorer's listen, the attacker's connect, the honest Inspector's connect)."""
        if self.chain is None:
            return (f"tls/localhost:{port}",) * 3
        attacker_to, inspector_to = self.explorer_addresses()
        return f"tls/0.0.0.0:{port}", f"tls/{attacker_to}:{port}", f"tls/{inspector_to}:{port}"

    def shape(self, attacker_mbit: float) -> None:
        """The honest hop at the radio's rate; the attacker's at its cap, or unshaped for 0."""
        if self.chain is None:
            return
        self.chain.set_rate(f"{self.link_mbit:g}mbit", hop=1)
        for end in (self.chain.hops[0].up, self.chain.hops[0].down):
            subprocess.run(["ip", "netns", "exec", end.netns, "tc", "qdisc", "del", "dev", end.dev, "root"],
                           capture_output=True)  # fmt: skip
        if attacker_mbit > 0:
            self.chain.set_rate(f"{attacker_mbit:g}mbit", hop=0)

    def attacker_bytes(self) -> int | None:
        """Bytes the Explorer's end of the attacker's hop has accepted so far (None: loopback)."""
        return None if self.chain is None else self.chain.accepted_bytes(0, "inspector")

    def honest_bytes(self) -> int | None:
        """Bytes the honest Inspector's end of its hop has accepted so far (None: loopback)."""
        return None if self.chain is None else self.chain.accepted_bytes(1, "inspector")

    def wait_drained(self, quiet_s: float = 3.0, idle_bytes: int = 4096, timeout_s: float = 240.0) -> None:
        """Until the attacker's hop has carried at most `idle_bytes` towards the Explorer in
        `quiet_s` (Zenoh's keep-alives go on; the qdisc drops what overflows its queue, and
        TCP's retransmission after a drop can leave the hop idle for a second); on loopback a
        second."""
        if self.chain is None:
            time.sleep(1.0)
            return
        deadline, last = time.monotonic() + timeout_s, -(10**12)
        while time.monotonic() < deadline:
            now = self.attacker_bytes()
            if now - last <= idle_bytes:
                return
            last = now
            time.sleep(quiet_s)
        raise TimeoutError(f"the attacker's hop still carried data after {timeout_s} s")

    def attacker_pacing(self, attack: str, attacker_mbit: float) -> float:
        """The rate the attacker holds itself to. On loopback, its cap. On a radio hop the qdisc
        holds it, except that oversized messages (several MB each) wait for the link like any
        sender that wants them delivered: unpaced, they queue behind each other for longer than
        Zenoh blocks a put, and Zenoh drops what is queued (over half of them on a 4 Mbit/s
        hop), so "sent" would overstate what ever reached the Explorer."""
        if self.chain is None or attack == "oversized":
            return attacker_mbit
        return 0.0

    def role(self, host: int, *args: str) -> subprocess.Popen:
        cmd = [sys.executable, __file__, "role", *args]
        if self.chain is not None:
            return self.chain.popen(host, cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)


def _last_json(proc: subprocess.Popen, timeout: float) -> dict:
    out, _ = proc.communicate(timeout=timeout)
    lines = [line for line in out.splitlines() if line.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"role exited {proc.returncode} with {out[-2000:]!r}")
    return json.loads(lines[-1])


def _last_json_after(attacker: subprocess.Popen, close: Path, net: Network) -> dict:
    """The attacker's report, once what it put has crossed its link (`Network.wait_drained`),
    then a second for the Explorer to decode and count what crossed last."""
    net.wait_drained()
    close.touch()
    report = _last_json(attacker, timeout=60)
    time.sleep(1.0)
    return report


def _wait(path: Path, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path} did not appear in {timeout} s")
        time.sleep(0.05)


def run_once(
    certs: Path, attack: str | None, seconds: float, tiles: int, mbit: float = 0.0, net: Network | None = None
) -> dict:
    """One Explorer, one honest Inspector and, unless `attack` is None, one attacker."""
    net = net or Network()
    net.shape(mbit)
    honest_bytes0, attacker_bytes0 = net.honest_bytes(), net.attacker_bytes()
    with tempfile.TemporaryDirectory(prefix="abuse-") as tmp:
        workdir = Path(tmp)
        listen, attacker_to, inspector_to = net.endpoints(_free_port())
        explorer = net.role(net.EXPLORER, "explorer", listen, str(certs), str(workdir), str(tiles))
        try:
            _wait(workdir / "ready", 120)
            attacker = None
            if attack is not None:
                pacing = str(net.attacker_pacing(attack, mbit))
                attacker = net.role(
                    net.ATTACKER,
                    "attacker",
                    attack,
                    attacker_to,
                    str(certs),
                    str(workdir),
                    str(seconds),
                    pacing,
                    str(mbit if net.chain is not None else 0.0),
                )
                _wait(workdir / "attacking", 60)
                time.sleep(min(1.0, seconds / 4))  # the attack is under way before the honest one starts
            honest = _last_json(net.role(net.INSPECTOR, "inspector", inspector_to, str(certs), str(workdir)), 180)
            if honest_bytes0 is not None:  # what crossed the honest Inspector's radio
                honest["link_bytes"] = net.honest_bytes() - honest_bytes0
            attacked = None
            if attacker is not None:
                _wait(workdir / "attack_done", seconds + 120)
                attacked = _last_json_after(attacker, workdir / "close", net)
                if attacker_bytes0 is not None:  # what crossed the attacker's link to the Explorer
                    attacked["link_bytes"] = net.attacker_bytes() - attacker_bytes0
        finally:
            (workdir / "stop").touch()
        explorer_out = _last_json(explorer, timeout=60)
    return {"attack": attack, "explorer": explorer_out, "honest": honest, "attacker": attacked}


def make_certs(out: Path, explorer_addresses: list[str] = ()) -> Path:
    """The mission's certificates; the Explorer's also names `explorer_addresses` (IPs)."""
    certs = out / "mission"
    sans = [a for address in explorer_addresses for a in ("--san", f"IP:{address}")]
    subprocess.run(
        [str(ROOT / "deploy" / "tls" / "make-certs"), str(certs), "--inspector", "inspector-1", "--inspector",
         "inspector-2", *sans],
        check=True,
        capture_output=True,
    )  # fmt: skip
    return certs


def _counted(attack: str, ex: dict, base: dict) -> int:
    """What the Explorer counted of one attack run's hostile messages (`base`: an undisturbed run)."""
    errors = ex["errors"]
    if attack == "oversized":
        return sum(errors.values())
    if attack == "ack_flood":
        return errors.get("ack_rate_limited", 0) + ex["received"] - base["received"]
    if attack == "query_flood":
        return errors.get("chunk_rate_limited", 0) + errors.get("unknown_chunk", 0) + ex["sent"] - base["sent"]
    # flap: every change is an event or a refusal; the honest token's one change aside
    return ex["presence_events"] - base["presence_events"] + errors.get("presence_rate_limited", 0)


def summarise(baselines: list[dict], runs: list[dict]) -> dict:
    """The figures of one attack, repeated, against the undisturbed runs: the honest Inspector's
    time as the ratio of the medians (one run is at the mercy of a 0.5 s session-open stall,
    docs/security.md), each run's own ratio beside it; peak RSS as the worst attacked run over the
    worst undisturbed one; messages summed over the runs."""
    base_s = float(np.median([b["honest"]["seconds"] for b in baselines]))
    base = baselines[0]["explorer"]
    errors: dict[str, int] = {}
    for r in runs:
        for k, v in r["explorer"]["errors"].items():
            errors[k] = errors.get(k, 0) + v
    completed = {r["honest"]["completed"] for r in runs}
    return {
        "attack": runs[0]["attack"],
        "runs": len(runs),
        "dropped_by_router": sum(r["attacker"].get("dropped_by_router", 0) for r in runs),
        "kinds_too_big_for_link": max(r["attacker"].get("too_big_for_link", 0) for r in runs),
        "honest_completed": completed.pop() if len(completed) == 1 else None,
        "honest_seconds_median": float(np.median([r["honest"]["seconds"] for r in runs])),
        "honest_time_ratio": float(np.median([r["honest"]["seconds"] for r in runs])) / base_s,
        "honest_time_ratio_each": [r["honest"]["seconds"] / base_s for r in runs],
        "honest_open_s_each": [r["honest"]["open_s"] for r in runs],
        "explorer_peak_rss_ratio": max(r["explorer"]["peak_rss_mb"] for r in runs)
        / max(b["explorer"]["peak_rss_mb"] for b in baselines),
        "explorer_peak_rss_mb": max(r["explorer"]["peak_rss_mb"] for r in runs),
        "explorer_cpu_ratio": float(np.median([r["explorer"]["cpu_s"] for r in runs]))
        / max(float(np.median([b["explorer"]["cpu_s"] for b in baselines])), 1e-3),
        "sent": sum(r["attacker"]["sent"] for r in runs),
        "counted": sum(_counted(r["attack"], r["explorer"], base) for r in runs),
        "errors": errors,
    }


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "role":
        role, *args = argv[1:]
        if role == "explorer":
            explorer_role(args[0], Path(args[1]), Path(args[2]), int(args[3]))
        elif role == "inspector":
            inspector_role(args[0], Path(args[1]), Path(args[2]))
        elif role == "attacker":
            attacker_role(
                args[0], args[1], Path(args[2]), Path(args[3]), float(args[4]), float(args[5]), float(args[6])
            )
        return 0
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=6.0, help="how long each attack lasts")
    parser.add_argument("--tiles", type=int, default=60, help="map tiles of the bundle the honest Inspector fetches")
    parser.add_argument("--attacks", default=",".join(ATTACKS))
    parser.add_argument(
        "--attacker-mbit",
        default="4,0",
        help="the attacker's rate caps, Mbit/s, one table each (4: a breadcrumb radio hop; 0: as fast as loopback allows)",
    )
    parser.add_argument(
        "--repeat", type=int, default=5, help="runs of each attack and of the undisturbed handover (medians compared)"
    )
    parser.add_argument(
        "--link",
        choices=("loopback", "radio"),
        default="loopback",
        help="loopback: every role on this host's loopback; radio (root): each Inspector on its own shaped veth hop",
    )
    parser.add_argument(
        "--link-mbit", type=float, default=4.0, help="the honest Inspector's radio, Mbit/s (--link radio)"
    )
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    results.add_arguments(parser)
    args = parser.parse_args(argv)
    run = results.start("abuse", variant=None if args.link == "loopback" else f"radio-{args.link_mbit:g}mbit")
    with tempfile.TemporaryDirectory(prefix="abuse-certs-") as tmp, contextlib.ExitStack() as stack:
        net = Network()
        if args.link == "radio":
            sys.path.insert(0, str(ROOT / "deploy" / "netns"))
            import chain as chainctl

            ok, why = chainctl.available()
            if not ok:
                raise SystemExit(f"--link radio: {why}")
            net = Network(stack.enter_context(chainctl.Chain(["attacker", "explorer", "inspector"])), args.link_mbit)
        certs = make_certs(Path(tmp), net.explorer_addresses())
        caps = [float(m) for m in args.attacker_mbit.split(",")]
        attacks = args.attacks.split(",")
        baselines: list[dict] = []
        attacked: dict[tuple[float, str], list[dict]] = {(m, a): [] for m in caps for a in attacks}
        for _ in range(args.repeat):  # interleaved: a change of the machine's load hits every row alike
            baselines.append(run_once(certs, None, args.seconds, args.tiles, net=net))
            for mbit, attack in attacked:
                attacked[mbit, attack].append(run_once(certs, attack, args.seconds, args.tiles, mbit, net))
        tables = {m: [summarise(baselines, attacked[m, a]) for a in attacks] for m in caps}
    honest_s = [b["honest"]["seconds"] for b in baselines]
    print(
        f"undisturbed ({args.repeat} runs): honest Inspector median {np.median(honest_s):.2f} s "
        f"({min(honest_s):.2f}-{max(honest_s):.2f}), Explorer peak RSS "
        f"{max(b['explorer']['peak_rss_mb'] for b in baselines):.0f} MB"
    )
    for mbit, rows in tables.items():
        print(f"attacker {'uncapped (loopback)' if mbit == 0 else f'at {mbit:g} Mbit/s'}:")
        print(
            f"{'attack':<12} {'honest':>7} {'time x':>7} {'each run':>16} {'RSS x':>6} {'CPU x':>6} {'sent':>8} {'counted':>8} {'router':>7}  reasons"
        )
        for r in rows:
            reasons = ", ".join(f"{k} {v}" for k, v in sorted(r["errors"].items()))
            print(
                f"{r['attack']:<12} {str(r['honest_completed']):>7} {r['honest_time_ratio']:7.2f} "
                f"{min(r['honest_time_ratio_each']):7.2f}-{max(r['honest_time_ratio_each']):<8.2f} "
                f"{r['explorer_peak_rss_ratio']:6.2f} {r['explorer_cpu_ratio']:6.2f} {r['sent']:8d} {r['counted']:8d} "
                f"{r['dropped_by_router']:7d}  {reasons}"
            )
    figures = {
        "link": args.link,
        "link_mbit": args.link_mbit if args.link == "radio" else None,
        "seconds": args.seconds,
        "tiles": args.tiles,
        "repeat": args.repeat,
        "baselines": baselines,
        "attacks": {str(m): rows for m, rows in tables.items()},
    }
    if args.out is not None:
        args.out.write_text(json.dumps(figures, indent=1))
    print(f"saved {run.save(figures, directory=args.results)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
