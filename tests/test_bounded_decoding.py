"""Bounded decoding (issue 20 part 1): every message kind is held to the bound its stated limits
give (schema/limits.py) before anything is built or validated, so a hostile message costs what
its kind may legitimately cost. The 2.1 MB ack of 2 M entries that once took 8.8 s of CPU and
2.3 GB of RSS to refuse is the known answer."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from typing import Annotated

import hypothesis.strategies as st
import pytest
from hypothesis import given, settings
from pydantic import BaseModel, Field, ValidationError

from schema import codec, limits
from schema.errors import MalformedMessageError, OversizedMessageError
from schema.messages import MESSAGE_TYPES, SCHEMA_VERSION, Ack, HandoverBundle, Message

ENTRIES = 2_097_052  # the attack's count: one-byte integers, 2.1 MB on the wire


def _ack_tree(tiles_held: list) -> dict:
    return {
        "identifier": "persephone.handover",
        "schema_version": SCHEMA_VERSION,
        "kind": "ack",
        "mission_id": "m",
        "sender": "inspector-1",
        "seq": 1,
        "stamp_ns": 1,
        "payload": {"inspector_id": "inspector-1", "mission_id": "m", "bundle_version": 1, "tiles_held": tiles_held},
    }


def test_every_kind_is_bounded():
    """kind_bound walks every field: an unbounded list, string, bytes or array would raise."""
    for kind, model in MESSAGE_TYPES.items():
        bound = codec.kind_bound(model)
        assert 0 < bound.max_bytes <= limits.MAX_MESSAGE_BYTES, kind
        assert 0 < bound.max_values <= limits.MAX_MESSAGE_VALUES, kind
    # The Inspector-sent ack is bounded by its stated limit, not by the global ceilings.
    ack = codec.kind_bound(Ack)
    assert ack.max_values < limits.MAP_TILES + limits.NEWER_MINOR_VALUES + 100
    assert ack.max_bytes < limits.MAP_TILES * (limits.SHA256_HEX + 8) + limits.NEWER_MINOR_BYTES + 10_000


def test_an_unbounded_field_is_found():
    class Loose(BaseModel):
        names: list[Annotated[str, Field(max_length=8)]]

    class Looser(BaseModel):
        note: str

    class Nested(BaseModel):
        inner: list[Looser] = Field(max_length=3)

    with pytest.raises(limits.UnboundedFieldError, match="Loose.names"):
        limits._model_bound(Loose)
    with pytest.raises(limits.UnboundedFieldError, match="Looser.note"):
        limits._model_bound(Nested)


def test_flooded_ack_is_refused_before_anything_is_built(monkeypatch):
    """With the kind expected, the ack is refused by its byte and value bound before msgpack
    builds a tree and before pydantic sees an element."""
    blob = codec.pack_tree(_ack_tree([1] * ENTRIES))
    assert 2_000_000 < len(blob) < 2_200_000

    def forbidden(*args, **kwargs):
        raise AssertionError("the decoder built or validated the flooded ack")

    monkeypatch.setattr(codec.msgpack, "unpackb", forbidden)
    monkeypatch.setattr(Ack, "model_validate", forbidden)
    with pytest.raises(OversizedMessageError, match="more than"):
        codec.decode(blob, expected_kind=Ack)


def test_flooded_ack_without_expected_kind_is_refused_before_validation(monkeypatch):
    """Without an expected kind the tree is built under the global value ceiling, then the
    kind the envelope names bounds it before the payload is validated."""
    blob = codec.pack_tree(_ack_tree([1] * ENTRIES))

    def forbidden(*args, **kwargs):
        raise AssertionError("the flooded ack reached validation")

    monkeypatch.setattr(Ack, "model_validate", forbidden)
    with pytest.raises(OversizedMessageError, match="kind's bound"):
        codec.decode(blob)


def test_flooded_ack_costs_little_memory():
    """Peak RSS of a fresh process decoding the 2.1 MB ack, against the same process before:
    under 50 MB more (it was 2,267 MB more)."""
    script = textwrap.dedent(
        f"""
        import resource, sys
        from schema import codec
        from schema.errors import OversizedMessageError
        from schema.messages import Ack
        sys.path.insert(0, {str(__file__.rsplit("/", 1)[0])!r})
        from test_bounded_decoding import ENTRIES, _ack_tree
        blob = codec.pack_tree(_ack_tree([1] * ENTRIES))
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        refused = 0
        for _ in range(5):
            for kind in (Ack, None):
                try:
                    codec.decode(blob, expected_kind=kind)
                except OversizedMessageError:
                    refused += 1
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        print(refused, (after - before) // 1024)
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout.split()
    refused, added_mb = int(out[0]), int(out[1])
    assert refused == 10
    assert added_mb < 50, f"decoding the flooded ack added {added_mb} MB of peak RSS"


def test_largest_legitimate_ack_decodes():
    """An ack at its stated limit (every tile of the largest map held) is a legitimate message."""
    hashes = [f"{i:064x}" for i in range(limits.MAP_TILES)]
    ack = Ack(inspector_id="inspector-1", mission_id="m", bundle_version=1, tiles_held=hashes, complete=True)
    blob = codec.encode(ack, mission_id="m", sender="inspector-1", seq=1, stamp_ns=1)
    assert len(codec.decode_as(blob, Ack).tiles_held) == limits.MAP_TILES
    tree = codec.unpack_tree(blob)
    tree["payload"]["tiles_held"].append(hashes[0])
    with pytest.raises(MalformedMessageError, match="at most 65536 items"):
        codec.decode_as(codec.pack_tree(tree), Ack)


def _list_fields(model: type[BaseModel]) -> list[tuple[str, int]]:
    """(field, max_length) of every list field of a model."""
    out = []
    for name, field in model.model_fields.items():
        if getattr(field.annotation, "__origin__", None) is list:
            out.append((name, limits._max_len(list(field.metadata), name)))
    return out


@settings(max_examples=30, deadline=None)
@given(
    kind=st.sampled_from(sorted(k for k, m in MESSAGE_TYPES.items() if _list_fields(m))),
    junk=st.sampled_from([0, "x", None, {"a": 1}, [1, 2]]),
)
def test_an_over_long_list_costs_one_error(kind, junk):
    """Every list field of every kind fails fast: a list of invalid entries one over its bound
    is refused with a short message, never one error per element."""
    model: type[Message] = MESSAGE_TYPES[kind]

    def errors(payload: dict) -> int:
        with pytest.raises(ValidationError) as info:
            model.model_validate(payload)
        return info.value.error_count()

    for name, max_length in _list_fields(model):
        if max_length > 100_000:
            continue
        # the errors of one bad entry (its own fields') and one more at most for the length
        assert errors({name: [junk] * (max_length + 1)}) <= errors({name: [junk]}) + 1, (kind, name)


def test_bundle_carries_a_run_epoch_and_old_bundles_still_decode():
    """(1.4) run_epoch is optional: a 1.3 bundle (no field) decodes with an empty epoch."""
    from schema.generate import golden_messages

    bundle = golden_messages()["handover_bundle"]
    assert isinstance(bundle, HandoverBundle)
    tree = codec.unpack_tree(codec.encode(bundle, mission_id="m", sender="e", seq=1, stamp_ns=1))
    tree["schema_version"] = "1.3.0"
    tree["payload"].pop("run_epoch", None)
    assert codec.decode_as(codec.pack_tree(tree), HandoverBundle).run_epoch == ""
    tree["payload"]["run_epoch"] = "NOT-HEX"
    with pytest.raises(MalformedMessageError, match="run_epoch"):
        codec.decode_as(codec.pack_tree(tree), HandoverBundle)
