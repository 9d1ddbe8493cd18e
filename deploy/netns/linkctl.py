#!/usr/bin/env python3
"""Two hosts on one machine, joined by a link you can break: network namespaces `explorer` and
`inspector` (suffixed, so parallel runs do not collide) joined by a veth pair.

Faults (the kernel here has no netem, BRIEF section 6):
* packet loss per direction: nftables `numgen random mod 100 < P drop` on the receiver's input
  hook, with TSO/GSO/GRO off so a "packet" is a real MTU-sized frame;
* bandwidth cap: `tc qdisc ... tbf` on both veth ends;
* outages: the link set down for N seconds, optionally on a repeating schedule.
Counters: nftables counts the bytes each side *accepted* (after the drop rule) — what really
crossed the link — and the veth statistics what each side transmitted.

As a library (tests): `with TwoHostLink() as link: link.set_loss(20, 20); link.popen("explorer", [...])`.
By hand (root): `linkctl.py up`, `linkctl.py loss 20 20`, `linkctl.py rate 2mbit`,
`linkctl.py outage 15`, `linkctl.py exec explorer -- CMD...`, `linkctl.py down`.
Everything is removed on exit, even when a test fails; `linkctl.py down` removes leftovers.
"""

from __future__ import annotations

import argparse
import atexit
import os
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

PREFIX = "pers"


def _run(*cmd: str, check: bool = True, input_text: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(list(cmd), check=check, capture_output=True, text=True, input=input_text)


def available() -> tuple[bool, str]:
    """Whether this process may build namespaces, and if not, why (for a clear pytest skip)."""
    if os.geteuid() != 0:
        return False, "network namespaces need root"
    for tool in ("ip", "nft", "tc", "ethtool"):
        if shutil.which(tool) is None:
            return False, f"`{tool}` is not installed (apt-get install iproute2 nftables ethtool)"
    probe = f"{PREFIX}probe{os.getpid()}"
    made = _run("ip", "netns", "add", probe, check=False)
    if made.returncode != 0:
        return False, f"cannot create a network namespace: {made.stderr.strip()}"
    _run("ip", "netns", "del", probe, check=False)
    return True, ""


@dataclass
class Side:
    role: str  # "explorer" or "inspector"
    netns: str
    dev: str
    address: str


@dataclass
class TwoHostLink:
    subnet: str = "10.231.{n}.{host}"
    tag: str = field(default_factory=lambda: f"{os.getpid() % 100000}")
    _outage_thread: threading.Thread | None = None
    _stop: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        n = int(self.tag) % 250 + 1
        self.explorer = Side("explorer", f"{PREFIX}-exp-{self.tag}", f"vexp{self.tag}", self.subnet.format(n=n, host=1))
        self.inspector = Side("inspector", f"{PREFIX}-ins-{self.tag}", f"vins{self.tag}", self.subnet.format(n=n, host=2))
        self._up = False

    # -- life cycle -------------------------------------------------------------------------
    def __enter__(self) -> TwoHostLink:
        atexit.register(self.down)  # also on an interpreter exit that skips __exit__
        self.up()
        return self

    def __exit__(self, *exc) -> None:
        self.down()

    def side(self, role: str) -> Side:
        return {"explorer": self.explorer, "inspector": self.inspector}[role]

    def up(self) -> None:
        a, b = self.explorer, self.inspector
        try:
            for s in (a, b):
                _run("ip", "netns", "add", s.netns)
                _run("ip", "-n", s.netns, "link", "set", "lo", "up")
            _run("ip", "link", "add", a.dev, "netns", a.netns, "type", "veth", "peer", "name", b.dev, "netns", b.netns)
            for s in (a, b):
                _run("ip", "-n", s.netns, "addr", "add", f"{s.address}/24", "dev", s.dev)
                _run("ip", "-n", s.netns, "link", "set", s.dev, "up")
                # Offloads off: loss and rate then act on real frames, not 64 KB super-packets.
                _run("ip", "netns", "exec", s.netns, "ethtool", "-K", s.dev, "tso", "off", "gso", "off", "gro", "off", check=False)
                self._nft(s, drop_pct=0)
            self._up = True
        except BaseException:
            self.down()
            raise

    def down(self) -> None:
        self._stop.set()
        if self._outage_thread is not None:
            self._outage_thread.join(timeout=5)
        for s in (self.explorer, self.inspector):
            pids = _run("ip", "netns", "pids", s.netns, check=False).stdout.split()
            for pid in pids:
                _run("kill", "-9", pid, check=False)
            _run("ip", "netns", "del", s.netns, check=False)
        self._up = False

    # -- faults -------------------------------------------------------------------------------
    def _nft(self, side: Side, drop_pct: int) -> None:
        """(Re)write the side's input chain: drop P% of frames arriving from the peer, then
        count the bytes accepted."""
        drop = f'iifname "{side.dev}" numgen random mod 100 < {drop_pct} drop' if drop_pct > 0 else ""
        rules = f"""table inet linkfault {{
  counter accepted {{ }}
  chain input {{
    type filter hook input priority 0; policy accept;
    {drop}
    iifname "{side.dev}" counter name "accepted"
  }}
}}
"""
        _run("ip", "netns", "exec", side.netns, "nft", "delete", "table", "inet", "linkfault", check=False)
        _run("ip", "netns", "exec", side.netns, "nft", "-f", "-", input_text=rules)

    def set_loss(self, to_inspector_pct: int, to_explorer_pct: int) -> None:
        """Drop that share of frames in each direction (applied at the receiving side)."""
        for pct in (to_inspector_pct, to_explorer_pct):
            if not 0 <= pct < 100:
                raise ValueError(f"loss must be in [0, 100), got {pct}")
        self._nft(self.inspector, to_inspector_pct)
        self._nft(self.explorer, to_explorer_pct)

    def set_rate(self, rate: str = "2mbit", burst: str = "32kbit", latency: str = "400ms") -> None:
        """Token-bucket cap on what each side transmits."""
        for s in (self.explorer, self.inspector):
            _run("ip", "netns", "exec", s.netns, "tc", "qdisc", "replace", "dev", s.dev, "root", "tbf", "rate", rate, "burst", burst, "latency", latency)

    def set_link(self, up: bool) -> None:
        for s in (self.explorer, self.inspector):
            _run("ip", "-n", s.netns, "link", "set", s.dev, "up" if up else "down")
        if up:  # addresses survive a down/up; routes are re-added by the kernel
            time.sleep(0.2)

    def outage(self, seconds: float) -> None:
        self.set_link(False)
        time.sleep(seconds)
        self.set_link(True)

    def schedule_outages(self, start_s: float, every_s: float, duration_s: float, count: int) -> list[tuple[float, float]]:
        """In the background: after `start_s`, `count` outages of `duration_s`, one every
        `every_s` (start to start). Returns the list it fills with (down, up) monotonic times."""
        log: list[tuple[float, float]] = []

        def worker() -> None:
            t0 = time.monotonic()
            for i in range(count):
                if self._stop.wait(max(0.0, t0 + start_s + i * every_s - time.monotonic())):
                    return
                down = time.monotonic()
                self.set_link(False)
                self._stop.wait(duration_s)
                self.set_link(True)
                log.append((down, time.monotonic()))

        self._outage_thread = threading.Thread(target=worker, daemon=True)
        self._outage_thread.start()
        return log

    def wait_outages(self, timeout: float | None = None) -> None:
        if self._outage_thread is not None:
            self._outage_thread.join(timeout)

    # -- processes and counters -----------------------------------------------------------------
    def popen(self, role: str, cmd: list[str], **kwargs) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", self.side(role).netns, *cmd], **kwargs)

    def accepted_bytes(self, role: str) -> int:
        """Bytes this side accepted from the link (after the loss rule)."""
        out = _run("ip", "netns", "exec", self.side(role).netns, "nft", "list", "counter", "inet", "linkfault", "accepted").stdout
        return int(out.split("bytes")[1].split()[0])

    def tx_bytes(self, role: str) -> int:
        s = self.side(role)
        return int(_run("ip", "netns", "exec", s.netns, "cat", f"/sys/class/net/{s.dev}/statistics/tx_bytes").stdout)


def _cleanup_stale() -> int:
    names = [line.split()[0] for line in _run("ip", "netns", "list", check=False).stdout.splitlines() if line.startswith(PREFIX)]
    for name in names:
        _run("ip", "netns", "del", name, check=False)
    return len(names)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="two-host link harness (root)")
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser("up")
    sub.add_parser("down")
    p = sub.add_parser("loss")
    p.add_argument("to_inspector", type=int)
    p.add_argument("to_explorer", type=int)
    p = sub.add_parser("rate")
    p.add_argument("rate")
    p = sub.add_parser("outage")
    p.add_argument("seconds", type=float)
    p = sub.add_parser("exec")
    p.add_argument("role", choices=["explorer", "inspector"])
    p.add_argument("command", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    link = TwoHostLink(tag="0")  # by hand: one fixed pair, pers-exp-0 / pers-ins-0
    if args.cmd == "up":
        link.up()
        print(f"explorer {link.explorer.netns} {link.explorer.address}; inspector {link.inspector.netns} {link.inspector.address}")
    elif args.cmd == "down":
        print(f"removed {_cleanup_stale()} namespaces")
    elif args.cmd == "loss":
        link.set_loss(args.to_inspector, args.to_explorer)
    elif args.cmd == "rate":
        link.set_rate(args.rate)
    elif args.cmd == "outage":
        link.outage(args.seconds)
    elif args.cmd == "exec":
        command = args.command[1:] if args.command[:1] == ["--"] else args.command
        return subprocess.call(["ip", "netns", "exec", link.side(args.role).netns, *command])
    return 0


if __name__ == "__main__":
    sys.exit(main())
