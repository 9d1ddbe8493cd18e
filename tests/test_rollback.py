"""No rollback (issue 20 part 5): an Inspector restarted with its OUT folder refuses a replayed
older genuine bundle, within an epoch by version and across epochs by creation time."""

from __future__ import annotations

import json

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from explorer.channels import Keys
from explorer.transport import open_session
from inspector_stub import rollback
from inspector_stub.receiver import InspectorReceiver
from schema import codec, signing
from schema.generate import MISSION, golden_messages
from schema.messages import HandoverBundle

KEY = Ed25519PrivateKey.generate()
EPOCH_A, EPOCH_B = "a" * 16, "b" * 16


def _bundle(version: int, epoch: str, created_ns: int) -> HandoverBundle:
    golden = golden_messages()["handover_bundle"]
    return golden.model_copy(update={"bundle_version": version, "run_epoch": epoch, "created_ns": created_ns})


def _signed(bundle: HandoverBundle) -> bytes:
    inner = codec.encode(
        bundle, mission_id=MISSION, sender=bundle.explorer_id, seq=bundle.bundle_version, stamp_ns=bundle.created_ns
    )
    signed = signing.sign(inner, KEY)
    return codec.encode(signed, mission_id=MISSION, sender=bundle.explorer_id, seq=bundle.bundle_version, stamp_ns=1)


def test_guard_orders_versions_within_and_across_epochs():
    guard = rollback.RollbackGuard()
    kid = "k" * 16
    v3 = _bundle(3, EPOCH_A, 3_000)
    assert guard.refusal(v3, kid, now_ns=10_000) is None and guard.accept(v3, kid)
    assert not guard.accept(v3, kid), "the same version again changes nothing"
    assert guard.refusal(v3, kid, now_ns=10_000) is None, "a re-delivery is not a rollback"
    assert guard.refusal(_bundle(2, EPOCH_A, 4_000), kid, 10_000)[0] == "rollback"
    assert guard.refusal(_bundle(4, EPOCH_A, 2_000), kid, 10_000) is None, "within an epoch the version decides"
    # another epoch: another run of the mission; older by creation time is refused
    assert guard.refusal(_bundle(9, EPOCH_B, 2_999), kid, 10_000)[0] == "rollback"
    assert guard.refusal(_bundle(1, EPOCH_B, 3_001), kid, 10_000) is None
    # another signer has its own record
    assert guard.refusal(_bundle(1, EPOCH_A, 1), "j" * 16, 10_000) is None
    assert rollback.is_newer(_bundle(1, EPOCH_B, 3_001), v3) and not rollback.is_newer(_bundle(2, EPOCH_A, 9_999), v3)
    aged = rollback.RollbackGuard(max_age_s=5.0)
    assert aged.refusal(_bundle(1, EPOCH_A, 0), kid, now_ns=6 * 10**9)[0] == "stale_bundle"
    assert aged.refusal(_bundle(1, EPOCH_A, 2 * 10**9), kid, now_ns=6 * 10**9) is None


def test_a_torn_record_is_an_error_not_a_fresh_start(tmp_path):
    path = tmp_path / "accepted_bundles.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="move it away"):
        rollback.load(path)


def test_restarted_inspector_refuses_a_replayed_older_bundle(tmp_path):
    """Two receiver instances on one OUT folder, as an Inspector before and after a restart, on
    a real Zenoh session; the second has never seen v2 itself."""
    path = tmp_path / "accepted_bundles.json"
    keys = Keys(MISSION)
    with open_session(mode="peer") as session:
        first = InspectorReceiver(
            session, keys, {}, "inspector-1", lambda b: None, trusted_keys=[KEY.public_key()], accepted_path=path
        )
        try:
            assert first.open_bundle(_signed(_bundle(1, EPOCH_A, 1_000))) is not None
            assert first.open_bundle(_signed(_bundle(2, EPOCH_A, 2_000))) is not None
        finally:
            first.close()
        record = json.loads(path.read_text())["records"][0]
        assert (record["run_epoch"], record["bundle_version"]) == (EPOCH_A, 2)

        second = InspectorReceiver(
            session, keys, {}, "inspector-1", lambda b: None, trusted_keys=[KEY.public_key()], accepted_path=path
        )
        try:
            assert second.open_bundle(_signed(_bundle(1, EPOCH_A, 1_000))) is None, "v1 replayed after v2"
            assert second.open_bundle(_signed(_bundle(7, "c" * 16, 500))) is None, "an older run's bundle"
            assert second.stats.as_dict()["errors"] == {"rollback": 2}
            assert second.open_bundle(_signed(_bundle(2, EPOCH_A, 2_000))) is not None, "the accepted version again"
            assert second.open_bundle(_signed(_bundle(1, EPOCH_B, 5_000))) is not None, "a later run of the mission"
        finally:
            second.close()
    assert json.loads(path.read_text())["records"][0]["run_epoch"] == EPOCH_B
