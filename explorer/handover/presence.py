"""Which Inspectors the Explorer counts as live, from their liveliness tokens
(`persephone/<mission>/alive/<inspector>/inspector`, declared by `InspectorReceiver`).

An Inspector is live from its token's first appearance until `reassign_after_s` after the token
went away (a dropped link, a killed process: the router deletes the token when the session's
transport closes or its lease expires); a token that comes back within that time keeps it live
without a gap, so a short outage moves no area. Behind breadcrumb relays no token reaches the
Explorer (a token lives only while a path does); there an Inspector's ack, carried back by the
relays (docs/relay.md), is its presence: `heard` counts it live for `heard_live_s` after the
last ack that came in. Pure bookkeeping over an injectable monotonic
clock; the handover node feeds it liveliness samples (`on_sample`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from explorer.handover.budget import Budgets
from explorer.transport import NodeStats, parse_key

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PresenceEvent:
    """`what`: 'seen' (token appeared), 'gone' (token deleted), 'heard' (an ack came in from an
    Inspector not live before), 'dropped' (gone for reassign_after_s, or heard_live_s after its
    last ack: no longer live); `at_s`: the clock's reading (monotonic seconds)."""

    at_s: float
    inspector_id: str
    what: str


class InspectorPresence:
    """Thread-safe: liveliness callbacks run on Zenoh's threads, `live()` on the node's loop."""

    def __init__(
        self,
        reassign_after_s: float,
        clock: Callable[[], float] = time.monotonic,
        stats: NodeStats | None = None,
        heard_live_s: float | None = None,
        budgets: Budgets | None = None,
        events_kept: int = 256,
    ):
        """`heard_live_s`: how long an Inspector known only by its acks stays live after the
        last one (None: `reassign_after_s`).
        `budgets`: the "presence" budget per Inspector (explorer/handover/budget.py): a token
        that flaps faster still counts (the state stays true) but its changes beyond the budget
        are neither logged nor recorded, counted `presence_rate_limited`; None: no budget.
        `events_kept`: the newest presence events kept for the status."""
        if reassign_after_s < 0:
            raise ValueError(f"reassign_after_s must be >= 0, got {reassign_after_s}")
        self.reassign_after_s = float(reassign_after_s)
        self.heard_live_s = float(reassign_after_s if heard_live_s is None else heard_live_s)
        self._heard_at: dict[str, float] = {}  # last ack of an Inspector without a token
        self.clock = clock
        self.stats = stats or NodeStats("handover")
        self._present: set[str] = set()
        self._gone_at: dict[str, float] = {}  # token deleted at; live until + reassign_after_s
        self.budgets = budgets
        self.events: deque[PresenceEvent] = deque(maxlen=events_kept)
        self._lock = threading.Lock()

    def assume(self, inspector_ids: Iterable[str]) -> None:
        """Count these ids as live as if their tokens had just gone (a restarted handover node
        and the Inspectors of its last bundle): each stays live for reassign_after_s unless
        its token shows meanwhile, so a restart alone moves no area."""
        now = self.clock()
        with self._lock:
            for i in inspector_ids:
                if i not in self._present:
                    self._gone_at.setdefault(i, now)

    def seen(self, inspector_id: str) -> None:
        with self._lock:
            if inspector_id not in self._present:
                self._present.add(inspector_id)
                self._gone_at.pop(inspector_id, None)
                self._heard_at.pop(inspector_id, None)
                if self._recorded(inspector_id):
                    self.events.append(PresenceEvent(self.clock(), inspector_id, "seen"))
                    log.info("Inspector %s is alive", inspector_id)

    def heard(self, inspector_id: str) -> bool:
        """An ack of this Inspector arrived (directly, or forwarded by relays). Returns whether
        that made it live (it was not before): a new version is then due."""
        with self._lock:
            now = self.clock()
            if inspector_id in self._present:
                return False  # its token governs: an ack adds nothing
            was_live = inspector_id in self._gone_at or inspector_id in self._heard_at
            self._heard_at[inspector_id] = now
            if not was_live:
                self.events.append(PresenceEvent(now, inspector_id, "heard"))
                log.info("Inspector %s is alive: its ack came in (no liveliness token reaches here)", inspector_id)
            return not was_live

    def gone(self, inspector_id: str) -> None:
        with self._lock:
            if inspector_id in self._present:
                self._present.discard(inspector_id)
                self._heard_at.pop(inspector_id, None)
                self._gone_at[inspector_id] = self.clock()
                if self._recorded(inspector_id):
                    self.events.append(PresenceEvent(self.clock(), inspector_id, "gone"))
                    log.warning(
                        "Inspector %s's liveliness is gone: its areas move to the others in %.1f s unless it comes back",
                        inspector_id,
                        self.reassign_after_s,
                    )

    def _recorded(self, inspector_id: str) -> bool:
        """Whether a change of `inspector_id`'s token is within its budget (logged, kept)."""
        if self.budgets is None or self.budgets.allow("presence", inspector_id):
            return True
        self.stats.count_error("presence_rate_limited")
        return False

    def live(self) -> list[str]:
        """Sorted ids live now; records (once) each id dropped since the last call."""
        now = self.clock()
        with self._lock:
            for i, at in sorted(self._gone_at.items()):
                if now - at >= self.reassign_after_s:
                    del self._gone_at[i]
                    if i not in self._heard_at:
                        self.events.append(PresenceEvent(now, i, "dropped"))
                        log.warning("Inspector %s gone for %.1f s: no longer live", i, now - at)
            for i, at in sorted(self._heard_at.items()):
                if now - at >= self.heard_live_s:
                    del self._heard_at[i]
                    if i not in self._present and i not in self._gone_at:
                        self.events.append(PresenceEvent(now, i, "dropped"))
                        log.warning("Inspector %s: no token and no ack for %.1f s: no longer live", i, now - at)
            return sorted(self._present | set(self._gone_at) | set(self._heard_at))

    def seconds_to_next_drop(self) -> float | None:
        """Until the next id stops being live without news (None: no id is waiting)."""
        now = self.clock()
        with self._lock:
            due = [at + self.reassign_after_s - now for at in self._gone_at.values()]
            due += [at + self.heard_live_s - now for at in self._heard_at.values()]
            return max(0.0, min(due)) if due else None

    def on_sample(self, sample) -> bool:
        """A liveliness sample on `.../alive/<id>/inspector`: PUT = seen, DELETE = gone. The id
        is the key's (`parse_key`), which the router's ACL proves (rule `presence-<CN>`).
        Returns whether it was an Inspector's token; anything else is counted and ignored."""
        import zenoh

        try:
            key = parse_key(str(sample.key_expr))
        except ValueError:
            key = None
        if key is None or key.kind != "alive" or key.node != "inspector" or not key.robot:
            self.stats.count_error("bad_presence_key")
            log.warning("ignored a liveliness token on %s: not an Inspector's", sample.key_expr)
            return False
        if sample.kind == zenoh.SampleKind.DELETE:
            self.gone(key.robot)
        else:
            self.seen(key.robot)
        return True

    def summary(self) -> dict:
        """For the node's stats: the ids live now and the presence events so far (seconds since
        the first event, so two stats replies can be compared)."""
        live = self.live()
        with self._lock:
            t0 = self.events[0].at_s if self.events else 0.0
            return {
                "live": live,
                "present": sorted(self._present),
                "events": [
                    {"at_s": round(e.at_s - t0, 3), "inspector": e.inspector_id, "what": e.what}
                    for e in list(self.events)[-50:]
                ],
            }
