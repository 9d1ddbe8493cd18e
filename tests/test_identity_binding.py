"""Every identity a message claims must be the one its key names (issue 16, docs/security.md
'Identities in keys'): the table in docs/security.md is the code's (`IDENTITY_RULES`), the key
parser inverts `Keys`, and every check the table lists refuses a message forged for it, counted
under the listed reason, while the genuine message passes. In-process; the same attacks through
the secured router, from a separate process with a real certificate, are in tests/test_security.py."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from explorer.config import BudgetConfig
from explorer.handover.budget import handover_budgets
from explorer.transport import (
    IDENTITY_RULES,
    SECURITY_DOC,
    Keys,
    NodeStats,
    decode_counted,
    open_session,
    parse_key,
    read_stats,
    render_identity_table,
    security_doc_with_table,
)
from schema import codec, signing
from schema.generate import golden_messages
from schema.messages import (
    Ack,
    HandoverBundle,
    MapChunk,
    MapTileEntry,
    MapTilePoints,
    MapTiles,
    Odometry,
)

MISSION = "m-id"
KEYS = Keys(MISSION)


def test_security_doc_table_is_the_code():
    text = SECURITY_DOC.read_text()
    assert render_identity_table() in text
    assert security_doc_with_table(text) == text, (
        "docs/security.md's identity table is stale: run `python -m explorer.transport`"
    )


def test_every_reason_in_the_table_is_tested_here():
    """The parametrized cases below cover exactly the reasons the table lists."""
    listed = {(kind, c.reason) for kind, rule in IDENTITY_RULES.items() for c in rule.checks}
    tested = (
        {(kind, reason) for kind, reason, *_ in KEY_CASES} | {("bundle", r) for r in BUNDLE_CASES} | set(OTHER_CASES)
    )
    assert listed == tested


def test_parse_key_inverts_keys():
    cases = {
        KEYS.ack("inspector-2"): ("ack", "inspector-2", None),
        KEYS.bundle(): ("bundle", None, None),
        KEYS.chunk("ab12"): ("chunk", None, "ab12"),
        KEYS.alive("explorer-1", "map"): ("alive", "explorer-1", "map"),
        KEYS.stats("inspector-1", "inspector"): ("stats", "inspector-1", "inspector"),
        KEYS.map("explorer-1"): ("robot_data", "explorer-1", None),
        KEYS.scene_graph("explorer-1"): ("robot_data", "explorer-1", None),
        KEYS.cloud("explorer-2"): ("robot_data", "explorer-2", None),
        KEYS.odometry("explorer-2"): ("robot_data", "explorer-2", None),
        KEYS.scan_archive("explorer-1", 7).replace("*", "cloud"): ("robot_data", "explorer-1", "7"),
    }
    for key, (kind, robot, node) in cases.items():
        parsed = parse_key(key)
        assert (parsed.kind, parsed.mission, parsed.robot, parsed.node) == (kind, MISSION, robot, node), key
    for bad in (
        "persephone/m",
        "other/m/handover/bundle",
        "persephone/m/handover/ack",
        "persephone/m/explorer-1/mapx",
        "persephone//explorer-1/map",
    ):
        with pytest.raises(ValueError):
            parse_key(bad)


class _Sample:
    def __init__(self, key: str, payload: bytes):
        self.key_expr, self.payload = key, _Bytes(payload)


class _Bytes:
    def __init__(self, data: bytes):
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


def _ack(inspector_id="inspector-1", mission_id=MISSION) -> Ack:
    return Ack(inspector_id=inspector_id, mission_id=mission_id, bundle_version=1, tiles_held=[], complete=True)


def _odom() -> Odometry:
    return Odometry(stamp_ns=1, position=np.zeros(3), orientation_xyzw=[0, 0, 0, 1.0])


# (key kind, reason, key, message, envelope mission, envelope sender): each forges one claim.
KEY_CASES = [
    ("ack", "mission_mismatch", KEYS.ack("inspector-1"), _ack(), "other-mission", "inspector-1"),
    ("ack", "sender_mismatch", KEYS.ack("inspector-1"), _ack(), MISSION, "inspector-3"),
    ("ack", "ack_name_mismatch", KEYS.ack("inspector-1"), _ack("inspector-3"), MISSION, "inspector-1"),
    ("ack", "ack_mission_mismatch", KEYS.ack("inspector-1"), _ack(mission_id="other-mission"), MISSION, "inspector-1"),
    ("robot_data", "mission_mismatch", KEYS.odometry("explorer-1"), _odom(), "other-mission", "explorer-1"),
    ("robot_data", "sender_mismatch", KEYS.odometry("explorer-1"), _odom(), MISSION, "inspector-1"),
]


@pytest.mark.parametrize(
    ("kind", "reason", "key", "message", "mission", "sender"), KEY_CASES, ids=[f"{c[0]}-{c[1]}" for c in KEY_CASES]
)
def test_a_forged_claim_is_dropped_and_counted_under_its_reason(kind, reason, key, message, mission, sender):
    stats = NodeStats("receiver")
    forged = codec.encode(message, mission_id=mission, sender=sender, seq=1, stamp_ns=time.time_ns())
    assert parse_key(key).kind == kind
    assert decode_counted(forged, type(message), stats, key=key) is None
    assert stats.errors == {reason: 1} and stats.received == 0
    owner = parse_key(key).robot
    genuine = codec.encode(
        message.model_copy(update={"inspector_id": owner, "mission_id": MISSION})
        if isinstance(message, Ack)
        else message,
        mission_id=MISSION,
        sender=owner,
        seq=2,
        stamp_ns=time.time_ns(),
    )
    assert decode_counted(genuine, type(message), stats, key=key) is not None  # the positive control
    assert stats.errors == {reason: 1} and stats.received == 1


def test_the_handover_service_files_no_ack_under_another_name():
    """The bug of issue 16 at the unit level: HandoverService._on_ack on inspector-1's key."""
    from explorer.handover.service import HandoverService

    service = HandoverService.__new__(HandoverService)  # only the ack path: no session needed
    service.stats, service.acks = NodeStats("handover"), {}
    service.budgets = handover_budgets(BudgetConfig())
    key = KEYS.ack("inspector-1")
    service._on_ack(
        _Sample(key, codec.encode(_ack("inspector-3"), mission_id=MISSION, sender="inspector-1", seq=1, stamp_ns=1))
    )
    service._on_ack(
        _Sample(key, codec.encode(_ack("inspector-3"), mission_id=MISSION, sender="inspector-3", seq=1, stamp_ns=1))
    )
    assert service.acks == {} and service.stats.errors == {"ack_name_mismatch": 1, "sender_mismatch": 1}
    service._on_ack(_Sample(key, codec.encode(_ack(), mission_id=MISSION, sender="inspector-1", seq=2, stamp_ns=1)))
    assert list(service.acks) == ["inspector-1"]


def test_a_map_from_another_robot_name_does_not_reach_the_handover_node(tmp_path):
    from explorer.config import load_config
    from explorer.nodes.handover import HandoverNode

    node = HandoverNode(load_config(None, [f"nodes.state_dir={tmp_path}", f"mission_id={MISSION}"]))
    xyz = np.full((4, 3), 0.5, np.float32)
    tiles = MapTiles(
        stamp_ns=1,
        voxel_m=0.05,
        tile_size_m=10.0,
        frames=1,
        snapshot=True,
        manifest=[MapTileEntry(tile_key="0_0_0", revision=1, n_points=4)],
        tiles=[MapTilePoints(tile_key="0_0_0", revision=1, xyz=xyz)],
    )
    node.on_map(
        _Sample(
            KEYS.map("explorer-1"), codec.encode(tiles, mission_id=MISSION, sender="inspector-1", seq=1, stamp_ns=1)
        )
    )
    assert node._manifest is None and node.stats.errors == {"sender_mismatch": 1}
    node.on_map(
        _Sample(KEYS.map("explorer-1"), codec.encode(tiles, mission_id=MISSION, sender="explorer-1", seq=1, stamp_ns=1))
    )
    assert node._manifest is not None


def test_stats_replies_must_name_their_key():
    stats = NodeStats("monitor")
    key = KEYS.stats("explorer-1", "map")
    assert (
        read_stats(_Sample(key, json.dumps({"robot": "explorer-1", "node": "map", "frames": 3}).encode()), stats)[
            "frames"
        ]
        == 3
    )
    for body in ({"robot": "inspector-1", "node": "map"}, {"robot": "explorer-1", "node": "handover"}, {"node": "map"}):
        assert read_stats(_Sample(key, json.dumps(body).encode()), stats) is None
    assert read_stats(_Sample(key, b"not json"), stats) is None
    assert stats.errors == {"stats_name_mismatch": 3, "bad_stats_reply": 1}


# --- the Inspector: bundles and chunks ----------------------------------------------------------

KEY = Ed25519PrivateKey.generate()


def _bundle(explorer_id="explorer-1", mission_id=MISSION) -> HandoverBundle:
    golden: HandoverBundle = golden_messages()["handover_bundle"]
    return golden.model_copy(update={"explorer_id": explorer_id, "mission_id": mission_id})


def _signed(
    bundle: HandoverBundle,
    inner_sender="explorer-1",
    outer_sender="explorer-1",
    inner_mission=MISSION,
    outer_mission=MISSION,
) -> bytes:
    inner = codec.encode(bundle, mission_id=inner_mission, sender=inner_sender, seq=1, stamp_ns=time.time_ns())
    return codec.encode(
        signing.sign(inner, KEY), mission_id=outer_mission, sender=outer_sender, seq=1, stamp_ns=time.time_ns()
    )


BUNDLE_CASES = {
    "mission_mismatch": lambda: _signed(_bundle(), outer_mission="other-mission"),
    "wrong_mission": lambda: _signed(_bundle(mission_id="other-mission")),
    "sender_mismatch": lambda: _signed(_bundle(), outer_sender="explorer-2"),  # a relay re-wraps a genuine bundle
    "explorer_id_mismatch": lambda: _signed(_bundle("explorer-2")),
    "signer_mismatch": lambda: _signed(_bundle("explorer-2"), inner_sender="explorer-2", outer_sender="explorer-2"),
}
OTHER_CASES = [
    ("chunk", "chunk_hash_mismatch"),
    ("chunk", "chunk_sender_mismatch"),
    ("stats", "stats_name_mismatch"),
]  # tested below and above


@pytest.fixture(scope="module")
def receiver():
    from inspector_stub.receiver import InspectorReceiver

    with open_session() as session:
        rx = InspectorReceiver(
            session,
            KEYS,
            _Store(),
            "inspector-1",
            lambda b: None,
            trusted_keys=[KEY.public_key()],
            explorer_id="explorer-1",
        )
        yield rx
        rx.close()


class _Store:
    def __init__(self):
        self.data: dict[str, bytes] = {}

    def has(self, content_hash: str) -> bool:
        return content_hash in self.data

    def put(self, data: bytes) -> str:
        from explorer.handover.chunk_store import chunk_id as content_hash

        self.data[content_hash(data)] = data
        return content_hash(data)


@pytest.mark.parametrize("reason", list(BUNDLE_CASES))
def test_a_bundle_naming_its_explorer_inconsistently_is_refused(receiver, reason):
    receiver.stats = NodeStats("inspector")
    assert receiver.open_bundle(BUNDLE_CASES[reason]()) is None
    assert receiver.stats.errors == {reason: 1}
    assert receiver.open_bundle(_signed(_bundle())) is not None  # the genuine one passes
    assert receiver.stats.errors == {reason: 1}


class _Reply:
    def __init__(self, payload: bytes):
        self.ok = _Sample("unused", payload)


class _ChunkSession:
    def __init__(self, blobs: list[bytes]):
        self.blobs = blobs

    def get(self, key, timeout, consolidation=None):  # the chunk channel asks for every reply
        return [_Reply(b) for b in self.blobs]


def test_chunks_must_match_the_hash_and_come_from_the_bundles_explorer(receiver):
    from explorer.handover.chunk_store import chunk_id as content_hash
    from schema.messages import MapTileRef

    data, other = b"tile bytes", b"other tile"
    tile = MapTileRef(
        tile_key="0_0_0", content_hash=content_hash(data), codec="test", n_points=1, n_bytes=len(data), max_error_m=0.01
    )
    chunk = lambda d, sender: codec.encode(  # noqa: E731
        MapChunk(content_hash=content_hash(d), data=d), mission_id=MISSION, sender=sender, seq=0, stamp_ns=1
    )
    receiver.stats, receiver._bundle_sender, session = NodeStats("inspector"), "explorer-1", receiver.session
    try:
        receiver.session = _ChunkSession([chunk(other, "explorer-1"), chunk(data, "relay")])
        assert receiver._fetch(tile) is False and not receiver.store.has(tile.content_hash)
        assert receiver.stats.errors == {"chunk_hash_mismatch": 1, "chunk_sender_mismatch": 1}
        receiver.session = _ChunkSession([chunk(data, "explorer-1")])
        assert receiver._fetch(tile) is True and receiver.store.has(tile.content_hash)
    finally:
        receiver.session = session


def test_a_message_on_a_key_of_no_known_kind_is_dropped():
    stats = NodeStats("receiver")
    blob = codec.encode(_odom(), mission_id=MISSION, sender="explorer-1", seq=1, stamp_ns=1)
    assert decode_counted(blob, Odometry, stats, key=f"persephone/{MISSION}/explorer-1/odom/extra") is None
    assert stats.errors == {"unknown_key": 1}
