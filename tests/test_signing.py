"""Bundle signatures (schema/signing.py) and the Inspector's signature policy, without a network;
the security config's consistency checks."""

from __future__ import annotations

import logging

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from explorer.config import load_config
from explorer.transport import TlsFiles
from inspector_stub.receiver import InspectorReceiver
from inspector_stub.rollback import RollbackGuard
from schema import codec, signing
from schema.errors import SchemaError, SignatureError, UnknownKindError
from schema.generate import golden_messages, golden_signing_key
from schema.messages import HandoverBundle

BUNDLE = golden_messages()["handover_bundle"]
KEY = golden_signing_key()
INNER = codec.encode(BUNDLE, mission_id="golden-mission", sender="explorer-1", seq=3, stamp_ns=1)


def _is_bundle(message) -> bool:
    """The golden bundle (models with arrays do not compare with ==: re-encode instead)."""
    return (
        isinstance(message, HandoverBundle)
        and codec.encode(message, mission_id="golden-mission", sender="explorer-1", seq=3, stamp_ns=1) == INNER
    )


def _signed(key=KEY, inner=INNER) -> bytes:
    return codec.encode(signing.sign(inner, key), mission_id="golden-mission", sender="explorer-1", seq=3, stamp_ns=1)


def _receiver(trusted) -> InspectorReceiver:
    """The receiver's policy without its session: open_bundle needs none."""
    receiver = InspectorReceiver.__new__(InspectorReceiver)
    from explorer.channels import Keys
    from explorer.node_stats import NodeStats

    receiver.stats, receiver.trusted_keys = NodeStats("inspector"), list(trusted)
    receiver.keys, receiver.explorer_id = Keys(BUNDLE.mission_id), None
    receiver.guard, receiver.accepted_path = RollbackGuard(), None
    return receiver


def test_sign_verify_round_trip_and_key_id():
    signed = signing.sign(INNER, KEY)
    assert signed.key_id == signing.key_id(KEY.public_key()) and len(signed.signature) == 64
    assert _is_bundle(signing.verify(signed, KEY.public_key()).message)


def test_every_altered_byte_is_caught():
    signed = signing.sign(INNER, KEY)
    for i in range(0, len(INNER), max(1, len(INNER) // 97)):
        altered = bytearray(INNER)
        altered[i] ^= 0x01
        with pytest.raises(SignatureError) as err:
            signing.verify(signed.model_copy(update={"bundle": bytes(altered)}), KEY.public_key())
        assert err.value.reason == "bad_signature"


def test_wrong_key_forged_key_id_and_foreign_algorithm():
    other = Ed25519PrivateKey.generate()
    with pytest.raises(SignatureError, match="unknown_signing_key"):
        signing.verify(signing.sign(INNER, other), KEY.public_key())
    forged = signing.sign(INNER, other).model_copy(update={"key_id": signing.key_id(KEY)})
    with pytest.raises(SignatureError, match="bad_signature"):
        signing.verify(forged, KEY.public_key())
    with pytest.raises(SignatureError, match="unsupported_algorithm"):
        signing.verify(signing.sign(INNER, KEY).model_copy(update={"algorithm": "rsa"}), KEY.public_key())


def test_the_domain_prefix_is_part_of_what_is_signed():
    bare = signing.sign(INNER, KEY).model_copy(update={"signature": KEY.sign(INNER)})
    with pytest.raises(SignatureError, match="bad_signature"):
        signing.verify(bare, KEY.public_key())


def test_signed_bytes_that_are_not_a_bundle_are_refused_after_the_check():
    ack = codec.encode(golden_messages()["ack"], mission_id="m", sender="e", seq=0, stamp_ns=0)
    with pytest.raises(UnknownKindError):
        signing.verify(signing.sign(ack, KEY), KEY.public_key())


def test_key_rotation_trusts_either_key():
    new = Ed25519PrivateKey.generate()
    for key in (KEY, new):
        assert _is_bundle(signing.verify(signing.sign(INNER, key), [KEY.public_key(), new.public_key()]).message)


def test_inspector_policy_with_a_trusted_key(caplog):
    receiver = _receiver([KEY.public_key()])
    assert _is_bundle(receiver.open_bundle(_signed()))
    with caplog.at_level(logging.WARNING):
        assert receiver.open_bundle(INNER) is None  # unsigned
        assert receiver.open_bundle(_signed(Ed25519PrivateKey.generate())) is None
        assert receiver.open_bundle(_signed()[:-5]) is None  # truncated: malformed, not a signature fault
    assert receiver.stats.errors == {"unsigned_bundle": 1, "unknown_signing_key": 1, "MalformedMessageError": 1}
    assert receiver.stats.received == 1
    assert (
        "rejected a bundle: unsigned_bundle" in caplog.text and "rejected a bundle: unknown_signing_key" in caplog.text
    )


def test_inspector_without_a_key_accepts_both_forms():
    receiver = _receiver([])
    assert _is_bundle(receiver.open_bundle(INNER))
    assert _is_bundle(receiver.open_bundle(_signed(Ed25519PrivateKey.generate())))
    assert receiver.stats.errors == {}


def test_key_files_from_make_certs_load(tmp_path):
    import subprocess
    from pathlib import Path

    subprocess.run(
        [str(Path(__file__).parents[1] / "deploy" / "tls" / "make-certs"), str(tmp_path)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    private, public = (
        signing.load_private_key(tmp_path / "bundle-signing.key"),
        signing.load_public_key(tmp_path / "bundle-signing.pub"),
    )
    assert signing.key_id(private) == signing.key_id(public)
    with pytest.raises(ValueError, match="not an Ed25519"):
        signing.load_private_key(tmp_path / "explorer-1.key")  # the TLS key is ECDSA


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["nodes.tls_root_ca=/ca.crt"], "together"),
        (["nodes.access_control=true"], "tls_"),
        (["nodes.tls_root_ca=/a", "nodes.tls_certificate=/b", "nodes.tls_private_key=/c"], "tls/HOST:PORT"),
    ],
)
def test_security_config_must_be_consistent(overrides, match):
    with pytest.raises(ValueError, match=match):
        load_config(overrides=overrides)


def test_secured_config_loads():
    cfg = load_config(
        overrides=[
            "nodes.endpoint=tls/0.0.0.0:7447",
            "nodes.tls_root_ca=/a",
            "nodes.tls_certificate=/b",
            "nodes.tls_private_key=/c",
            "nodes.access_control=true",
            "nodes.inspector_identities=[inspector-1, inspector-2]",
        ]
    )
    assert TlsFiles.of(cfg.nodes).certificate.name == "b" and cfg.nodes.inspector_identities == [
        "inspector-1",
        "inspector-2",
    ]
    assert isinstance(SchemaError("x"), ValueError) and issubclass(SignatureError, SchemaError)
    assert HandoverBundle.KIND == "handover_bundle"
