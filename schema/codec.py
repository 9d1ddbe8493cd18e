"""The one module that touches msgpack: envelope + payload <-> bytes.

Wire format (docs/schema.md): a msgpack map with the envelope fields, `payload` being the
message's fields as a map; every ndarray is a map {dtype, shape, data=bin}. Decoding is strict
and bounded: the input size and its number of values are capped before parsing, msgpack
(unpackb) bounds every container by the size, ext types are refused, the identifier and the
major version are checked before the payload is looked at, and every failure is one of the
typed errors of `schema.errors`.

No other module imports msgpack (tests/test_project.py checks the whole repository): code that
must build or rewrite wire trees unchecked, to forge the invalid golden vectors or hostile test
input, goes through `pack_tree` / `unpack_tree` here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import ValidationError

from schema.arrays import MAX_ARRAY_ELEMENTS, to_wire
from schema.errors import (
    MalformedMessageError,
    OversizedMessageError,
    UnknownKindError,
    UnsupportedVersionError,
    WrongIdentifierError,
)
from schema.limits import MAX_MESSAGE_BYTES, MAX_MESSAGE_VALUES, KindBound, bound_in_envelope
from schema.messages import IDENTIFIER, MESSAGE_TYPES, SCHEMA_VERSION, Envelope, Message

_VERSION = re.compile(r"^(\d+)\.(\d+)\.(\d+)$")
SUPPORTED_MAJOR = int(SCHEMA_VERSION.split(".")[0])

M = TypeVar("M", bound=Message)


def kind_bound(model: type[Message]) -> KindBound:
    """The bound of one message kind, envelope included (`schema.limits.bound_in_envelope`).
    Raises UnboundedFieldError when a field of the model (or of a model inside it) is unbounded."""
    return bound_in_envelope(model, Envelope)


ExpectedKind = str | type[Message] | tuple[str | type[Message], ...] | None


@dataclass(frozen=True)
class Decoded:
    """A decoded message with its envelope header (payload already validated into `message`)."""

    envelope: Envelope
    message: Message


def _to_wire_tree(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return to_wire(value)
    if isinstance(value, dict):
        return {k: _to_wire_tree(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_to_wire_tree(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def encode(message: Message, *, mission_id: str, sender: str, seq: int, stamp_ns: int) -> bytes:
    """Message -> bytes, wrapped in an envelope of this schema version. Deterministic: the same
    message and header always give the same bytes."""
    if not message.KIND:
        raise TypeError(f"{type(message).__name__} is not a registered message kind")
    envelope = Envelope(kind=message.KIND, mission_id=mission_id, sender=sender, seq=seq, stamp_ns=stamp_ns, payload={})
    tree = envelope.model_dump(mode="python")
    tree["payload"] = _to_wire_tree(message.model_dump(mode="python"))
    return msgpack.packb(tree, use_bin_type=True)


def _refuse_ext(code: int, data: bytes) -> Any:
    raise MalformedMessageError(f"msgpack ext type {code} is not part of the schema")


def parse_version(text: Any) -> tuple[int, int, int]:
    match = _VERSION.match(text) if isinstance(text, str) else None
    if match is None:
        raise MalformedMessageError(f"schema_version {text!r} is not MAJOR.MINOR.PATCH")
    major, minor, patch = (int(g) for g in match.groups())
    return major, minor, patch


# msgpack first bytes 0xc4-0xdf -> (bytes of the length field, fixed bytes after it, values
# contained per unit of length): bin/str/ext skip their length in bytes, arrays and maps hold
# that many (maps twice as many) values.
_HEADERS: dict[int, tuple[int, int, int]] = {
    0xC4: (1, 0, 0),
    0xC5: (2, 0, 0),
    0xC6: (4, 0, 0),  # bin 8/16/32
    0xC7: (1, 1, 0),
    0xC8: (2, 1, 0),
    0xC9: (4, 1, 0),  # ext 8/16/32 (type byte, then data)
    0xCA: (0, 4, 0),
    0xCB: (0, 8, 0),  # float 32/64
    0xCC: (0, 1, 0),
    0xCD: (0, 2, 0),
    0xCE: (0, 4, 0),
    0xCF: (0, 8, 0),  # uint 8-64
    0xD0: (0, 1, 0),
    0xD1: (0, 2, 0),
    0xD2: (0, 4, 0),
    0xD3: (0, 8, 0),  # int 8-64
    0xD4: (0, 2, 0),
    0xD5: (0, 3, 0),
    0xD6: (0, 5, 0),
    0xD7: (0, 9, 0),
    0xD8: (0, 17, 0),  # fixext
    0xD9: (1, 0, 0),
    0xDA: (2, 0, 0),
    0xDB: (4, 0, 0),  # str 8/16/32
    0xDC: (2, 0, 1),
    0xDD: (4, 0, 1),  # array 16/32
    0xDE: (2, 0, 2),
    0xDF: (4, 0, 2),  # map 16/32
}


def _check_value_count(data: bytes, limit: int) -> int:
    """Walk the first msgpack value's headers without building anything and refuse it if it
    holds more than `limit` values; returns how many it holds. Cheap for real messages (arrays
    are single bin values); a hostile one costs at most `limit` steps. Truncation and bad bytes
    are left to unpackb."""
    i, n, pending, count = 0, len(data), 1, 0
    while pending and i < n:
        pending -= 1
        count += 1
        if count > limit:
            raise OversizedMessageError(f"message holds more than {limit} values")
        b = data[i]
        i += 1
        if b <= 0x7F or b >= 0xE0 or b in (0xC0, 0xC2, 0xC3):  # fixint, nil, false, true
            continue
        if b <= 0x8F:  # fixmap
            pending += 2 * (b & 0x0F)
        elif b <= 0x9F:  # fixarray
            pending += b & 0x0F
        elif b <= 0xBF:  # fixstr
            i += b & 0x1F
        elif b in _HEADERS:
            width, fixed, per = _HEADERS[b]
            length = int.from_bytes(data[i : i + width], "big") if width else 0
            i += width
            if per:
                pending += per * length
            else:
                i += fixed + length
        else:  # 0xc1 is never used: unpackb rejects it
            return count
    return count


def _expected_models(expected_kind: ExpectedKind) -> tuple[type[Message], ...]:
    if expected_kind is None:
        return tuple(MESSAGE_TYPES.values())
    kinds = expected_kind if isinstance(expected_kind, tuple) else (expected_kind,)
    models = []
    for kind in kinds:
        model = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else kind
        if model is None or MESSAGE_TYPES.get(model.KIND) is not model:
            raise ValueError(f"{kind!r} is not a registered message kind")
        models.append(model)
    return tuple(models)


def decode(
    data: bytes,
    *,
    expected_kind: ExpectedKind = None,
    max_bytes: int = MAX_MESSAGE_BYTES,
    max_values: int = MAX_MESSAGE_VALUES,
) -> Decoded:
    """bytes -> (envelope, message). Raises a `schema.errors.SchemaError` subclass on any fault.

    `expected_kind`: the kind (or a tuple of kinds) the caller accepts; any other is refused.
    The message is held to its kind's bound (`kind_bound`) before anything is
    built: with `expected_kind` given, to the largest bound of the kinds expected before the
    bytes are parsed, then to the bound of the kind the envelope names before the payload is
    validated. `max_bytes` / `max_values` tighten the bounds further."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MalformedMessageError(f"expected bytes, got {type(data).__name__}")
    expected = _expected_models(expected_kind)
    max_bytes = min(max_bytes, max(kind_bound(m).max_bytes for m in expected))
    max_values = min(max_values, max(kind_bound(m).max_values for m in expected))
    if len(data) > max_bytes:
        raise OversizedMessageError(f"message of {len(data)} bytes exceeds the bound of {max_bytes}")
    data = bytes(data)
    n_values = _check_value_count(data, max_values)
    try:
        tree = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_refuse_ext)
    except MalformedMessageError:
        raise
    except msgpack.ExtraData as exc:
        raise MalformedMessageError(f"trailing bytes after the message: {exc}") from None
    except Exception as exc:  # msgpack raises ValueError, FormatError, StackError, UnicodeDecodeError...
        raise MalformedMessageError(f"not a complete msgpack message ({type(exc).__name__}: {exc})") from None
    if not isinstance(tree, dict):
        raise MalformedMessageError(f"top level must be a map, got {type(tree).__name__}")
    if tree.get("identifier") != IDENTIFIER:
        raise WrongIdentifierError(f"identifier {tree.get('identifier')!r} is not {IDENTIFIER!r}")
    major, _, _ = parse_version(tree.get("schema_version"))
    if major != SUPPORTED_MAJOR:
        raise UnsupportedVersionError(
            f"schema_version {tree['schema_version']} has major {major}; this decoder implements {SUPPORTED_MAJOR}.x (its own is {SCHEMA_VERSION})"
        )
    named = tree.get("kind")
    model = MESSAGE_TYPES.get(named) if isinstance(named, str) else None
    if model is not None and model in expected:
        bound = kind_bound(model)
        if len(data) > bound.max_bytes or n_values > bound.max_values:
            raise OversizedMessageError(
                f"{named} message of {len(data)} bytes and {n_values} values exceeds its kind's bound of "
                f"{bound.max_bytes} bytes and {bound.max_values} values"
            )
    _check_array_bounds(tree)
    try:
        envelope = Envelope.model_validate(tree)
    except ValidationError as exc:
        raise MalformedMessageError(f"bad envelope: {_summary(exc)}") from None
    if model is None:
        raise UnknownKindError(f"unknown message kind {envelope.kind!r}; known: {sorted(MESSAGE_TYPES)}")
    if model not in expected:
        want = " or ".join(repr(m.KIND) for m in expected)
        raise UnknownKindError(f"expected a {want} message, got {envelope.kind!r}")
    try:
        message = model.model_validate(envelope.payload)
    except ValidationError as exc:
        raise MalformedMessageError(f"bad {envelope.kind} payload: {_summary(exc)}") from None
    return Decoded(envelope=envelope.model_copy(update={"payload": {}}), message=message)


def _check_array_bounds(tree: Any) -> None:
    """Reject any array map whose declared shape needs more elements than the bound or more
    bytes than it carries, before anything is built from it."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, list):
            stack.extend(node)
            continue
        if not isinstance(node, dict):
            continue
        shape, data = node.get("shape"), node.get("data")
        if set(node) == {"dtype", "shape", "data"} and isinstance(shape, list) and isinstance(data, bytes):
            n_elements = 1
            for d in shape:
                if not isinstance(d, int) or d < 0:
                    break  # malformed, not oversized: the model validator reports it
                n_elements *= d
                if n_elements > MAX_ARRAY_ELEMENTS:
                    raise OversizedMessageError(
                        f"array declares shape {shape}, over the bound of {MAX_ARRAY_ELEMENTS} elements"
                    )
            else:
                if n_elements > len(data):
                    # Every wire dtype is at least one byte per element.
                    raise OversizedMessageError(
                        f"array declares {n_elements} elements of shape {shape} but carries {len(data)} bytes"
                    )
            continue
        stack.extend(node.values())


def pack_tree(tree: Any) -> bytes:
    """Plain values (maps, lists, str, int, float, bool, None, bytes) -> msgpack bytes, with no
    envelope and no validation. For tools that forge messages (invalid golden vectors, hostile
    test input); a real sender uses `encode`."""
    return msgpack.packb(tree, use_bin_type=True)


def unpack_tree(data: bytes) -> Any:
    """msgpack bytes -> plain values, with no checks beyond msgpack's own: the wire tree of a
    message, for tools that inspect or rewrite it. Untrusted input goes through `decode`."""
    return msgpack.unpackb(bytes(data), raw=False)


def decode_as(data: bytes, model: type[M], **kwargs: Any) -> M:
    """decode() and check the kind; returns just the message."""
    return decode(data, expected_kind=model, **kwargs).message  # type: ignore[return-value]


def _summary(exc: ValidationError, limit: int = 3) -> str:
    # Every list field fails fast and is bounded (schema.limits), so errors() stays short: a
    # hostile list costs one error, not one per element.
    parts = [f"{'.'.join(map(str, e['loc'])) or '<root>'}: {e['msg']}" for e in exc.errors()[:limit]]
    more = exc.error_count() - limit
    return "; ".join(parts) + (f" (+{more} more)" if more > 0 else "")
