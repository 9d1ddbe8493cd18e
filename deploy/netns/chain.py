#!/usr/bin/env python3
"""A chain of hosts on one machine, Explorer - relay 1 - ... - Inspector, each hop a veth pair
between two network namespaces that you can degrade and cut on a schedule (docs/relay.md).
There is no IP routing across a relay: each hop is its own /24, so a path from end to end
exists only through the relays' Zenoh routers, and only while every hop on it is up.

Faults per hop (the kernel here has no netem, BRIEF section 6; as linkctl.py):
* loss: nftables `numgen random mod 100 < P drop` on each receiving end, TSO/GSO/GRO off;
* rate: `tc ... tbf` on both ends;
* up/down: `ip link set` on both ends, by hand or on a `Schedule` of windows per hop.
Counters per hop and direction: nftables counts the bytes each end accepted from the hop
(after the loss rule: what really crossed), the veth statistics what each end transmitted.

Schedules: `disjoint_windows` (one hop up at a time, in chain order: no end-to-end path ever
exists at one moment) and `random_schedule` (seeded: hops come and go independently).

As a library: `with Chain(["explorer", "relay1", "relay2", "inspector"]) as chain: ...`;
by hand (root): `chain.py up 4`, `chain.py exec 1 -- CMD`, `chain.py down`.
"""

from __future__ import annotations

import argparse
import atexit
import os
import random
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from linkctl import PREFIX, _run, available  # noqa: E402,F401 (available: re-exported for tests)


@dataclass(frozen=True)
class End:
    netns: str
    dev: str
    address: str


@dataclass(frozen=True)
class Hop:
    """Hop k joins host k (`up`, towards the Explorer) and host k+1 (`down`)."""

    index: int
    up: End
    down: End


@dataclass(frozen=True)
class Window:
    """Hop `hop` is up from `start_s` to `end_s` (seconds after the schedule starts)."""

    hop: int
    start_s: float
    end_s: float


def disjoint_windows(hops: int, window_s: float, gap_s: float = 1.0, back: bool = True, start_s: float = 0.0):
    """Each hop up for `window_s` in turn, Explorer side first, with `gap_s` of all hops down
    between windows, so no two hops are ever up together; with `back`, then the hops again in
    reverse order (what carries an ack from the Inspector to the Explorer)."""
    order = list(range(hops)) + (list(range(hops - 2, -1, -1)) if back else [])
    t, windows = start_s, []
    for hop in order:
        windows.append(Window(hop, t, t + window_s))
        t += window_s + gap_s
    return windows


def random_schedule(hops: int, duration_s: float, seed: int, mean_up_s: float = 10.0, mean_down_s: float = 10.0):
    """Every hop alternates up and down independently, exponential durations (seeded), from a
    random phase; end-to-end paths come and go."""
    rng = random.Random(seed)
    windows = []
    for hop in range(hops):
        t = rng.expovariate(1.0 / mean_down_s) if rng.random() < 0.5 else 0.0
        while t < duration_s:
            up = rng.expovariate(1.0 / mean_up_s)
            windows.append(Window(hop, t, min(duration_s, t + up)))
            t += up + rng.expovariate(1.0 / mean_down_s)
    return sorted(windows, key=lambda w: (w.start_s, w.hop))


def end_to_end_time(windows: list[Window], hops: int, step_s: float = 0.05) -> float:
    """Seconds during which every hop is up at once (0 for `disjoint_windows`)."""
    if not windows:
        return 0.0
    end = max(w.end_s for w in windows)
    total, t = 0.0, 0.0
    while t < end:
        if all(any(w.hop == h and w.start_s <= t < w.end_s for w in windows) for h in range(hops)):
            total += step_s
        t += step_s
    return total


@dataclass
class Chain:
    roles: list[str]
    tag: str = field(default_factory=lambda: f"{os.getpid() % 100000}")
    subnet: str = "10.{a}.{b}.{host}"
    events: list[tuple[float, int, bool]] = field(default_factory=list)  # (monotonic, hop, up)

    def __post_init__(self) -> None:
        if len(self.roles) < 2:
            raise ValueError("a chain needs at least two hosts")
        self.netns = [f"{PREFIX}-c{self.tag}-{i}" for i in range(len(self.roles))]
        base = int(self.tag) % 200
        self.hops: list[Hop] = []
        for k in range(len(self.roles) - 1):
            a, b = 233 + (base + k) // 250 % 20, (base * 7 + k) % 250 + 1
            self.hops.append(
                Hop(
                    k,
                    End(self.netns[k], f"c{self.tag}h{k}u", self.subnet.format(a=a, b=b, host=1)),
                    End(self.netns[k + 1], f"c{self.tag}h{k}d", self.subnet.format(a=a, b=b, host=2)),
                )
            )
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- life cycle -------------------------------------------------------------------------
    def __enter__(self) -> Chain:
        atexit.register(self.down)
        self.up()
        return self

    def __exit__(self, *exc) -> None:
        self.down()

    def up(self) -> None:
        try:
            for ns in self.netns:
                _run("ip", "netns", "add", ns)
                _run("ip", "-n", ns, "link", "set", "lo", "up")
            for hop in self.hops:
                _run("ip", "link", "add", hop.up.dev, "netns", hop.up.netns, "type", "veth", "peer", "name",
                     hop.down.dev, "netns", hop.down.netns)  # fmt: skip
                for end in (hop.up, hop.down):
                    _run("ip", "-n", end.netns, "addr", "add", f"{end.address}/24", "dev", end.dev)
                    _run("ip", "-n", end.netns, "link", "set", end.dev, "up")
                    _run("ip", "netns", "exec", end.netns, "ethtool", "-K", end.dev, "tso", "off", "gso", "off",
                         "gro", "off", check=False)  # fmt: skip
            self._losses = {h.index: 0 for h in self.hops}
            for ns in self.netns:
                self._nft(ns)
        except BaseException:
            self.down()
            raise

    def down(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for ns in self.netns:
            for pid in _run("ip", "netns", "pids", ns, check=False).stdout.split():
                _run("kill", "-9", pid, check=False)
            _run("ip", "netns", "del", ns, check=False)

    # -- addresses ----------------------------------------------------------------------------
    def upstream_address(self, host: int) -> str:
        """Where host `host` reaches its upstream neighbour (host - 1)."""
        return self.hops[host - 1].up.address

    def listen_address(self, host: int) -> str:
        """Host `host`'s address on its downstream hop (host + 1 connects to it)."""
        return self.hops[host].up.address

    # -- faults -------------------------------------------------------------------------------
    def _ends(self, ns: str) -> list[End]:
        return [e for h in self.hops for e in (h.up, h.down) if e.netns == ns]

    def _nft(self, ns: str) -> None:
        """(Re)write the host's input chain: per hop end, drop the hop's share of frames, then
        count what it accepted."""
        counters, rules = [], []
        for end in self._ends(ns):
            hop = next(h for h in self.hops if end in (h.up, h.down))
            pct = self._losses[hop.index]
            counters.append(f"  counter acc_{end.dev} {{ }}")
            if pct:
                rules.append(f'    iifname "{end.dev}" numgen random mod 100 < {pct} drop')
            rules.append(f'    iifname "{end.dev}" counter name "acc_{end.dev}"')
        text = "\n".join(
            ["table inet chainfault {", *counters, "  chain input {",
             "    type filter hook input priority 0; policy accept;", *rules, "  }", "}", ""]
        )  # fmt: skip
        _run("ip", "netns", "exec", ns, "nft", "delete", "table", "inet", "chainfault", check=False)
        _run("ip", "netns", "exec", ns, "nft", "-f", "-", input_text=text)

    def set_loss(self, pct: int, hop: int | None = None) -> None:
        """Drop `pct` % of frames in both directions of `hop` (every hop for None)."""
        if not 0 <= pct < 100:
            raise ValueError(f"loss must be in [0, 100), got {pct}")
        for h in self.hops if hop is None else [self.hops[hop]]:
            self._losses[h.index] = pct
        for ns in self.netns:
            self._nft(ns)

    def set_rate(self, rate: str = "4mbit", hop: int | None = None, burst: str = "32kbit", latency: str = "400ms"):
        for h in self.hops if hop is None else [self.hops[hop]]:
            for end in (h.up, h.down):
                _run("ip", "netns", "exec", end.netns, "tc", "qdisc", "replace", "dev", end.dev, "root", "tbf",
                     "rate", rate, "burst", burst, "latency", latency)  # fmt: skip

    def set_hop(self, hop: int, up: bool) -> None:
        h = self.hops[hop]
        for end in (h.up, h.down):
            _run("ip", "-n", end.netns, "link", "set", end.dev, "up" if up else "down")
        self.events.append((time.monotonic(), hop, up))

    def all_down(self) -> None:
        for h in self.hops:
            self.set_hop(h.index, False)

    def run_schedule(self, windows: list[Window]) -> threading.Thread:
        """In the background from now: every hop down, then each up during its windows. The
        thread ends after the last window; `events` records what was done when."""
        self.all_down()
        t0 = time.monotonic()
        changes = sorted([(w.start_s, w.hop, True) for w in windows] + [(w.end_s, w.hop, False) for w in windows])

        def worker() -> None:
            for at, hop, up in changes:
                if self._stop.wait(max(0.0, t0 + at - time.monotonic())):
                    return
                self.set_hop(hop, up)

        self._thread = threading.Thread(target=worker, daemon=True)
        self._thread.start()
        return self._thread

    # -- processes and counters -----------------------------------------------------------------
    def popen(self, host: int, cmd: list[str], **kwargs) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", self.netns[host], *cmd], **kwargs)

    def accepted_bytes(self, hop: int, towards: str) -> int:
        """Bytes that crossed `hop` towards the Inspector (`towards="inspector"`: accepted by its
        downstream end) or towards the Explorer."""
        h = self.hops[hop]
        end = h.down if towards == "inspector" else h.up
        out = _run("ip", "netns", "exec", end.netns, "nft", "list", "counter", "inet", "chainfault",
                   f"acc_{end.dev}").stdout  # fmt: skip
        return int(out.split("bytes")[1].split()[0])

    def tx_bytes(self, hop: int, towards: str) -> int:
        h = self.hops[hop]
        end = h.up if towards == "inspector" else h.down
        path = f"/sys/class/net/{end.dev}/statistics/tx_bytes"
        return int(_run("ip", "netns", "exec", end.netns, "cat", path).stdout)


def _cleanup_stale() -> int:
    names = [
        line.split()[0]
        for line in _run("ip", "netns", "list", check=False).stdout.splitlines()
        if line.startswith(f"{PREFIX}-c")
    ]
    for name in names:
        _run("ip", "netns", "del", name, check=False)
    return len(names)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="chain-of-hosts harness (root)")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("up")
    p.add_argument("hosts", type=int)
    sub.add_parser("down")
    p = sub.add_parser("exec")
    p.add_argument("host", type=int)
    p.add_argument("command", nargs=argparse.REMAINDER)
    p = sub.add_parser("hop")
    p.add_argument("hosts", type=int)
    p.add_argument("hop", type=int)
    p.add_argument("state", choices=["up", "down"])
    args = parser.parse_args(argv)
    if args.cmd == "down":
        print(f"removed {_cleanup_stale()} namespaces")
        return 0
    if args.cmd == "exec":
        command = args.command[1:] if args.command[:1] == ["--"] else args.command
        return subprocess.call(["ip", "netns", "exec", f"{PREFIX}-c0-{args.host}", *command])
    chain = Chain([f"host{i}" for i in range(args.hosts)], tag="0")
    if args.cmd == "up":
        chain.up()
        for h in chain.hops:
            print(f"hop {h.index}: {h.up.netns} {h.up.address} <-> {h.down.netns} {h.down.address}")
    elif args.cmd == "hop":
        chain.set_hop(args.hop, args.state == "up")
    return 0


if __name__ == "__main__":
    sys.exit(main())
