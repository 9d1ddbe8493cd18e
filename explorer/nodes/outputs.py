"""What a node core hands its shell to send: typed, named by the channel (`explorer.channels`
row name), never encoded. The shell encodes a `Put` with the node's envelope (mission, sender,
the given seq, its stamp) and puts it on that channel's publisher; an `Ask` is a query on that
channel, its key fields in `fields`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from schema.messages import Message


@dataclass(frozen=True)
class Put:
    """`message` to put on channel `channel`, its envelope's seq `seq`."""

    channel: str
    message: Message
    seq: int


@dataclass(frozen=True)
class Ask:
    """A query on channel `channel` with these key fields (e.g. `seq` of `scan_archive`) and
    this payload (e.g. the tile names asked of `map_tiles`)."""

    channel: str
    fields: dict[str, Any] = field(default_factory=dict)
    payload: bytes = b""


Output = Put | Ask
