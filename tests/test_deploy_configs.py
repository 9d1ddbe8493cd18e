"""The committed Zenoh configurations parse with Zenoh's own loader and keep shared memory off."""

import json
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")
CONFIGS = sorted((Path(__file__).parents[1] / "deploy" / "zenoh").glob("*.json5"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_loads(path):
    conf = zenoh.Config.from_file(str(path))
    # get_json returns the JSON text of the value.
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/link/tx"))["lease"] == 10000


def test_both_sides_present():
    assert {p.name for p in CONFIGS} >= {"explorer.json5", "inspector.json5"}


@pytest.mark.parametrize("name", ["explorer-tls.json5", "inspector-tls.json5"])
def test_tls_configs_are_mutual_tls_only(name):
    conf = zenoh.Config.from_file(str(CONFIGS[0].parent / name))
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True and tls["root_ca_certificate"]
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    endpoints = json.loads(conf.get_json("listen/endpoints")) + json.loads(conf.get_json("connect/endpoints"))
    assert endpoints and all(e.startswith("tls/") for e in endpoints)


def test_explorer_tls_acl_is_what_the_code_builds():
    """The committed example and `nodes.access_control=true` must enforce the same rules (with the
    default live-input keys and the robot's bridge `bridge-explorer-1`, docs/live.md)."""
    from explorer.acl import handover_acl
    from explorer.config import NodesConfig

    committed = zenoh.Config.from_file(str(CONFIGS[0].parent / "explorer-tls.json5"))
    built = zenoh.Config()
    ros_keys = list(NodesConfig().ros_keys.values())
    acl = handover_acl(["explorer-1"], ["inspector-1"], {"bridge": ["bridge-explorer-1"]}, ros_keys=ros_keys)
    built.insert_json5("access_control", json.dumps(acl))
    assert json.loads(committed.get_json("access_control")) == json.loads(built.get_json("access_control"))


def test_processes_start_from_the_committed_files():
    """`nodes.zenoh_config` / `inspector listen --zenoh-config`: the file's link tuning is what the
    session gets; the role's mode and endpoints replace the file's."""
    from explorer.config import MissionConfig
    from explorer.nodes.common import session_kwargs
    from explorer.transport import zenoh_config

    deploy = CONFIGS[0].parent
    for name, mode in (("explorer.json5", "router"), ("explorer.json5", "client")):
        cfg = MissionConfig(nodes={"endpoint": "tcp/0.0.0.0:7447", "zenoh_config": deploy / name})
        conf = zenoh_config(mode=mode, **session_kwargs(cfg, mode))
        assert json.loads(conf.get_json("mode")) == mode
        listen, connect = json.loads(conf.get_json("listen/endpoints")), json.loads(conf.get_json("connect/endpoints"))
        assert (listen, connect) == ((["tcp/0.0.0.0:7447"], []) if mode == "router" else ([], ["tcp/127.0.0.1:7447"]))
        assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
    inspector = zenoh_config(mode="peer", connect=["tcp/10.1.2.3:7447"], base=deploy / "inspector.json5")
    committed = zenoh.Config.from_file(str(deploy / "inspector.json5"))
    assert json.loads(inspector.get_json("connect/endpoints")) == ["tcp/10.1.2.3:7447"]
    assert json.loads(inspector.get_json("connect/retry")) == json.loads(committed.get_json("connect/retry"))
    assert json.loads(inspector.get_json("connect/retry"))["period_init_ms"] == 500


def test_the_base_file_is_applied_not_zenoh_defaults(tmp_path):
    from explorer.transport import zenoh_config

    tuned = tmp_path / "tuned.json5"
    tuned.write_text('{ mode: "peer", transport: { link: { tx: { lease: 23456, keep_alive: 8 } } } }')
    assert json.loads(zenoh_config(connect=["tcp/127.0.0.1:1"]).get_json("transport/link/tx"))["lease"] != 23456
    tx = json.loads(zenoh_config(connect=["tcp/127.0.0.1:1"], base=tuned).get_json("transport/link/tx"))
    assert (tx["lease"], tx["keep_alive"]) == (23456, 8)
