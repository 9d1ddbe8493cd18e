"""The relay's pure core (explorer/relay/core.py) and presence by ack: no Zenoh."""

from __future__ import annotations

from pathlib import Path

import pytest
from relay_roles import EXPLORER, MISSION, build_mission_state

from explorer.channels import Keys
from explorer.config import RelayConfig
from explorer.handover.bundle import fetch_order
from explorer.handover.presence import InspectorPresence
from explorer.relay.core import RelayCore
from schema import codec
from schema.messages import Ack, HandoverBundle
from schema.signing import load_public_key


@pytest.fixture(scope="module")
def state(tmp_path_factory) -> Path:
    state = tmp_path_factory.mktemp("explorer_state")
    build_mission_state(state)
    return state


def the_bundle(state: Path) -> HandoverBundle:
    return codec.decode_as((state / "handover" / "latest_bundle.msgpack").read_bytes(), HandoverBundle)


def test_core_refuses_a_bundle_signed_by_another_key_and_evicts_within_its_bound(state, tmp_path):
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from schema import signing

    bundle = the_bundle(state)
    inner = (state / "handover" / "latest_bundle.msgpack").read_bytes()
    genuine = signing.load_private_key(state / "bundle-signing.key")

    def signed(key, blob=inner) -> bytes:
        return codec.encode(signing.sign(blob, key), mission_id=MISSION, sender=EXPLORER, seq=1, stamp_ns=1)

    trusted = [load_public_key(state / "bundle-signing.pub")]
    core = RelayCore(tmp_path / "relay", RelayConfig(), Keys(MISSION), trusted, explorer_id=EXPLORER)
    assert core.offer_bundle(signed(Ed25519PrivateKey.generate())) is None
    assert core.stats.errors == {"unknown_signing_key": 1}
    kept = core.offer_bundle(signed(genuine))
    assert kept is not None and kept.version == 1
    assert core.offer_bundle(signed(genuine)) is None  # an echo of the same version
    # Priority order: the Inspector's fetch order.
    assert core.wanted() == [t.content_hash for t in fetch_order(bundle)]
    # A bound smaller than the map: only the highest-priority tiles fit.
    small = RelayCore(
        tmp_path / "small", RelayConfig(max_store_bytes=50_000), Keys(MISSION), trusted, explorer_id=EXPLORER
    )
    small.offer_bundle(signed(genuine))
    want = small.wanted()
    sizes = {t.content_hash: t.n_bytes for t in bundle.tiles}
    assert 0 < len(want) < len(bundle.tiles) and sum(sizes[h] for h in want) <= 50_000
    assert small.stats.errors.get("store_full") == 1
    # Restart: the kept version comes back from disk.
    again = RelayCore(tmp_path / "relay", RelayConfig(), Keys(MISSION), trusted, explorer_id=EXPLORER)
    assert again.newest is not None and again.newest.payload == kept.payload


def _ack(inspector: str, version: int, sender: str | None = None) -> bytes:
    ack = Ack(inspector_id=inspector, mission_id=MISSION, bundle_version=version, complete=True)
    return codec.encode(ack, mission_id=MISSION, sender=sender or inspector, seq=version, stamp_ns=1)


def test_core_keeps_the_newest_ack_per_inspector_and_refuses_one_in_another_name(state, tmp_path):
    trusted = [load_public_key(state / "bundle-signing.pub")]
    keys = Keys(MISSION)
    core = RelayCore(tmp_path / "relay", RelayConfig(), keys, trusted, explorer_id=EXPLORER)
    assert core.offer_ack(keys.ack(EXPLORER, "inspector-1"), _ack("inspector-1", 2)) is not None
    assert core.offer_ack(keys.ack(EXPLORER, "inspector-1"), _ack("inspector-1", 1)) is None  # older: kept v2
    assert core.offer_ack(keys.ack(EXPLORER, "inspector-1"), _ack("inspector-2", 3, sender="inspector-1")) is None
    assert core.stats.errors == {"ack_name_mismatch": 1}
    again = RelayCore(tmp_path / "relay", RelayConfig(), keys, trusted, explorer_id=EXPLORER)
    assert [(a.inspector_id, a.bundle_version) for a in again.acks_to_forward()] == [("inspector-1", 2)]


def test_an_ack_is_presence_where_no_token_reaches():
    now = [0.0]
    presence = InspectorPresence(10.0, clock=lambda: now[0], heard_live_s=100.0)
    assert presence.heard("inspector-1") is True  # new: a version is due
    assert presence.heard("inspector-1") is False
    now[0] = 50.0
    assert presence.live() == ["inspector-1"]
    presence.heard("inspector-1")
    now[0] = 149.0
    assert presence.live() == ["inspector-1"]
    now[0] = 151.0
    assert presence.live() == []
    assert [e.what for e in presence.events] == ["heard", "dropped"]


def test_a_token_governs_an_inspector_that_has_one():
    """A directly connected Inspector acks too; its areas still move reassign_after_s after its
    token went, not heard_live_s after its last ack."""
    now = [0.0]
    presence = InspectorPresence(10.0, clock=lambda: now[0], heard_live_s=100.0)
    presence.seen("inspector-1")
    assert presence.heard("inspector-1") is False
    presence.gone("inspector-1")
    now[0] = 11.0
    assert presence.live() == []
