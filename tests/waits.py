"""Waits with a deadline for the tests and their role processes: a poll of the condition itself,
never a fixed sleep standing in for "long enough" (docs/reliability.md, "The suite")."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import TypeVar

T = TypeVar("T")


def wait_until(predicate: Callable[[], T], timeout_s: float, what: str, poll_s: float = 0.05) -> T:
    """The predicate's first truthy value, polled every `poll_s` until `timeout_s` seconds have
    passed; AssertionError naming `what` (and the last value) when it never came."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what} (last: {value!r})")
        time.sleep(poll_s)


def wait_matched(entities: Iterable, timeout_s: float, what: str) -> None:
    """Until every Zenoh publisher or querier in `entities` has at least one matching
    subscriber or queryable: the other side's declarations have reached this session, so what
    it sends now is routed to them, not dropped for want of a route."""
    pending = list(entities)
    wait_until(lambda: all(e.matching_status.matching for e in pending), timeout_s, what)
