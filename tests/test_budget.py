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


def test_the_handover_service_spends_the_budgets(tmp_path):
    """A real HandoverService on a Zenoh session: an ack flood on one Inspector's key is
    refused before decoding while another Inspector's ack is taken; one chunk asked for over
    and over is refused while another chunk is served."""
    import time

    from explorer.channels import Keys
    from explorer.handover.chunk_store import ChunkStore
    from explorer.handover.service import HandoverService
    from explorer.transport import open_session
    from schema import codec
    from schema.messages import Ack

    keys = Keys("budget-mission")
    store = ChunkStore(tmp_path / "chunks")
    hot, cold = store.put(b"hot chunk"), store.put(b"cold chunk")
    clock = Clock()
    budgets = Budgets({"ack": Rate(1.0, 3.0), "chunk_query": Rate(1.0, 2.0)}, clock)

    def ack(name: str, seq: int) -> bytes:
        msg = Ack(inspector_id=name, mission_id=keys.mission, bundle_version=seq, complete=True)
        return codec.encode(msg, mission_id=keys.mission, sender=name, seq=seq, stamp_ns=time.time_ns())

    with (
        open_session(mode="peer") as session,
        HandoverService(session, keys, store, "explorer-1", budgets=budgets) as svc,
    ):
        for seq in range(1, 41):
            session.put(keys.ack("explorer-1", "inspector-1"), ack("inspector-1", seq))
        session.put(keys.ack("explorer-1", "inspector-2"), ack("inspector-2", 7))
        deadline = time.monotonic() + 10
        while "inspector-2" not in svc.acks or svc.stats.as_dict()["errors"].get("ack_rate_limited", 0) < 37:
            assert time.monotonic() < deadline, svc.stats.as_dict()
            time.sleep(0.05)
        assert svc.acks["inspector-1"].bundle_version == 3, "the first three (the burst) were taken"
        assert svc.acks["inspector-2"].bundle_version == 7

        def fetch(content_hash: str) -> bool:
            replies = list(session.get(keys.chunk("explorer-1", content_hash), timeout=2.0))
            return any(r.ok is not None for r in replies)

        assert [fetch(hot) for _ in range(5)] == [True, True, False, False, False]
        assert fetch(cold), "another chunk is served as before"
        errors = svc.stats.as_dict()["errors"]
        assert errors["chunk_rate_limited"] == 3 and errors["ack_rate_limited"] == 37


def test_a_flapping_token_is_tracked_but_not_logged_or_kept_beyond_its_budget():
    from explorer.handover.presence import InspectorPresence

    clock = Clock()
    budgets = Budgets({"presence": Rate(0.5, 4.0)}, clock)
    presence = InspectorPresence(5.0, clock=clock, budgets=budgets, events_kept=3)
    for _ in range(1000):
        presence.seen("inspector-1")
        presence.gone("inspector-1")
    presence.seen("inspector-2")
    assert presence.live() == ["inspector-1", "inspector-2"], "the state stays true whatever the budget"
    assert [e.what for e in presence.events] == ["seen", "gone", "seen"][: len(presence.events)]
    assert len(presence.events) == 3, "history capped"
    assert presence.stats.as_dict()["errors"]["presence_rate_limited"] == 2000 - 4
    clock.t = 100.0
    assert presence.live() == ["inspector-2"], "gone for longer than reassign_after_s"


def test_the_router_drops_a_put_over_its_kinds_bound_before_any_node_sees_it():
    """explorer.acl.size_filters on the Explorer's router (Zenoh's low_pass_filter): a 5 MB put
    on an ack key never reaches a subscriber; an ack within the bound does."""
    from ports import free_port
    from waits import wait_matched, wait_until

    from explorer.acl import size_filters
    from explorer.channels import Keys
    from explorer.transport import connect_retry, open_session

    keys = Keys("filter-mission")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    seen: list[int] = []
    with open_session(mode="router", listen=[endpoint], extra_json5={"low_pass_filter": size_filters()}) as router:
        sub = router.declare_subscriber(keys.ack("explorer-1"), lambda s: seen.append(len(s.payload.to_bytes())))
        with open_session(mode="peer", connect=[endpoint], extra_json5=connect_retry(10.0)) as inspector:
            ack = inspector.declare_publisher(keys.ack("explorer-1", "inspector-1"))
            wait_matched([ack], 10, "the router's ack subscription")
            ack.put(b"\0" * 5_000_000)
            ack.put(b"\0" * 1000)  # one publisher, in order: the big one would have come first
            wait_until(lambda: seen, 10, "the small ack")
            ack.undeclare()
        sub.undeclare()
    assert seen == [1000]
