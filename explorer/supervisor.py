"""One supervisor for the processes of a mission on one machine: `explorer serve` (the three
Explorer nodes, restarted on a crash) and the main job (`explorer demo`: `explorer serve` and an
Inspector) start, watch and stop their OS processes the same way.

- A child gets SIGTERM when its supervisor dies, even by SIGKILL (Linux `prctl`), so no node
  outlives it (start children from a thread that lives as long as the supervisor: the signal
  follows the thread that forked, the main thread in every caller here).
- Children stop in reverse start order: SIGINT (each node's clean shutdown: checkpoint, last
  samples out), SIGKILL after `stop_timeout_s`.
- A router that cannot come up fails at once with a one-line `SupervisorError` (its endpoint
  taken, the process exited, nothing listening after a stated time) instead of leaving its
  clients waiting forever.

Only process and socket plumbing: what a mission waits for (stats, acks) is its caller's.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

log = logging.getLogger(__name__)


class SupervisorError(ConnectionError):
    """The processes cannot run here (endpoint taken, router never came up, a child kept
    crashing). The message says what to do."""

    hint = ""


def _die_with(parent_pid: int) -> Callable[[], None]:
    """What a child runs before exec: SIGTERM when the supervisor dies, even by SIGKILL."""
    import ctypes

    def arm() -> None:
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent_pid:  # the supervisor died between fork and prctl: nobody would signal
            os._exit(128 + signal.SIGTERM)

    return arm


def _host_port(endpoint: str) -> tuple[str, str, int]:
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    return proto, host.strip("[]"), int(port)


def check_endpoint_free(endpoint: str) -> None:
    """Raise SupervisorError if something already listens on a router's endpoint (another
    serve, another program): the router would fail and its clients wait forever."""
    proto, host, port = _host_port(endpoint)
    kind = socket.SOCK_DGRAM if proto in ("udp", "quic") else socket.SOCK_STREAM
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, kind) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a TIME_WAIT remnant is not "taken"
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise SupervisorError(
                f"cannot listen on {endpoint}: {exc.strerror or exc} (another `explorer serve`, or another "
                "program, holds the port): stop it or choose another --endpoint"
            ) from exc


def wait_for_router(
    endpoint: str,
    router: subprocess.Popen,
    timeout_s: float,
    what: str = "the handover node",
    stopping: Callable[[], bool] = lambda: False,
    poll_s: float = 0.2,
) -> bool:
    """Until the router accepts TCP on `endpoint` (tcp/ and tls/; other protocols are not
    probed). Raises SupervisorError when `router` (the process that runs it) exits first or
    after `timeout_s`; returns False if `stopping()` turned true meanwhile, True once it is up."""
    proto, host, port = _host_port(endpoint)
    if host in ("0.0.0.0", "::"):
        host = "127.0.0.1" if host == "0.0.0.0" else "::1"
    deadline = time.monotonic() + timeout_s
    while not stopping():
        if router.poll() is not None:
            raise SupervisorError(
                f"{what} exited with {router.returncode} before its router on {endpoint} came up (see its log)"
            )
        if proto not in ("tcp", "tls"):
            return True
        try:
            with socket.create_connection((host, port), timeout=1.0):
                return True
        except OSError:
            if time.monotonic() > deadline:
                raise SupervisorError(
                    f"no router on {endpoint} after {timeout_s:.0f} s: {what} is still starting or stuck"
                ) from None
            time.sleep(poll_s)
    return False


@dataclass
class Child:
    """One supervised process. `log`: stdout and stderr go to this file (None: inherited),
    opened with `log_mode` ("w" truncates, "a" appends: a process started again on the same log);
    `max_restarts`: how often `Supervisor.restart` may start it again after it died; `env`:
    variables set over this process's own environment (None: it inherits it unchanged)."""

    name: str
    cmd: list[str]
    log: Path | None = None
    max_restarts: int = 0
    cwd: Path | None = None
    env: dict[str, str] | None = None
    log_mode: str = "w"
    proc: subprocess.Popen | None = None
    restarts: int = 0
    _log_file: IO | None = field(default=None, repr=False)

    def spawn(self) -> subprocess.Popen:
        if self.log is not None and self._log_file is None:
            self._log_file = self.log.open(self.log_mode)  # a file, not a pipe: nobody reads a pipe while it runs
        out = self._log_file if self._log_file is not None else None
        self.proc = subprocess.Popen(
            self.cmd,
            cwd=self.cwd,
            env={**os.environ, **self.env} if self.env else None,
            stdout=out,
            stderr=subprocess.STDOUT if out else None,
            preexec_fn=_die_with(os.getpid()) if sys.platform.startswith("linux") else None,
        )
        return self.proc

    @property
    def returncode(self) -> int | None:
        """None while it runs (or was never started)."""
        return None if self.proc is None else self.proc.poll()

    def stop(self, timeout_s: float) -> None:
        """SIGINT, then SIGKILL after `timeout_s`; closes its log."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.0f s of SIGINT: killing it", self.name, timeout_s)
                self.proc.kill()
                self.proc.wait(timeout=10)
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None


class Supervisor:
    """Children started in order, stopped in reverse on exit (also on an exception), one after
    the other: a child is gone before the one started before it gets its SIGINT (the clients
    before their router).

    `handle_signals`: SIGINT and SIGTERM to this process set `stopping` (the caller's loop ends
    and everything stops cleanly) instead of raising KeyboardInterrupt; the previous handlers
    come back on exit."""

    def __init__(self, stop_timeout_s: float = 20.0, handle_signals: bool = False):
        self.children: dict[str, Child] = {}
        self.stop_timeout_s = stop_timeout_s
        self.stopping = False
        self._handle_signals = handle_signals
        self._previous: dict[int, object] = {}

    def __enter__(self) -> Supervisor:
        if self._handle_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, lambda *_: setattr(self, "stopping", True))
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def start(
        self,
        name: str,
        cmd: list[str],
        log: Path | None = None,
        max_restarts: int = 0,
        cwd: Path | None = None,
        env: dict[str, str] | None = None,
    ) -> subprocess.Popen:
        """Start `cmd` as `name` (`Child` says what the arguments mean). A name started before
        must have exited: it is started anew (its restart count from 0, its log appended), and
        keeps its place in the stop order."""
        log_mode = "w"
        if name in self.children:
            old = self.children[name]
            if old.returncode is None and old.proc is not None:
                raise ValueError(f"{name} is still running (pid {old.proc.pid}): stop it before starting it again")
            old.stop(self.stop_timeout_s)  # closes its log
            log_mode = "a"
        child = self.children[name] = Child(name, list(cmd), log, max_restarts, cwd, dict(env or {}), log_mode)
        return child.spawn()

    def proc(self, name: str) -> subprocess.Popen:
        proc = self.children[name].proc
        assert proc is not None
        return proc

    def returncode(self, name: str) -> int | None:
        return self.children[name].returncode

    def died(self, may_finish: tuple[str, ...] = ()) -> list[str]:
        """Children that exited when they should not have: with a non-zero code, or at all
        unless named in `may_finish` (e.g. perceive, whose replay ends)."""
        out = []
        for name, child in self.children.items():
            code = child.returncode
            if code is not None and (code != 0 or name not in may_finish):
                out.append(name)
        return out

    def restart(self, name: str) -> bool:
        """Start a dead child again (on its state); False once it used up its restarts."""
        child = self.children[name]
        if child.restarts >= child.max_restarts:
            return False
        child.restarts += 1
        log.warning(
            "%s exited with %s: starting it again on its state (restart %d of %d)",
            name,
            child.returncode,
            child.restarts,
            child.max_restarts,
        )
        child.spawn()
        return True

    def stop(self, name: str) -> int | None:
        """Stop one child (SIGINT, then SIGKILL); its exit code."""
        child = self.children[name]
        child.stop(self.stop_timeout_s)
        return child.returncode

    def stop_all(self) -> None:
        for name in reversed(list(self.children)):
            self.children[name].stop(self.stop_timeout_s)
