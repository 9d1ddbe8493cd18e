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
