"""Per-identity budgets (issue 20 part 2): token buckets keyed by who asks and what for.

An admitted Inspector is trusted with its own keys only; within them it may still flood: acks
on its ack key, liveliness changes of its token, queries for chunks. Each such action spends a
token from the bucket of (action, identity); an empty bucket refuses the action cheaply,
before anything is decoded or served, and the refusal is counted by action. Buckets refill at
`rate_per_s` up to `burst`, so an honest peer (an ack per version and one every few seconds, a
token that comes and goes with the link, each chunk asked for once or twice) never meets the
limit, and a flood costs the Explorer one dictionary lookup per message.

The identity is what the key names and the router's access control proves (an ack's or a
token's `<inspector>`). A Zenoh query carries no proven identity of its sender to a Python
queryable, so chunk queries are budgeted per content hash: a peer that asks for one chunk
over and over is refused, while every other chunk, and so every other Inspector's fetch, is
served as before (docs/security.md, Budgets).

Memory is bounded: at most `max_keys` buckets per action; the least recently used one goes
first (a refilled bucket is as good as a new one, so evicting it loses nothing but a flood's
debt, which is then re-earned within `burst` messages).
"""

from __future__ import annotations

import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Rate:
    """`rate_per_s` tokens a second, at most `burst` held."""

    rate_per_s: float
    burst: float

    def __post_init__(self) -> None:
        if self.rate_per_s <= 0 or self.burst < 1:
            raise ValueError(f"a budget needs rate_per_s > 0 and burst >= 1, got {self}")


def handover_budgets(config, clock: Callable[[], float] = time.monotonic) -> Budgets:
    """The handover node's budgets from a `config.BudgetConfig`."""
    return Budgets(
        {
            "ack": Rate(config.acks_per_s, config.ack_burst),
            "presence": Rate(config.presence_changes_per_s, config.presence_burst),
            "chunk_query": Rate(config.chunk_queries_per_s, config.chunk_query_burst),
        },
        clock,
    )


class Budgets:
    """Token buckets per (action, key). Thread-safe: Zenoh callbacks call `allow` on Zenoh's
    threads."""

    def __init__(self, rates: dict[str, Rate], clock: Callable[[], float] = time.monotonic, max_keys: int = 4096):
        self.rates = dict(rates)
        self.clock = clock
        self.max_keys = max_keys
        self._buckets: dict[str, OrderedDict[str, tuple[float, float]]] = {a: OrderedDict() for a in rates}
        self.refused: Counter[str] = Counter()  # action -> refusals
        self.refused_by: Counter[tuple[str, str]] = Counter()  # (action, key) -> refusals, bounded like the buckets
        self._lock = threading.Lock()

    def allow(self, action: str, key: str) -> bool:
        """Spend one token of (action, key); False (counted) when its bucket is empty."""
        rate = self.rates[action]
        now = self.clock()
        with self._lock:
            buckets = self._buckets[action]
            tokens, at = buckets.pop(key, (rate.burst, now))
            tokens = min(rate.burst, tokens + (now - at) * rate.rate_per_s)
            allowed = tokens >= 1.0
            buckets[key] = (tokens - 1.0 if allowed else tokens, now)
            if len(buckets) > self.max_keys:
                buckets.popitem(last=False)
            if not allowed:
                self.refused[action] += 1
                if (action, key) in self.refused_by or len(self.refused_by) < self.max_keys:
                    self.refused_by[(action, key)] += 1
            return allowed

    def summary(self) -> dict[str, dict[str, int]]:
        """Refusals per action and per key, for the node's status."""
        with self._lock:
            out: dict[str, dict[str, int]] = {a: {} for a in self.refused}
            for (action, key), n in sorted(self.refused_by.items()):
                out[action][key] = n
            return out
