"""The stated limits every message is bounded by, and each kind's bound derived from them.

Every list, string and bytes field of `schema.messages` takes its `max_length` from a limit
here, and every array with a free dimension its `max_len`. `bound_in_envelope` (called as
`schema.codec.kind_bound(model)`) walks a model's fields and adds up what its largest
legitimate message can hold: msgpack bytes and values
(every map, list, string, number counted once). The codec checks a message against its kind's
bound before it builds or validates anything, so a hostile message costs what its kind may
legitimately cost, not what its size or the global ceilings allow (docs/schema.md, Limits).

A bound that multiplies nested maxima (areas x deposits per area) overstates what the model's
own consistency checks admit; the global ceilings `MAX_MESSAGE_BYTES` and `MAX_MESSAGE_VALUES`
cap those kinds, which only the Explorer may send (the access control) or that arrive signed.
"""

from __future__ import annotations

import types
import typing
from dataclasses import dataclass
from functools import cache
from typing import Any, Union

import annotated_types
import numpy as np
from pydantic import BaseModel
from pydantic.fields import FieldInfo

# Ceilings for any message, whatever its kind (a map snapshot of MAP_POINTS is the largest).
MAX_MESSAGE_BYTES = 256 * 1024 * 1024
# Each value becomes a Python object of ~70-230 bytes: 2**21 of them cap a tree near 0.3 GB.
MAX_MESSAGE_VALUES = 2**21

# The stated limits. Each is several times what the longest missions measured so far needed
# (docs/scale.md: the 30-minute mission, 7.1 M map voxels in ~500 tiles, 426 deposits).
NAME_CHARS = 200  # an id (mission, robot, Inspector, frame), a mineral, a codec or key name
PROMPTS = 64  # prompts of one mission
PROMPT_CHARS = 200
SCAN_POINTS = 2**21  # points of one LiDAR scan (a 128 x 2048 scan is 262,144)
MAP_TILES = 2**16  # tiles of one map (10 m tiles: 6.5 M m2 of floor plan)
MAP_POINTS = 2**24  # voxels of one map snapshot (16.8 M; the 30-minute mission had 7.1 M)
DEPOSITS = 8192  # deposits of one scene graph
POLYGONS = 16384  # polygons of one bundle, every part of every deposit
POLYGONS_PER_DEPOSIT = 64  # parts a split deposit may have
AREAS = DEPOSITS  # an area holds at least one deposit
DEPOSITS_PER_AREA = 1024
INSPECTORS = 256  # Inspectors of one mission
EXPLORERS = 64  # (1.5) Explorers of one mission (a fleet)
SOURCES_PER_TARGET = EXPLORERS  # (1.5) (Explorer, deposit) pairs one planned deposit merges, at most one per Explorer
VIEWPOINTS_PER_TARGET = 4096  # coverage viewpoints of one polygon
CHUNK_BYTES = 64 * 1024 * 1024  # one map tile's compressed chunk
BUNDLE_BYTES = 128 * 1024 * 1024  # one encoded bundle, inside a SignedBundle
SIGNATURE_BYTES = 64  # Ed25519
SHA256_HEX = 64
# Room for the fields a newer minor version may add to a kind (this decoder ignores them):
# a newer minor's additions must fit in it, or older decoders refuse its messages
# (docs/schema.md, versioning policy).
NEWER_MINOR_BYTES = 64 * 1024
NEWER_MINOR_VALUES = 1024


@dataclass(frozen=True)
class MaxBytes:
    """Annotation of a bytes field: at most `n` bytes. Not pydantic's max_length, whose JSON
    Schema would count the base64 characters of the JSON rendering; the model checks it."""

    n: int

    def check(self, value: bytes, name: str) -> None:
        if len(value) > self.n:
            raise ValueError(f"{name} holds {len(value)} bytes, over the bound of {self.n}")


@dataclass(frozen=True)
class KindBound:
    """What the largest legitimate message of a kind holds: msgpack bytes and values, envelope
    included, capped by the global ceilings."""

    max_bytes: int
    max_values: int


class UnboundedFieldError(TypeError):
    """A list, string or bytes field with no max_length, or an array with a free dimension and
    no max_len: the schema must bound every one."""


# Bytes of a msgpack scalar at most (a float 64 or int 64 with its type byte) and of a
# container or bin header at most (type byte + 32-bit length).
_SCALAR = 9
_HEADER = 5


def _max_len(metadata: list[Any], where: str) -> int:
    for m in metadata:
        if isinstance(m, annotated_types.MaxLen):
            return m.max_length
    raise UnboundedFieldError(f"{where} has no max_length")


def _bound(tp: Any, metadata: list[Any], where: str) -> tuple[int, int]:
    """(bytes, values) of the largest value of type `tp` with `metadata` (Field constraints).
    An array field is known by its `schema.arrays.Array` marker's `wire_bound` (not imported:
    arrays asks this module for an array's bound)."""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        inner, *extra = typing.get_args(tp)
        # a Field(...) inside Annotated keeps its constraints in its own metadata
        flat = [c for m in extra for c in (m.metadata if isinstance(m, FieldInfo) else [m])]
        return _bound(inner, [*metadata, *flat], where)
    for m in metadata:
        if callable(getattr(m, "wire_bound", None)):
            return m.wire_bound(where)
    if origin is typing.Literal:
        # a choice of constants (str, int, bool): its longest
        return max((_HEADER + 4 * len(v) if isinstance(v, str) else _SCALAR) for v in typing.get_args(tp)), 1
    if origin in (Union, types.UnionType):
        parts = [_bound(t, metadata, where) for t in typing.get_args(tp) if t is not type(None)]
        return max(p[0] for p in parts), max(p[1] for p in parts)
    if origin is list:
        (item,) = typing.get_args(tp)
        n = _max_len(metadata, where)
        item_bytes, item_values = _bound(item, [], f"{where}[]")
        return _HEADER + n * item_bytes, 1 + n * item_values
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return _model_bound(tp)
    if tp is str:
        # UTF-8: at most 4 bytes a character; a pattern's characters (hex, digits, "_") are ASCII
        per_char = 1 if any(getattr(m, "pattern", None) for m in metadata) else 4
        return _HEADER + per_char * _max_len(metadata, where), 1
    if tp is bytes:
        bound = next((m.n for m in metadata if isinstance(m, MaxBytes)), None)
        if bound is None:
            raise UnboundedFieldError(f"{where} has no MaxBytes")
        return _HEADER + bound, 1
    if tp in (int, float, bool, type(None)):
        return _SCALAR, 1
    raise UnboundedFieldError(f"{where}: no bound known for type {tp!r}")


@cache
def _model_bound(model: type[BaseModel], exclude: frozenset[str] = frozenset()) -> tuple[int, int]:
    total_bytes, total_values = _HEADER, 1
    for name, field in model.model_fields.items():
        if name in exclude:
            continue
        field_bytes, field_values = _bound(field.annotation, list(field.metadata), f"{model.__name__}.{name}")
        # the key (a str of the field's name) and its value
        total_bytes += _HEADER + len(name) + field_bytes
        total_values += 1 + field_values
    return total_bytes, total_values


@cache
def bound_in_envelope(model: type[BaseModel], envelope: type[BaseModel]) -> KindBound:
    """The bound of one message kind inside `envelope` (`schema.messages.Envelope`, given, not
    imported: messages takes its limits from here; `schema.codec.kind_bound` passes it).
    Raises UnboundedFieldError when a field of the model (or of a model inside it) is unbounded."""
    env_bytes, env_values = _model_bound(envelope, frozenset({"payload"}))
    env_bytes, env_values = env_bytes + _HEADER + len("payload"), env_values + 1
    payload_bytes, payload_values = _model_bound(model)
    return KindBound(
        max_bytes=min(env_bytes + payload_bytes + NEWER_MINOR_BYTES, MAX_MESSAGE_BYTES),
        max_values=min(env_values + payload_values + NEWER_MINOR_VALUES, MAX_MESSAGE_VALUES),
    )


def array_wire_bound(dtype: str, shape: tuple[int | None, ...], max_len: int | None, where: str) -> tuple[int, int]:
    """(bytes, values) of an array's wire map {dtype, shape, data} at its largest."""
    n = 1
    for d in shape:
        if d is None:
            if max_len is None:
                raise UnboundedFieldError(f"{where}: array of shape {shape} has no max_len")
            d = max_len
        n *= d
    # the map, its three keys, the dtype string, the shape list and its ints, the data bin
    values = 1 + 3 + 1 + 1 + len(shape) + 1
    n_bytes = _HEADER + 3 * (_HEADER + 5) + (_HEADER + 4) + _HEADER + _SCALAR * len(shape)
    return n_bytes + _HEADER + n * np.dtype(dtype).itemsize, values
