"""numpy arrays as pydantic fields, and their wire form.

In Python a field holds an `np.ndarray` of a fixed dtype and a shape pattern. On the wire (and
in the codec) an array is a map `{"dtype": "<f4", "shape": [N, 3], "data": <bytes>}`: raw
little-endian bytes in C order, never a per-element msgpack list. In the JSON export
(`model_dump(mode="json")`) an array is nested lists; the JSON Schema admits both forms, with
`data` as a base64 string in the JSON rendering of the wire form.

Declared by annotation: `Annotated[np.ndarray, Array("<f8", (4, 3))]`; `None` in a shape is
any length.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import GetCoreSchemaHandler, GetJsonSchemaHandler
from pydantic_core import PydanticCustomError, core_schema

# Only fixed-size little-endian (or single-byte) numeric types cross the link.
WIRE_DTYPES = frozenset({"|b1", "|i1", "|u1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "<f4", "<f8"})

# No array in any message may hold more than this many elements (a hostile `shape` cannot
# make the decoder allocate: data must also be present in the message, see `from_wire`).
MAX_ARRAY_ELEMENTS = 64 * 1024 * 1024


def to_wire(array: np.ndarray) -> dict[str, Any]:
    """ndarray -> wire map with little-endian C-order bytes."""
    arr = np.asarray(array)
    little = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
    arr = np.ascontiguousarray(arr, dtype=little)
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}


def from_wire(value: dict[str, Any], expected_dtype: str | None = None) -> np.ndarray:
    """Wire map -> ndarray (a copy, writeable). Raises ValueError with the reason."""
    if set(value) != {"dtype", "shape", "data"}:
        raise ValueError(f"array map must have exactly dtype, shape, data; got {sorted(value)}")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if not isinstance(dtype, str) or dtype not in WIRE_DTYPES:
        raise ValueError(f"array dtype {dtype!r} is not one of {sorted(WIRE_DTYPES)}")
    if expected_dtype is not None and dtype != expected_dtype:
        raise ValueError(f"array dtype {dtype} where {expected_dtype} is required")
    if (
        not isinstance(shape, list | tuple)
        or len(shape) > 8
        or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
    ):
        raise ValueError(f"array shape must be a list of at most 8 non-negative ints, got {shape!r}")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ValueError(f"array data must be bytes, got {type(data).__name__}")
    n_elements = 1
    for d in shape:
        n_elements *= d
        if n_elements > MAX_ARRAY_ELEMENTS:
            raise ValueError(f"array shape {list(shape)} exceeds the bound of {MAX_ARRAY_ELEMENTS} elements")
    itemsize = np.dtype(dtype).itemsize
    if n_elements * itemsize != len(data):
        raise ValueError(
            f"array of shape {list(shape)} {dtype} needs {n_elements * itemsize} bytes, data has {len(data)}"
        )
    return np.frombuffer(bytes(data), dtype=dtype).reshape(shape).copy()


def _castable(src: np.ndarray, target: np.dtype) -> bool:
    """same_kind casts, plus integers into any integer type whose range holds their values
    (so a list of Python ints can fill a uint32 field)."""
    if np.can_cast(src.dtype, target, casting="same_kind"):
        return True
    if src.dtype.kind in "iub" and target.kind in "iu":
        if src.size == 0:
            return True
        info = np.iinfo(target)
        return bool(src.min() >= info.min and src.max() <= info.max)
    return False


@dataclass(frozen=True)
class Array:
    """pydantic annotation for an ndarray field of one dtype and a shape pattern. `max_len`:
    the most a free (None) dimension may be (`schema.limits`); an array with a free dimension
    must state it."""

    dtype: str
    shape: tuple[int | None, ...]
    max_len: int | None = None

    def wire_bound(self, where: str) -> tuple[int, int]:
        """(msgpack bytes, values) of this field's wire map at its largest (`schema.limits`)."""
        from schema.limits import array_wire_bound

        return array_wire_bound(self.dtype, self.shape, self.max_len, where)

    def _check_shape(self, arr: np.ndarray) -> None:
        if arr.ndim != len(self.shape) or any(
            w is not None and w != d for w, d in zip(self.shape, arr.shape, strict=True)
        ):
            pattern = "x".join("N" if w is None else str(w) for w in self.shape)
            raise PydanticCustomError(
                "array_shape",
                "array of shape {got} where {want} is required",
                {"got": "x".join(map(str, arr.shape)) or "scalar", "want": pattern},
            )
        if self.max_len is not None and any(
            w is None and d > self.max_len for w, d in zip(self.shape, arr.shape, strict=True)
        ):
            raise PydanticCustomError(
                "array_too_long",
                "array of shape {got}: a free dimension may hold at most {max_len}",
                {"got": "x".join(map(str, arr.shape)), "max_len": self.max_len},
            )

    def validate(self, value: Any) -> np.ndarray:
        if isinstance(value, dict):
            try:
                arr = from_wire(value, self.dtype)
            except ValueError as exc:
                raise PydanticCustomError("array_wire", "{reason}", {"reason": str(exc)}) from None
        else:
            try:
                src = np.asarray(value)
            except (TypeError, ValueError) as exc:
                raise PydanticCustomError("array_type", "not an array: {reason}", {"reason": str(exc)}) from None
            if src.dtype == object or not _castable(src, np.dtype(self.dtype)):
                raise PydanticCustomError(
                    "array_dtype",
                    "array of dtype {got} cannot become {want}",
                    {"got": str(src.dtype), "want": self.dtype},
                )
            arr = np.ascontiguousarray(src, dtype=self.dtype)
        self._check_shape(arr)
        return arr

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        return core_schema.no_info_plain_validator_function(
            self.validate,
            serialization=core_schema.plain_serializer_function_ser_schema(lambda a: a.tolist(), when_used="json"),
        )

    def __get_pydantic_json_schema__(
        self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler
    ) -> dict[str, Any]:
        def nested(dims: tuple[int | None, ...]) -> dict[str, Any]:
            if not dims:
                kind = "number" if self.dtype[1] == "f" else ("boolean" if self.dtype[1] == "b" else "integer")
                return {"type": kind}
            out: dict[str, Any] = {"type": "array", "items": nested(dims[1:])}
            if dims[0] is not None:
                out["minItems"] = out["maxItems"] = dims[0]
            elif self.max_len is not None:
                out["maxItems"] = self.max_len
            return out

        shape_items = [{"type": "integer", "minimum": 0} if w is None else {"const": w} for w in self.shape]
        wire = {
            "type": "object",
            "title": "ndarray (wire)",
            "description": "raw little-endian C-order bytes; data is base64 in a JSON rendering, bin in msgpack",
            "properties": {
                "dtype": {"const": self.dtype},
                "shape": {
                    "type": "array",
                    "prefixItems": shape_items,
                    "minItems": len(self.shape),
                    "maxItems": len(self.shape),
                },
                "data": {"type": "string", "contentEncoding": "base64"},
            },
            "required": ["dtype", "shape", "data"],
            "additionalProperties": False,
        }
        return {"anyOf": [wire, {"title": "ndarray (nested lists)", **nested(self.shape)}], "x-dtype": self.dtype}
