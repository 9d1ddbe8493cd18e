"""Token buckets per identity (issue 20 part 2), on an injected clock: counts, not time."""

from __future__ import annotations

import hypothesis.strategies as st
import pytest
from hypothesis import given, settings

from explorer.config import BudgetConfig
from explorer.handover.budget import Budgets, Rate, handover_budgets


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_a_flood_is_refused_and_another_identity_is_not():
    clock = Clock()
    budgets = Budgets({"ack": Rate(2.0, 5.0)}, clock)
    flood = [budgets.allow("ack", "inspector-1") for _ in range(1000)]
    assert sum(flood) == 5 and budgets.refused["ack"] == 995
    assert all(budgets.allow("ack", "inspector-2") for _ in range(5)), "one identity's flood costs another nothing"
    clock.t = 1.0
    assert sum(budgets.allow("ack", "inspector-1") for _ in range(10)) == 2, "refills at its rate"
    assert budgets.summary() == {"ack": {"inspector-1": 995 + 8}}


def test_an_honest_peer_never_meets_the_default_budgets():
    """An Inspector acks each version and re-acks every 3 s; each chunk is asked once or
    twice; its token comes and goes with the link. Over an hour none of it is refused."""
    clock = Clock()
    budgets = handover_budgets(BudgetConfig(), clock)
    for second in range(3600):
        clock.t = float(second)
        assert budgets.allow("ack", "inspector-1") or second % 3
        if second % 60 == 0:  # a new version: one more ack, every chunk of it fetched twice
            assert budgets.allow("ack", "inspector-1")
            assert all(budgets.allow("chunk_query", f"{h:064x}") for h in range(50) for _ in range(2))
        if second % 120 == 0:
            assert budgets.allow("presence", "inspector-1")
    assert not budgets.refused


def test_memory_is_bounded_by_max_keys():
    budgets = Budgets({"chunk_query": Rate(1.0, 1.0)}, Clock(), max_keys=100)
    for i in range(10_000):
        budgets.allow("chunk_query", str(i))
        budgets.allow("chunk_query", str(i))
    assert len(budgets._buckets["chunk_query"]) == 100
    assert len(budgets.refused_by) == 100 and budgets.refused["chunk_query"] == 10_000


@settings(max_examples=50, deadline=None)
@given(
    rate=st.floats(0.1, 50.0),
    burst=st.integers(1, 50),
    gaps=st.lists(st.floats(0.0, 2.0), min_size=1, max_size=200),
)
def test_never_more_than_burst_plus_rate_times_elapsed(rate, burst, gaps):
    clock = Clock()
    budgets = Budgets({"a": Rate(rate, float(burst))}, clock)
    allowed = 0
    for gap in gaps:
        clock.t += gap
        allowed += budgets.allow("a", "k")
    assert allowed <= burst + rate * clock.t + 1e-9


def test_a_budget_must_be_positive():
    with pytest.raises(ValueError):
        Rate(0.0, 5.0)
