"""Waits with a deadline for the tests and their role processes: a poll of the condition itself,
never a fixed sleep standing in for "long enough" (docs/reliability.md, "The suite")."""

from __future__ import annotations

import socket
import subprocess
import time
from collections.abc import Callable, Iterable
from typing import TypeVar

T = TypeVar("T")


def wait_until(predicate: Callable[[], T], timeout_s: float, what: str, poll_s: float = 0.05) -> T:
    """The predicate's first truthy value, polled every `poll_s` until `timeout_s` seconds have
    passed; AssertionError naming `what` (and the last value) when it never came."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what} (last: {value!r})")
        time.sleep(poll_s)


def wait_matched(entities: Iterable, timeout_s: float, what: str) -> None:
    """Until every Zenoh publisher or querier in `entities` has at least one matching
    subscriber or queryable: the other side's declarations have reached this session, so what
    it sends now is routed to them, not dropped for want of a route."""
    pending = list(entities)
    wait_until(lambda: all(e.matching_status.matching for e in pending), timeout_s, what)


class NotifySocket:
    """A datagram socket as systemd's: `name` for NOTIFY_SOCKET, `messages` received so far."""

    def __init__(self, name: str):
        self.name = name
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(b"\0" + name[1:].encode() if name.startswith("@") else name)
        self.messages: list[str] = []

    def wait_for(self, field: str, proc: subprocess.Popen, timeout_s: float) -> float:
        """Until a message holds the line `field`; its arrival time. Fails if `proc` exits first."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert proc.poll() is None, f"exited with {proc.returncode} before {field}"
            self.sock.settimeout(0.5)
            try:
                message = self.sock.recv(4096).decode()
            except TimeoutError:
                continue
            self.messages.append(message)
            if field in message.split("\n"):
                return time.monotonic()
        raise AssertionError(f"no {field} within {timeout_s:.0f} s; got {self.messages}")

    def drain(self) -> list[str]:
        self.sock.settimeout(0.2)
        try:
            while True:
                self.messages.append(self.sock.recv(4096).decode())
        except TimeoutError:
            return self.messages

    def close(self) -> None:
        self.sock.close()
