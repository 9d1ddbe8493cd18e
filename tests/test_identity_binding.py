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

from explorer.channels import (
    IDENTITY_RULES,
    SECURITY_DOC,
    Keys,
    parse_key,
    render_identity_table,
    security_doc_with_table,
)
from explorer.config import BudgetConfig
from explorer.handover.budget import handover_budgets
from explorer.node_stats import NodeStats, decode_counted, stats_body
from explorer.transport import open_session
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
        "docs/security.md's identity table is stale: run `python -m explorer.channels`"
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
        KEYS.ack("explorer-1", "inspector-2"): ("ack", "inspector-2", None),
        KEYS.bundle("explorer-1"): ("bundle", "explorer-1", None),
        KEYS.chunk("explorer-2", "ab12"): ("chunk", "explorer-2", "ab12"),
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
    # (1.5) the handover's keys name their Explorer; no other key does
    explorers = {key: parse_key(key).explorer for key in cases}
    assert explorers[KEYS.ack("explorer-1", "inspector-2")] == explorers[KEYS.bundle("explorer-1")] == "explorer-1"
    assert explorers[KEYS.chunk("explorer-2", "ab12")] == "explorer-2"
    assert [k for k, e in explorers.items() if e is None] == [k for k in cases if "/handover/" not in k]
    for bad in (
        "persephone/m",
        "other/m/explorer-1/handover/bundle",
        "persephone/m/handover/bundle",  # schema 1.4's key: no Explorer named
        "persephone/m/handover/chunk/ab12",
        "persephone/m/explorer-1/handover/ack",
        "persephone/m/explorer-1/mapx",
        "persephone//explorer-1/map",
    ):
        with pytest.raises(ValueError):
            parse_key(bad)


def _ack(inspector_id="inspector-1", mission_id=MISSION) -> Ack:
    return Ack(inspector_id=inspector_id, mission_id=mission_id, bundle_version=1, tiles_held=[], complete=True)


def _odom() -> Odometry:
    return Odometry(stamp_ns=1, position=np.zeros(3), orientation_xyzw=[0, 0, 0, 1.0])


# (key kind, reason, key, message, envelope mission, envelope sender): each forges one claim.
KEY_CASES = [
    ("ack", "mission_mismatch", KEYS.ack("explorer-1", "inspector-1"), _ack(), "other-mission", "inspector-1"),
    ("ack", "sender_mismatch", KEYS.ack("explorer-1", "inspector-1"), _ack(), MISSION, "inspector-3"),
    ("ack", "ack_name_mismatch", KEYS.ack("explorer-1", "inspector-1"), _ack("inspector-3"), MISSION, "inspector-1"),
    (
        "ack",
        "ack_mission_mismatch",
        KEYS.ack("explorer-1", "inspector-1"),
        _ack(mission_id="other-mission"),
        MISSION,
        "inspector-1",
    ),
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
    service.stats, service.acks, service.budgets = NodeStats("handover"), {}, handover_budgets(BudgetConfig())
    key = KEYS.ack("explorer-1", "inspector-1")
    service.take_ack(
        key, codec.encode(_ack("inspector-3"), mission_id=MISSION, sender="inspector-1", seq=1, stamp_ns=1)
    )
    service.take_ack(
        key, codec.encode(_ack("inspector-3"), mission_id=MISSION, sender="inspector-3", seq=1, stamp_ns=1)
    )
    assert service.acks == {} and service.stats.errors == {"ack_name_mismatch": 1, "sender_mismatch": 1}
    service.take_ack(key, codec.encode(_ack(), mission_id=MISSION, sender="inspector-1", seq=2, stamp_ns=1))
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
        KEYS.map("explorer-1"), codec.encode(tiles, mission_id=MISSION, sender="inspector-1", seq=1, stamp_ns=1)
    )
    assert node.core._manifest is None and node.stats.errors == {"sender_mismatch": 1}
    node.on_map(KEYS.map("explorer-1"), codec.encode(tiles, mission_id=MISSION, sender="explorer-1", seq=1, stamp_ns=1))
    assert node.core._manifest is not None


def test_stats_replies_must_name_their_key():
    stats = NodeStats("monitor")
    key = KEYS.stats("explorer-1", "map")
    assert (
        stats_body(key, json.dumps({"robot": "explorer-1", "node": "map", "frames": 3}).encode(), stats)["frames"] == 3
    )
    for body in ({"robot": "inspector-1", "node": "map"}, {"robot": "explorer-1", "node": "handover"}, {"node": "map"}):
        assert stats_body(key, json.dumps(body).encode(), stats) is None
    assert stats_body(key, b"not json", stats) is None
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
    # (1.5) explorer-1's genuine bundle put on explorer-2's key (by a relay: explorer-2's own certificate may put
    # there, but cannot sign as explorer-1)
    "key_explorer_mismatch": lambda: (_signed(_bundle()), KEYS.bundle("explorer-2")),
    # a bundle naming explorer-2 throughout, on explorer-2's key, signed with explorer-1's key
    "signer_mismatch": lambda: (
        _signed(_bundle("explorer-2"), inner_sender="explorer-2", outer_sender="explorer-2"),
        KEYS.bundle("explorer-2"),
    ),
}


def _payload_and_key(case) -> tuple[bytes, str]:
    """A case's forged payload and the key it comes on (explorer-1's bundle key unless it says)."""
    return case if isinstance(case, tuple) else (case, KEYS.bundle("explorer-1"))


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
    assert receiver.open_bundle(*_payload_and_key(BUNDLE_CASES[reason]())) is None
    assert receiver.stats.errors == {reason: 1}
    assert receiver.open_bundle(_signed(_bundle()), KEYS.bundle("explorer-1")) is not None  # the genuine one passes
    assert receiver.stats.errors == {reason: 1}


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
    receiver.stats, receiver._bundle_sender = NodeStats("inspector"), "explorer-1"
    assert not receiver.take_chunk(tile, chunk(other, "explorer-1")) and not receiver.take_chunk(
        tile, chunk(data, "relay")
    )
    assert not receiver.store.has(tile.content_hash)
    assert receiver.stats.errors == {"chunk_hash_mismatch": 1, "chunk_sender_mismatch": 1}
    assert receiver.take_chunk(tile, chunk(data, "explorer-1")) and receiver.store.has(tile.content_hash)


def test_a_message_on_a_key_of_no_known_kind_is_dropped():
    stats = NodeStats("receiver")
    blob = codec.encode(_odom(), mission_id=MISSION, sender="explorer-1", seq=1, stamp_ns=1)
    assert decode_counted(blob, Odometry, stats, key=f"persephone/{MISSION}/explorer-1/odom/extra") is None
    assert stats.errors == {"unknown_key": 1}
