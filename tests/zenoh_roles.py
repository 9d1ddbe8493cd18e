"""Processes for tests/test_transport.py: each role runs in its own OS process and session."""

from __future__ import annotations

import json
import sys
import threading
import time

import numpy as np
from waits import wait_matched, wait_until

from explorer.channels import Keys
from explorer.node_stats import NodeStats, decode_counted
from explorer.transport import open_session
from schema import codec
from schema.messages import Odometry

KEYS = Keys("test-mission")


def listener(endpoint: str, expected: int) -> None:
    """Subscribes to odometry, serves its stats, announces itself with a liveliness token."""
    stats = NodeStats("listener")
    seqs: list[int] = []
    done = threading.Event()
    answered = threading.Event()  # a stats reply that held every expected sample went out

    def on_sample(sample) -> None:
        decoded = decode_counted(sample.payload.to_bytes(), Odometry, stats)
        if decoded is not None:
            seqs.append(decoded.envelope.seq)
            if len(seqs) >= expected:
                done.set()

    def on_query(query) -> None:
        complete = done.is_set()
        query.reply(KEYS.stats("robot", "listener"), json.dumps({**stats.as_dict(), "seqs": seqs}))
        if complete:
            answered.set()

    with open_session(listen=[endpoint]) as session:
        # Keep every declaration referenced: a dropped token is undeclared.
        subscriber = session.declare_subscriber(KEYS.odometry("robot"), on_sample)
        queryable = session.declare_queryable(KEYS.stats("robot", "listener"), on_query)
        token = session.liveliness().declare_token(KEYS.alive("robot", "listener"))
        done.wait(30)
        answered.wait(30)  # up until the talker has read the complete stats
        for declaration in (token, queryable, subscriber):
            declaration.undeclare()


def talker(endpoint: str, count: int) -> None:
    with open_session(connect=[endpoint]) as session:
        deadline = time.time() + 20
        while not list(session.liveliness().get(KEYS.alive_all(), timeout=1.0)):
            if time.time() > deadline:
                raise SystemExit("listener never became alive")
            time.sleep(0.2)
        publisher = session.declare_publisher(KEYS.odometry("robot"))
        # The listener's subscription has reached this session: nothing put now goes unrouted.
        wait_matched([publisher], 20, "the listener's odometry subscription")
        publisher.put(b"\x93\x01\x02")  # not an envelope: must be counted, not crash the listener
        publisher.put(
            codec.encode(
                Odometry(stamp_ns=1, position=[0, 0, 0], orientation_xyzw=[0, 0, 0, 1]),
                mission_id="x",
                sender="t",
                seq=0,
                stamp_ns=1,
            )[:-3]
        )
        for seq in range(count):
            msg = Odometry(stamp_ns=time.time_ns(), position=np.array([seq, 0.0, 0.0]), orientation_xyzw=[0, 0, 0, 1.0])
            publisher.put(
                codec.encode(msg, mission_id="test-mission", sender="talker", seq=seq, stamp_ns=time.time_ns())
            )

        def complete_stats() -> dict | None:
            replies = [r for r in session.get(KEYS.stats("robot", "listener"), timeout=5.0) if r.ok is not None]
            body = json.loads(replies[0].ok.payload.to_bytes()) if replies else {}
            return body if len(body.get("seqs", [])) >= count else None

        print(json.dumps(wait_until(complete_stats, 20, f"the listener's stats with {count} samples", poll_s=0.2)))


if __name__ == "__main__":
    role, endpoint, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    {"listener": listener, "talker": talker}[role](endpoint, n)
