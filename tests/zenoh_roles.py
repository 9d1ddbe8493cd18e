"""Processes for tests/test_transport.py: each role runs in its own OS process and session."""

from __future__ import annotations

import json
import sys
import threading
import time

import numpy as np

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

    def on_sample(sample) -> None:
        decoded = decode_counted(sample.payload.to_bytes(), Odometry, stats)
        if decoded is not None:
            seqs.append(decoded.envelope.seq)
            if len(seqs) >= expected:
                done.set()

    def on_query(query) -> None:
        query.reply(KEYS.stats("robot", "listener"), json.dumps({**stats.as_dict(), "seqs": seqs}))

    with open_session(listen=[endpoint]) as session:
        # Keep every declaration referenced: a dropped token is undeclared.
        subscriber = session.declare_subscriber(KEYS.odometry("robot"), on_sample)
        queryable = session.declare_queryable(KEYS.stats("robot", "listener"), on_query)
        token = session.liveliness().declare_token(KEYS.alive("robot", "listener"))
        done.wait(30)
        time.sleep(2.0)  # stay up so the talker can read the stats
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
        time.sleep(0.5)  # let the subscription propagate to this session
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
        time.sleep(1.0)
        replies = list(session.get(KEYS.stats("robot", "listener"), timeout=5.0))
        print(json.dumps(json.loads(replies[0].ok.payload.to_bytes())))


if __name__ == "__main__":
    role, endpoint, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    {"listener": listener, "talker": talker}[role](endpoint, n)
