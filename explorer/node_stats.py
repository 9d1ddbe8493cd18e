"""A node's counters and its counted receiving: every payload a Persephone process takes off a
channel is decoded here, its claimed identities checked against its key (the row's identity rule,
`channels.claim_mismatch`), and counted; a fault is logged and counted, never raised, so a
hostile or broken message never stops the node.
"""

from __future__ import annotations

import json
import logging
import time
from typing import Any

from pydantic import ValidationError

from explorer import channels
from explorer.channels import claim_mismatch, parse_key
from explorer.status import NodeStats, Status, parse_status
from schema import codec
from schema.errors import SchemaError
from schema.messages import Message

log = logging.getLogger(__name__)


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
    """A stats reply (`Keys.stats`) -> its counters: `stats_body` of its key and payload."""
    return stats_body(str(reply_sample.key_expr), reply_sample.payload.to_bytes(), stats)


def stats_body(key: str, payload: bytes, stats: NodeStats | None = None) -> dict[str, Any] | None:
    """A stats reply's payload on `key` -> its counters, or None (logged, counted in `stats`
    when given) when it is not JSON or names another robot or node than its key."""
    try:
        parsed = parse_key(key)
        body = json.loads(payload)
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


def query_status(session, keys, robot: str, node: str, timeout_s: float | None = None, stats=None) -> Status | None:
    """Ask `node` of `robot` for its status (the `stats` channel); None when it does not answer
    (down, restarting, the router away) or its reply is not a valid status of that node (logged,
    counted in `stats`, a `node_stats.NodeStats`, when given)."""
    try:
        replies = list(
            channels.get(session, channels.channel("stats"), keys, timeout_s=timeout_s, robot=robot, node=node)
        )
    except Exception as exc:  # noqa: BLE001 - the router is restarting: no answer this time
        log.debug("no status from %s/%s: %s", robot, node, exc)
        return None
    for reply in replies:
        if reply.ok is None or (body := read_stats(reply.ok, stats)) is None:
            continue
        try:
            return parse_status(body)
        except ValidationError as exc:
            if stats is not None:
                stats.count_error("bad_status")
            log.warning("dropped a status reply of %s/%s: %s", robot, node, exc.errors()[:3])
    return None
