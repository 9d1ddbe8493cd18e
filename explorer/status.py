"""Typed status of each Persephone process, as its stats queryable answers (`Keys.stats`, the
`stats` channel) and as the supervisors decide on it.

A node's reply on the wire is a JSON object; its field names are the contract (tools, tests
and bench/ read them), so these models only validate what is there: each names the fields
something decides on, extra fields are kept (a node may add optional counters).
`node_stats.query_status(session, keys, robot, node)` asks and validates with `parse_status`;
`explorer serve`, the main job (`explorer demo`) and perceive's linger decide on the typed
fields, never on dict lookups. Pure: no channel, no session.

Typed on the writing side too: `NodeStats` counts `ProcessStatus`'s own fields (`COUNTERS`), a
node core's `status()` returns its model (`MapStatus`, `HandoverStatus`, `PerceiveStatus`),
which the stats queryable serves and the node writes to `<state>/stats/<node>.json` as it stops;
`read_status_file` reads such a file back into its model.
"""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, Field

log = logging.getLogger(__name__)


class ProcessStatus(BaseModel):
    """What every process counts (`NodeStats`, below, counts these very fields) and whose reply it is."""

    model_config = ConfigDict(extra="allow")

    node: str
    robot: str | None = None  # the robot (or Inspector) whose key the reply came on
    received: int = 0
    sent: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    errors: dict[str, int] = Field(default_factory=dict)
    max_lag_s: float = 0.0

    def as_wire(self) -> dict[str, Any]:
        """The JSON object a stats reply carries (extra counters included)."""
        return self.model_dump(mode="json")


# The counters `NodeStats` keeps: ProcessStatus's fields but whose reply it is.
COUNTERS = tuple(name for name in ProcessStatus.model_fields if name not in ("node", "robot"))
S = TypeVar("S", bound=ProcessStatus)


class NodeStats:
    """The live counters a process logs and serves on its stats key: `ProcessStatus`'s fields
    (`node`, `received`, `errors`, ...; read them as attributes), counted thread-safely (zenoh
    callbacks run on zenoh's threads). `status(Model, **progress)` is the typed status."""

    def __init__(self, node: str):
        self._lock = threading.Lock()
        self._counts = ProcessStatus(node=node)

    def __getattr__(self, name: str) -> Any:
        if name in COUNTERS or name == "node":
            return getattr(self._counts, name)
        raise AttributeError(name)

    def count_in(self, n_bytes: int, lag_s: float | None = None) -> None:
        with self._lock:
            self._counts.received += 1
            self._counts.bytes_in += n_bytes
            if lag_s is not None:
                self._counts.max_lag_s = max(self._counts.max_lag_s, lag_s)

    def count_out(self, n_bytes: int) -> None:
        with self._lock:
            self._counts.sent += 1
            self._counts.bytes_out += n_bytes

    def count_error(self, reason: str) -> None:
        with self._lock:
            self._counts.errors[reason] = self._counts.errors.get(reason, 0) + 1

    def as_dict(self) -> dict[str, Any]:
        """`node` and the counters, as JSON."""
        with self._lock:
            return self._counts.model_dump(include={"node", *COUNTERS})

    def status(self, model: type[S] = ProcessStatus, **fields: Any) -> S:
        """The counters with a node's own fields (`robot`, progress) as its typed status."""
        return model.model_validate({**self.as_dict(), **fields})

    def __repr__(self) -> str:
        return f"NodeStats({self.as_dict()})"


# The error perceive counts when its replay stopped at damaged input; `explorer serve` exits 2 on it.
INPUT_DAMAGED = "input_damaged"


class PerceiveStatus(ProcessStatus):
    policy: str = "every_frame"  # "live" or "every_frame"
    segmented: int = 0
    geometry_only: int = 0
    not_segmented: dict[str, int] = Field(default_factory=dict)
    dropped: dict[str, int] = Field(default_factory=dict)
    buffered: int = 0  # frames in the input buffer
    waiting: int = 0  # scans waiting, in order, behind a keyframe being segmented
    latency_to_put: dict[str, Any] = Field(default_factory=dict)
    segment_s: dict[str, Any] = Field(default_factory=dict)  # one keyframe's See + Locate, p50/p95/max s


class MapStatus(ProcessStatus):
    """The map node. `frames`: scans integrated; `published_at_frame`: `frames` at the last
    publish; `pending`: scans waiting on a gap; `last_seq` / `last_stamp_ns`: the last scan dealt
    with (-1: none)."""

    frames: int
    graph_version: int
    published_at_frame: int
    last_seq: int = -1
    last_stamp_ns: int = -1
    pending: int = 0
    inbox: int = 0  # messages waiting in the inbox (clouds bounded by nodes.map_inbox_scans)
    boxes: int = 0
    scans_lost: int = 0
    seen_seq: int = -1
    map_points: int = 0
    map_tiles: int = 0
    checkpoint_saves: int = 0
    checkpoint_bytes: int = 0
    tiles_sent: int = 0
    stage_ms: dict[str, Any] = Field(default_factory=dict)  # per pipeline stage, its time summary
    latency: dict[str, Any] = Field(default_factory=dict)  # arrival at perceive -> integrated, s
    latency_labelled: dict[str, Any] = Field(default_factory=dict)  # ... of labelled keyframes only
    latency_geometry: dict[str, Any] = Field(default_factory=dict)  # ... of geometry-only scans only
    scan_seconds: dict[str, Any] = Field(default_factory=dict)  # Track + geometry map per scan, s
    relocalise: dict[str, Any] = Field(default_factory=dict)  # re-localisation counts

    def all_published(self) -> bool:
        """Every scan integrated so far is in the last published map, and none waits on a gap."""
        return self.frames > 0 and self.published_at_frame == self.frames and not self.pending

    def has_dealt_with(self, last_seq: int, last_stamp_ns: int) -> bool:
        """The scan (`last_seq`, `last_stamp_ns`) is integrated or refused, nothing waiting on a gap."""
        return self.last_stamp_ns >= last_stamp_ns or (self.last_seq == last_seq and not self.pending)


class PresenceSummary(BaseModel):
    model_config = ConfigDict(extra="allow")

    live: list[str] = Field(default_factory=list)
    present: list[str] = Field(default_factory=list)
    events: list[dict[str, Any]] = Field(default_factory=list)


class HandoverStatus(ProcessStatus):
    """The handover node. `bundle_version`: the last published (0: none yet); `graph_seq`: the
    map node's graph version it last took; `acked`: Inspector id -> bundle version it holds."""

    bundle_version: int
    graph_seq: int = -1
    acked: dict[str, int] = Field(default_factory=dict)
    inspectors: PresenceSummary = Field(default_factory=PresenceSummary)
    chunks: int = 0
    tiles_encoded: int = 0
    tiles_reused: int = 0
    tiles_wanted: int = 0
    assignments: dict[str, list[int]] = Field(default_factory=dict)

    def bundle_for(self, mapper: MapStatus) -> bool:
        """A bundle is out and it is built from the map node's last graph."""
        return self.bundle_version > 0 and self.graph_seq >= mapper.graph_version


class InspectorStatus(ProcessStatus):
    """The Inspector (`inspector listen`): its stats reply and its `inspector_stats.json`.
    `fetched`: chunks that crossed the link; `completed_version`: the last bundle held whole."""

    fetched: int = 0
    completed_version: int = 0
    planned_versions: list[int] = Field(default_factory=list)
    assigned_areas: list[int] | None = None
    planned_areas: list[int] = Field(default_factory=list)
    ros2: dict[str, Any] | None = None  # the ROS 2 outputs' counters, absent when they are off

    def as_wire(self) -> dict[str, Any]:
        body = super().as_wire()
        if body.get("ros2") is None:
            body.pop("ros2", None)
        return body


class RelayStatus(ProcessStatus):
    """A breadcrumb relay (`explorer relay`): its stats reply and STORE/stats/relay.json.
    Versions and counts are of this relay's store; bytes are chunk payload bytes (the
    `MapChunk` messages), not what the link carried around them."""

    bundle_version: int = 0  # the newest signed version kept (0: none yet)
    kept_versions: list[int] = Field(default_factory=list)
    chunks_held: int = 0
    store_bytes: int = 0
    max_store_bytes: int = 0
    wanted: int = 0  # chunks of the kept versions not held yet (fetched while upstream is up)
    complete: bool = False  # every chunk of the newest version is held
    chunks_fetched: int = 0
    bytes_fetched: int = 0
    chunks_served: int = 0
    bytes_served: int = 0
    bundles_kept: int = 0
    bundles_republished: int = 0
    evicted: int = 0
    acks: dict[str, int] = Field(default_factory=dict)  # newest ack held per Inspector: its bundle version
    acks_forwarded: int = 0
    hops_up: int = 0  # times a neighbour session (upstream or downstream) came up


Status = PerceiveStatus | MapStatus | HandoverStatus | InspectorStatus | RelayStatus | ProcessStatus
STATUS_MODELS: dict[str, type[ProcessStatus]] = {
    "perceive": PerceiveStatus,
    "map": MapStatus,
    "handover": HandoverStatus,
    "inspector": InspectorStatus,
    "relay": RelayStatus,
}


def parse_status(body: dict[str, Any]) -> Status:
    """A stats JSON object -> its process's model (by its `node`; ProcessStatus for a node
    without one). ValidationError when a field something decides on is missing or mistyped."""
    model = STATUS_MODELS.get(str(body.get("node")), ProcessStatus)
    return model.model_validate(body)


def read_status_file(path: Path) -> Status | None:
    """A node's final counters (`<state>/stats/<node>.json`, written as it stops) as its typed
    status; None when the file is missing, not JSON or not a valid status (logged)."""
    try:
        return parse_status(json.loads(path.read_text()))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:  # ValidationError is a ValueError
        log.warning("unreadable final status %s: %s", path, exc)
        return None
