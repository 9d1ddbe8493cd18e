"""The channel table (explorer/channels.py) is the one place a stream is declared: the docs'
keys table is generated from it, the ACL follows it, every key it builds is a key the identity
parser knows, and no node declares a stream with Zenoh QoS literals of its own."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from explorer import channels
from explorer.acl import handover_acl, receivable
from explorer.channels import (
    CHANNELS,
    IDENTITY_RULES,
    Channel,
    Keys,
    Qos,
    architecture_doc_with_table,
    parse_key,
    render_channel_table,
)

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
    params = {
        "robot": "explorer-1",
        "explorer": "explorer-1",
        "node": "map",
        "content_hash": "ab" * 32,
        "inspector": "inspector-1",
        "seq": 3,
    }
    import inspect

    method = getattr(Keys("m1"), ch.key.method)
    key = ch.key_for(Keys("m1"), **{p: params[p] for p in inspect.signature(method).parameters})
    if ch.name == "scan_archive":
        key = key.rsplit("/", 1)[0] + "/cloud"  # the replies' key: `.../<seq>/cloud`
    if ch.identity is None:  # a channel whose receiver checks no identity: its key has no rule either
        with pytest.raises(ValueError):
            parse_key(key)
        return
    parsed = parse_key(key)
    assert parsed.kind == ch.identity.kind and parsed.kind in IDENTITY_RULES


def test_acl_inspector_rights_come_from_the_table():
    acl = handover_acl(["explorer-1"], ["inspector-7"])
    rules = {r["id"]: r for r in acl["rules"]}
    scopes = receivable("inspector")
    assert rules["inspector-receive"]["key_exprs"] == scopes == rules["inspector-ask"]["key_exprs"]
    # every channel an Inspector receives is covered by a scope, and an advanced one by its @adv twin
    for ch in CHANNELS:
        if (rights := ch.rights_of("inspector")) is not None:
            assert rights.scope in scopes
            if ch.qos.cache is not None:
                assert rights.scope + "/@adv/**" in scopes
    assert rules["own-inspector-7"]["key_exprs"] == ["persephone/*/*/handover/ack/inspector-7"]
    assert rules["presence-inspector-7"]["key_exprs"] == ["persephone/*/alive/inspector-7/**"]


def test_config_sizes_are_read_from_the_config():
    from explorer.config import MissionConfig

    config = MissionConfig()
    assert channels._size("nodes.scan_cache_frames", config) == config.nodes.scan_cache_frames
    with pytest.raises(ValueError, match="config="):
        channels._size("nodes.scan_cache_frames", None)


ZENOH_QOS = re.compile(
    r"CongestionControl|CacheConfig|HistoryConfig|RecoveryConfig|MissDetectionConfig|declare_advanced_|"
    r"declare_publisher\(|declare_subscriber\(|declare_queryable\(|liveliness\(\)|session\.put\(|session\.get\(|"
    r"(?<!channels)\.reply\("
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


def _table_with_the_docs_example_row(tmp_path, monkeypatch):
    """explorer/channels.py with the example row of docs/architecture.md ('Adding a stream')
    appended to CHANNELS, imported as a module of its own."""
    import importlib.util

    doc = channels.ARCHITECTURE_DOC.read_text()
    row = doc.split("<!-- example-row:start -->\n```python\n", 1)[1].split("```\n<!-- example-row:end -->", 1)[0]
    source = Path(channels.__file__).read_text()
    end = "\n)\nBY_NAME: dict[str, Channel]"
    assert source.count(end) == 1
    path = tmp_path / "channels_with_relay.py"
    path.write_text(source.replace(end, "\n" + row.rstrip() + end))
    spec = importlib.util.spec_from_file_location("channels_with_relay", path)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_a_new_stream_is_one_row(tmp_path, monkeypatch):
    """The docs' example: one row gives the relay's key, its parse, its identity check, both
    generated tables and the relay's ACL policy, and leaves every Inspector right as it was."""
    import time

    import numpy as np

    from explorer import acl
    from schema import codec
    from schema.messages import Odometry

    ext = _table_with_the_docs_example_row(tmp_path, monkeypatch)
    key = ext.Keys("m1").relay_status("relay-1")
    assert key == "persephone/m1/relay/relay-1/status"
    assert ext.parse_key(key) == ext.KeyIdentity("relay_status", "m1", robot="relay-1")
    assert not hasattr(channels.Keys, "relay_status")  # the real table is untouched
    with pytest.raises(ValueError):
        parse_key(key)

    odom = Odometry(stamp_ns=1, position=np.zeros(3), orientation_xyzw=[0, 0, 0, 1.0])
    forged = codec.decode(codec.encode(odom, mission_id="m1", sender="relay-2", seq=1, stamp_ns=time.time_ns()))
    genuine = codec.decode(codec.encode(odom, mission_id="m1", sender="relay-1", seq=1, stamp_ns=time.time_ns()))
    assert ext.claim_mismatch(key, forged)[0] == "sender_mismatch"
    assert ext.claim_mismatch(key, genuine) is None

    assert "`relay/<relay>/status`" in ext.render_channel_table()
    assert "(`relay_status`)" in ext.render_channel_table()
    assert "`persephone/<mission>/relay/<relay>/status`" in ext.render_identity_table()
    assert set(ext.IDENTITY_RULES) == set(IDENTITY_RULES) | {"relay_status"}

    before = handover_acl(["explorer-1"], ["inspector-1"])
    monkeypatch.setattr(acl, "CHANNELS", ext.CHANNELS)
    after = handover_acl(["explorer-1"], ["inspector-1"], {"relay": ["relay-1"]})
    rules = {r["id"]: r for r in after["rules"]}
    assert rules["own-relay-1"]["key_exprs"] == ["persephone/*/relay/relay-1/status"]
    # The table's real relay rights (docs/relay.md) come with it; the example adds its scope.
    assert "persephone/*/relay/**" in rules["relay-receive"]["key_exprs"]
    assert {"id": "relay relay-1", "cert_common_names": ["relay-1"]} in after["subjects"]
    relay_rules = ("relay", "own-relay", "presence-relay", "answer-relay")
    assert [r for r in after["rules"] if not r["id"].startswith(relay_rules)] == before["rules"]


def test_a_key_pattern_must_say_whose_key_it_is():
    """KeyIdentity has room for who is on a key and one more thing: a row that asks more fails
    when the table is read, not when a receiver first parses its key."""
    from explorer.channels import Key

    with pytest.raises(ValueError, match="who="):
        Key("x", "handover/<name>")  # `who` defaults to robot, which it does not name
    with pytest.raises(ValueError, match="at most one more"):
        Key("x", "<robot>/<a>/<b>")
    assert Key("x", "handover/<name>", who="name").build("m", name="n") == "persephone/m/handover/n"
    # (1.5) the Explorer a handover key belongs to is a third thing it may name, once
    ack = Key("x", "<explorer>/handover/ack/<inspector>", who="inspector", explorer="explorer")
    assert ack.node_param() is None and ack.build("m", explorer="e", inspector="i") == "persephone/m/e/handover/ack/i"
    with pytest.raises(ValueError, match="explorer="):
        Key("x", "handover/<inspector>", who="inspector", explorer="explorer")
    with pytest.raises(ValueError, match="at most one more"):
        Key("x", "<explorer>/<inspector>/<a>/<b>", who="inspector", explorer="explorer")


def test_each_explorer_certificate_sends_only_under_its_own_name():
    """Issue 23: the ACL gives every Explorer identity its own name's keys to send on, and lets
    it receive and ask for everything."""
    acl = handover_acl(["explorer-1", "explorer-2"], ["inspector-1"])
    rules = {r["id"]: r for r in acl["rules"]}
    for name in ("explorer-1", "explorer-2"):
        own = rules[f"explorer-own-{name}"]
        assert own["flows"] == ["ingress"] and "put" in own["messages"] and "reply" in own["messages"]
        assert own["key_exprs"] == [
            f"persephone/*/{name}/**",
            f"persephone/*/{name}/**/@adv/**",
            f"persephone/*/alive/{name}/**",
        ]
        policy = next(p for p in acl["policies"] if p["id"] == f"explorer {name}")
        assert policy["rules"] == ["explorer-receive", "explorer-ask", f"explorer-own-{name}"]
    assert "put" not in rules["explorer-ask"]["messages"] and rules["explorer-receive"]["flows"] == ["egress"]
    # every key an Explorer's handover sends on lies in its own rule
    keys = Keys("m")
    for key in (keys.bundle("explorer-2"), keys.chunk("explorer-2", "ab"), keys.alive("explorer-2", "handover")):
        assert any(_covers(expr, key) for expr in rules["explorer-own-explorer-2"]["key_exprs"])
        assert not any(_covers(expr, key) for expr in rules["explorer-own-explorer-1"]["key_exprs"])


def _covers(expr: str, key: str) -> bool:
    import zenoh

    return zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(key))


LIVE_KEYS = ["camera/camera_info", "tf_static", "odom", "camera/image_raw", "lidar/points"]


def test_a_bridge_may_put_on_the_configured_sensor_keys_only():
    """Issue 20 part 4: the `ros_input` row's bridge rights, expanded over the configured keys:
    put on each, hear of their subscribers, nothing else (no receive or ask rule, no token, no
    Persephone key); the Explorer's identities may use the sensor keys (perceive subscribes)."""
    before = handover_acl(["explorer-1"], ["inspector-1"])
    acl = handover_acl(["explorer-1"], ["inspector-1"], {"bridge": ["bridge-explorer-1"]}, ros_keys=LIVE_KEYS)
    rules = {r["id"]: r for r in acl["rules"]}
    bridge = [r for r in acl["rules"] if "bridge" in r["id"]]
    assert [r["id"] for r in bridge] == ["own-bridge-explorer-1", "hears-bridge-explorer-1"]
    assert rules["own-bridge-explorer-1"] == {
        "id": "own-bridge-explorer-1",
        "permission": "allow",
        "flows": ["ingress"],
        "messages": ["put"],
        "key_exprs": LIVE_KEYS,
    }
    assert rules["hears-bridge-explorer-1"]["flows"] == ["egress"]
    assert rules["hears-bridge-explorer-1"]["messages"] == ["declare_subscriber"]
    assert receivable("bridge") == []
    policy = next(p for p in acl["policies"] if p["id"] == "bridge bridge-explorer-1")
    assert policy["rules"] == ["own-bridge-explorer-1", "hears-bridge-explorer-1"]
    assert rules["explorer-receive"]["key_exprs"] == ["persephone/**", "persephone/**/@adv/**", *LIVE_KEYS]
    assert rules["explorer-own-explorer-1"]["key_exprs"][-len(LIVE_KEYS) :] == LIVE_KEYS
    # Every other rule is what it was without a bridge.
    explorer_rules = ("explorer-receive", "explorer-own-explorer-1")
    others = [r for r in acl["rules"] if "bridge" not in r["id"] and r["id"] not in explorer_rules]
    assert others == [r for r in before["rules"] if r["id"] not in explorer_rules]
    # The Zenoh router takes it.
    import json

    import zenoh

    zenoh.Config().insert_json5("access_control", json.dumps(acl))


@pytest.mark.parametrize(
    "key", ["persephone/m/explorer-1/handover/ack/inspector-1", "lidar/*", "a//b", "odom/@adv/x", "x/**"]
)
def test_a_live_key_under_persephone_or_not_plain_is_refused(key):
    with pytest.raises(ValueError, match="live-input key"):
        handover_acl(["explorer-1"], ["inspector-1"], {"bridge": ["bridge-explorer-1"]}, ros_keys=[key])
    with pytest.raises(ValueError, match="ros_keys"):
        handover_acl(["explorer-1"], ["inspector-1"], {"bridge": ["bridge-explorer-1"]})


def test_the_explorer_router_names_the_bridges_and_the_sensor_keys(monkeypatch):
    """`nodes.bridge_identities` and `nodes.ros_keys` reach the router's ACL; the low-pass filters
    (schema kinds' bounds) are unchanged by the CDR row."""
    from explorer.acl import size_filters
    from explorer.config import MissionConfig
    from explorer.nodes.common import session_kwargs
    from explorer.transport import TlsFiles

    files = {f"tls_{f}": f"/x/{f}" for f in ("root_ca", "certificate", "private_key")}
    cfg = MissionConfig(
        nodes={
            "endpoint": "tls/0.0.0.0:7447",
            **files,
            "access_control": True,
            "bridge_identities": ["bridge-explorer-1"],
        }
    )
    monkeypatch.setattr(TlsFiles, "common_name", lambda self: "explorer-1")  # no files: not opened here
    acl = session_kwargs(cfg, "router")["access_control"]
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["own-bridge-explorer-1"]["key_exprs"] == list(cfg.nodes.ros_keys.values())
    assert {"id": "bridge bridge-explorer-1", "cert_common_names": ["bridge-explorer-1"]} in acl["subjects"]
    assert not any(k in f["key_exprs"] for f in size_filters() for k in cfg.nodes.ros_keys.values())
