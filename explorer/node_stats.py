"""A node's counters and its counted receiving: every payload a Persephone process takes off a
channel is decoded here, its claimed identities checked against its key (the row's identity rule,
`channels.claim_mismatch`), and counted; a fault is logged and counted, never raised, so a
hostile or broken message never stops the node.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from explorer.channels import claim_mismatch, parse_key
from schema import codec
from schema.errors import SchemaError
from schema.messages import Message

log = logging.getLogger(__name__)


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
                "node": self.node,
                "received": self.received,
                "sent": self.sent,
                "bytes_in": self.bytes_in,
                "bytes_out": self.bytes_out,
                "errors": dict(self.errors),
                "max_lag_s": self.max_lag_s,
            }


def decode_counted(
    payload: bytes, expected: type[Message] | None, stats: NodeStats, key: str | None = None
) -> codec.Decoded | None:
    """Decode one received payload; on any schema fault log it, count it under the error's
    type name and return None, so a hostile or broken message never stops the node.

    With `key` (the sample's key expression), the identities the payload claims must be the
    ones the key names (`claim_mismatch`, the checks of `IDENTITY_RULES`): a message that
    claims another identity is logged, counted under the check's reason and dropped too."""
    try:
        decoded = codec.decode(payload, expected_kind=expected)
    except SchemaError as exc:
        stats.count_error(type(exc).__name__)
        log.warning("%s: dropped a message: %s: %s", stats.node, type(exc).__name__, exc)
        return None
    if key is not None:
        mismatch = claim_mismatch(key, decoded)
        if mismatch is not None:
            stats.count_error(mismatch[0])
            log.warning("%s: dropped a message on %s: %s: %s", stats.node, key, *mismatch)
            return None
    lag = time.time() - decoded.envelope.stamp_ns * 1e-9
    stats.count_in(len(payload), lag_s=max(lag, 0.0))
    return decoded


def read_stats(reply_sample, stats: NodeStats | None = None) -> dict[str, Any] | None:
    """A stats reply (`Keys.stats`) -> its counters, or None (logged, counted in `stats` when
    given) when it is not JSON or names another robot or node than its key."""
    key = str(reply_sample.key_expr)
    try:
        parsed = parse_key(key)
        body = json.loads(reply_sample.payload.to_bytes())
        if parsed.kind != "stats" or not isinstance(body, dict):
            raise ValueError(f"{key} is not a stats key or the reply is not a JSON object")
    except ValueError as exc:
        if stats is not None:
            stats.count_error("bad_stats_reply")
        log.warning("dropped a stats reply: %s", exc)
        return None
    if (body.get("robot"), body.get("node")) != (parsed.robot, parsed.node):
        if stats is not None:
            stats.count_error("stats_name_mismatch")
        log.warning("dropped a stats reply on %s: it names robot %r node %r", key, body.get("robot"), body.get("node"))
        return None
    return body
