"""Zenoh between separate OS processes on loopback: pub/sub of schema messages, a stats
queryable, liveliness presence, and broken messages counted instead of crashing a node."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from ports import free_port

from explorer.channels import Keys

ROLES = Path(__file__).with_name("zenoh_roles.py")


def test_two_processes_exchange_messages_and_count_errors():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    root = str(Path(__file__).parents[1])
    env_cmd = [sys.executable, str(ROLES)]
    listener = subprocess.Popen(
        env_cmd + ["listener", endpoint, "20"], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        talker = subprocess.run(
            env_cmd + ["talker", endpoint, "20"], cwd=root, capture_output=True, text=True, timeout=60
        )
        assert talker.returncode == 0, talker.stderr
        stats = json.loads(talker.stdout.strip().splitlines()[-1])
    finally:
        listener.wait(timeout=40)
    assert stats["seqs"] == list(range(20))  # reliable, ordered, nothing duplicated
    assert stats["received"] == 20
    assert stats["errors"] == {"MalformedMessageError": 2}
    assert listener.returncode == 0, listener.stderr.read()


def test_keys_refuse_wildcards_in_parts():
    keys = Keys("m1")
    assert keys.chunk("explorer-1", "ab" * 32) == "persephone/m1/explorer-1/handover/chunk/" + "ab" * 32
    with pytest.raises(ValueError):
        keys.cloud("robot/*")
