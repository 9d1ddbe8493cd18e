"""The abuse bench as a test (issue 20 part 7): separate processes over mutual TLS, the attacker
holding the genuine inspector-1 certificate, as fast as loopback lets it (the worst case for
what is counted and for memory), while the honest inspector-2 completes its handover. Counts and memory, never time: every hostile message is
counted by the Explorer by reason or dropped by its router's size filter, the honest Inspector
completes the Explorer's version under every attack, and the Explorer's peak RSS stays within
1.3x of the undisturbed run (the times are bench/abuse.py's, docs/security.md)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from bench import results

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow, pytest.mark.skipif(shutil.which("openssl") is None, reason="make-certs needs openssl")]


@pytest.fixture(scope="module")
def abuse(tmp_path_factory) -> dict:
    folder = tmp_path_factory.mktemp("abuse")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run(
        [
            sys.executable,
            "bench/abuse.py",
            *"--seconds 3 --tiles 30 --attacker-mbit 0 --repeat 1".split(),
            "--results",
            str(folder),
        ],
        cwd=ROOT,
        env=env,
        check=True,
        capture_output=True,
        timeout=900,
    )
    return results.load_path(folder / "abuse.json").figures  # what the bench saved


def _rows_at(figures: dict, cap: str) -> dict[str, dict]:
    return {r["attack"]: r for r in figures["attacks"][cap]}


def _rows(abuse: dict) -> dict[str, dict]:
    return _rows_at(abuse, "0.0")


def test_the_honest_inspector_completes_under_every_attack(abuse):
    assert [b["honest"]["completed"] for b in abuse["baselines"]] == [1]
    for attack, row in _rows(abuse).items():
        assert row["honest_completed"] == 1, attack


def test_every_hostile_message_is_counted_or_dropped_by_the_router(abuse):
    rows = _rows(abuse)
    for attack in ("oversized", "ack_flood", "query_flood"):
        row = rows[attack]
        assert row["sent"] > 0 and row["counted"] + row["dropped_by_router"] == row["sent"], (attack, row)
    oversized = rows["oversized"]["errors"]
    assert oversized.get("OversizedMessageError", 0) > 0 and oversized.get("UnknownKindError", 0) > 0
    assert rows["oversized"]["dropped_by_router"] > 0, "acks over the kind's bound never reach the node"
    assert rows["ack_flood"]["errors"].get("ack_rate_limited", 0) > 0
    # Zenoh may merge a token declared and undeclared before it travels: what arrives is counted
    flap = rows["flap"]
    assert 0 < flap["counted"] <= flap["sent"] and flap["errors"].get("presence_rate_limited", 0) > 0


def test_the_explorers_memory_stays_within_1_3x(abuse):
    for attack, row in _rows(abuse).items():
        assert row["explorer_peak_rss_ratio"] <= 1.3, (attack, row["explorer_peak_rss_mb"])


# --- each Inspector on its own radio hop (bench/abuse.py --link radio) ----------------------------

sys.path.insert(0, str(ROOT / "deploy" / "netns"))
import chain as chainctl  # noqa: E402

NETNS_OK, NETNS_WHY = chainctl.available()


@pytest.fixture(scope="module")
def abuse_radio(tmp_path_factory) -> dict:
    if not NETNS_OK:
        pytest.skip(f"--link radio needs network namespaces: {NETNS_WHY}")
    folder = tmp_path_factory.mktemp("abuse-radio")
    subprocess.run(
        [sys.executable, "bench/abuse.py", *"--link radio --seconds 3 --tiles 10 --attacker-mbit 4 --repeat 1".split(),
         "--results", str(folder)],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        check=True,
        capture_output=True,
        timeout=900,
    )  # fmt: skip
    return results.load_path(folder / "abuse-radio-4mbit.json").figures


def test_on_radio_hops_every_hostile_message_that_was_put_crosses_and_is_counted(abuse_radio):
    """The attacker closes only once its shaped hop has carried everything it put, so on a
    4 Mbit/s hop as on loopback each hostile message is counted or dropped by the router."""
    rows = _rows_at(abuse_radio, "4.0")
    assert [b["honest"]["completed"] for b in abuse_radio["baselines"]] == [1]
    for attack in ("oversized", "ack_flood", "query_flood"):
        row = rows[attack]
        assert row["honest_completed"] == 1, attack
        assert row["sent"] > 0 and row["counted"] + row["dropped_by_router"] == row["sent"], (attack, row)
    assert rows["flap"]["honest_completed"] == 1 and rows["flap"]["counted"] > 0


def test_on_radio_hops_the_honest_bundle_crosses_the_honest_hop(abuse_radio):
    """The honest Inspector's traffic goes over its own shaped veth, not a short cut: its hop
    carried at least every payload byte its receiver took in (bundle and chunks)."""
    for run in abuse_radio["baselines"]:
        honest = run["honest"]
        assert honest["bytes_in"] > 100_000 and honest["link_bytes"] >= honest["bytes_in"], honest
