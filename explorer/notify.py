"""systemd's readiness protocol (sd_notify) in the standard library: a unit of `Type=notify`
(deploy/systemd/) counts its service as started only once the process sends `READY=1` to the
datagram socket named in `$NOTIFY_SOCKET`; `STATUS=...` is the line `systemctl status` shows and
`STOPPING=1` says a clean shutdown began. Without `$NOTIFY_SOCKET` (a shell, a test, a
container) every call does nothing, so the node code calls it unconditionally.

`$NOTIFY_SOCKET` is a filesystem path (`/run/systemd/notify`) or, starting with `@`, a name in
Linux's abstract socket namespace (the `@` stands for the leading NUL byte). A send that fails
(socket gone, systemd restarting) is logged once and never stops the node: readiness is advice
to the service manager, the node's work goes on either way.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger(__name__)

NOTIFY_SOCKET = "NOTIFY_SOCKET"


def _address(value: str) -> str | bytes:
    """The AF_UNIX address `$NOTIFY_SOCKET` names: `@name` = abstract namespace (a NUL byte first)."""
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    return value


def notify(*fields: str, environ: dict[str, str] | None = None) -> bool:
    """Send `fields` (e.g. "READY=1", "STATUS=router up") as one datagram, newline-separated, to
    `$NOTIFY_SOCKET`. Returns True if it was sent, False when there is no socket to send to or
    the send failed (logged at warning). `environ`: where to read the variable (os.environ)."""
    value = (os.environ if environ is None else environ).get(NOTIFY_SOCKET, "")
    if not value or not fields:
        return False
    if not (value.startswith("/") or value.startswith("@")):
        log.warning("ignoring %s=%r: neither a path nor an @abstract name", NOTIFY_SOCKET, value)
        return False
    message = "\n".join(fields).encode()
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.sendto(message, _address(value))
    except OSError as exc:
        log.warning("could not notify the service manager on %s: %s", value, exc)
        return False
    return True


def ready(status: str | None = None) -> bool:
    """`READY=1` (with a `STATUS=` line when given): the node's Zenoh session is up."""
    return notify("READY=1", *([f"STATUS={status}"] if status else []))


def status(text: str) -> bool:
    """`STATUS=text`: what `systemctl status` shows for the service."""
    return notify(f"STATUS={text}")


def stopping(status: str | None = None) -> bool:
    """`STOPPING=1`: a clean shutdown began (systemd then waits for the exit, not for a timeout)."""
    return notify("STOPPING=1", *([f"STATUS={status}"] if status else []))
