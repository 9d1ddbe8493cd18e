"""Zenoh at the edge: one place for session flags, key expressions and safe decoding.

Every process opens its own session with `open_session(...)`. Shared memory is off by default:
between two machines it does nothing, and on one host it would hide what crosses the link.
Keys live under `persephone/<mission>/...` (docs/architecture.md lists them).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Literal

from schema import codec
from schema.errors import SchemaError
from schema.messages import Message

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]


def zenoh_config(
    mode: Mode = "peer",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    shared_memory: bool = False,
    multicast_scouting: bool = False,
    extra_json5: dict[str, Any] | None = None,
):
    """A `zenoh.Config` with the flags every Persephone process shares.

    Multicast scouting is off unless asked for: in a mine the endpoints are known and explicit
    `connect`/`listen` keeps two robots from discovering unrelated sessions."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(connect or []))
    conf.insert_json5("listen/endpoints", json.dumps(listen or []))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(shared_memory))
    # Advanced publishers' caches (late-joining Inspectors get the latest bundle) need timestamps.
    conf.insert_json5("timestamping/enabled", json.dumps(True))
    for key, value in (extra_json5 or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def open_session(**kwargs: Any):
    import zenoh

    return zenoh.open(zenoh_config(**kwargs))


@dataclass(frozen=True)
class Keys:
    """Key expressions of one mission."""

    mission: str

    def _k(self, *parts: str) -> str:
        for p in parts:
            if not p or any(c in p for c in "/*$?#"):
                raise ValueError(f"key part {p!r} must be non-empty and free of / * $ ? #")
        return "/".join(("persephone", self.mission, *parts))

    def cloud(self, robot: str) -> str:
        return self._k(robot, "cloud")

    def odometry(self, robot: str) -> str:
        return self._k(robot, "odom")

    def map(self, robot: str) -> str:
        return self._k(robot, "map")

    def scene_graph(self, robot: str) -> str:
        return self._k(robot, "scene_graph")

    def bundle(self) -> str:
        return self._k("handover", "bundle")

    def chunk(self, content_hash: str) -> str:
        return self._k("handover", "chunk", content_hash)

    def chunks(self) -> str:
        return self._k("handover", "chunk") + "/*"

    def ack(self, inspector: str) -> str:
        return self._k("handover", "ack", inspector)

    def acks(self) -> str:
        return self._k("handover", "ack") + "/*"

    def stats(self, robot: str, node: str) -> str:
        return self._k(robot, "stats", node)

    def alive(self, robot: str, node: str) -> str:
        return self._k("alive", robot, node)

    def alive_all(self) -> str:
        return self._k("alive") + "/**"


@dataclass
class NodeStats:
    """Counters a node logs and serves on its stats key. Thread-safe: zenoh callbacks run on
    zenoh's threads."""

    node: str
    received: int = 0
    sent: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    max_lag_s: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def count_in(self, n_bytes: int, lag_s: float | None = None) -> None:
        with self._lock:
            self.received += 1
            self.bytes_in += n_bytes
            if lag_s is not None:
                self.max_lag_s = max(self.max_lag_s, lag_s)

    def count_out(self, n_bytes: int) -> None:
        with self._lock:
            self.sent += 1
            self.bytes_out += n_bytes

    def count_error(self, reason: str) -> None:
        with self._lock:
            self.errors[reason] = self.errors.get(reason, 0) + 1

    def as_dict(self) -> dict[str, Any]:
        with self._lock:
            return {
                "node": self.node, "received": self.received, "sent": self.sent, "bytes_in": self.bytes_in,
                "bytes_out": self.bytes_out, "errors": dict(self.errors), "max_lag_s": self.max_lag_s,
            }


def decode_counted(payload: bytes, expected: type[Message] | None, stats: NodeStats) -> codec.Decoded | None:
    """Decode one received payload; on any schema fault log it, count it under the error's
    type name and return None, so a hostile or broken message never stops the node."""
    try:
        decoded = codec.decode(payload, expected_kind=expected)
    except SchemaError as exc:
        stats.count_error(type(exc).__name__)
        log.warning("%s: dropped a message: %s: %s", stats.node, type(exc).__name__, exc)
        return None
    lag = time.time() - decoded.envelope.stamp_ns * 1e-9
    stats.count_in(len(payload), lag_s=max(lag, 0.0))
    return decoded
