"""The channel table (explorer/channels.py) is the one place a stream is declared: the docs'
keys table is generated from it, the ACL follows it, every key it builds is a key the identity
parser knows, and no node declares a stream with Zenoh QoS literals of its own."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from explorer import channels
from explorer.channels import (
    CHANNELS,
    Channel,
    Qos,
    architecture_doc_with_table,
    render_channel_table,
)
from explorer.transport import IDENTITY_RULES, Keys, handover_acl, parse_key

ROOT = Path(__file__).parents[1]


def test_architecture_keys_table_is_the_generated_one():
    text = channels.ARCHITECTURE_DOC.read_text()
    assert architecture_doc_with_table(text) == text, "docs/architecture.md is stale: run python -m explorer.channels"


def test_table_names_every_channel_once_and_the_doc_follows_a_qos_change(monkeypatch):
    assert len({c.name for c in CHANNELS}) == len(CHANNELS)
    table = render_channel_table()
    assert all(f"(`{c.name}`)" in table for c in CHANNELS)
    bundle = channels.BY_NAME["bundle"]
    changed = Channel(**{**bundle.__dict__, "qos": Qos(**{**bundle.qos.__dict__, "heartbeat_s": 7.0})})
    monkeypatch.setattr(channels, "CHANNELS", tuple(changed if c is bundle else c for c in CHANNELS))
    assert "heartbeat miss detection 7 s" in render_channel_table() and "heartbeat miss detection 7 s" not in table


@pytest.mark.parametrize("ch", [c for c in CHANNELS if c.key is not None], ids=lambda c: c.name)
def test_every_channel_key_is_a_key_the_identity_rules_know(ch):
    params = {"robot": "explorer-1", "node": "map", "content_hash": "ab" * 32, "inspector": "inspector-1", "seq": 3}
    import inspect

    method = getattr(Keys("m1"), ch.key)
    key = ch.key_for(Keys("m1"), **{p: params[p] for p in inspect.signature(method).parameters})
    if ch.name == "scan_archive":
        key = key.rsplit("/", 1)[0] + "/cloud"  # the replies' key: `.../<seq>/cloud`
    if ch.identity is None:  # a channel whose receiver checks no identity: its key has no rule either
        with pytest.raises(ValueError):
            parse_key(key)
        return
    parsed = parse_key(key)
    assert parsed.kind == ch.identity and parsed.kind in IDENTITY_RULES


def test_acl_inspector_rights_come_from_the_table():
    acl = handover_acl(["explorer-1"], ["inspector-7"])
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["inspector-receive"]["key_exprs"] == channels.inspector_scopes() == rules["inspector-ask"]["key_exprs"]
    # every channel an Inspector receives is covered by a scope, and an advanced one by its @adv twin
    for ch in CHANNELS:
        if ch.inspector is not None:
            assert ch.inspector.scope in channels.inspector_scopes()
            if ch.qos.cache is not None:
                assert ch.inspector.scope + "/@adv/**" in channels.inspector_scopes()
    assert rules["own-inspector-7"]["key_exprs"] == ["persephone/*/handover/ack/inspector-7"]
    assert rules["presence-inspector-7"]["key_exprs"] == ["persephone/*/alive/inspector-7/**"]


def test_config_sizes_are_read_from_the_config():
    from explorer.config import MissionConfig

    config = MissionConfig()
    assert channels._size("nodes.scan_cache_frames", config) == config.nodes.scan_cache_frames
    with pytest.raises(ValueError, match="config="):
        channels._size("nodes.scan_cache_frames", None)


ZENOH_QOS = re.compile(
    r"CongestionControl|CacheConfig|HistoryConfig|RecoveryConfig|MissDetectionConfig|declare_advanced_|"
    r"declare_publisher\(|declare_subscriber\(|declare_queryable\(|liveliness\(\)|session\.put\(|session\.get\("
)


def test_nodes_declare_by_channel_not_with_zenoh_literals():
    """Only explorer/channels.py (the Zenoh adapter) declares streams; a node that declares its
    own would escape the table, its docs and its ACL."""
    offenders = []
    for folder in ("explorer", "inspector_stub"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path.name == "channels.py" and path.parent.name == "explorer":
                continue
            for n, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#", 1)[0]
                if (
                    ZENOH_QOS.search(code)
                    and not code.lstrip().startswith(('"', "'"))
                    and "_ALL_MESSAGES" not in code
                    and '"messages"' not in code
                ):
                    offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not offenders, "declare through explorer.channels:\n" + "\n".join(offenders)
