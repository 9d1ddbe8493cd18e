"""PCD files (the Point Cloud Library's format, v0.7): a binary writer for any set of per-point
fields, and a reader for the `ascii` and `binary` encodings (what PCL, Open3D and this writer
produce uncompressed). Fields are named columns; x y z are float32 metres."""

from __future__ import annotations

from pathlib import Path

import numpy as np

_TYPE = {"f": "F", "i": "I", "u": "U"}


class PcdError(ValueError):
    """A file that is not a PCD this reader can decode."""


def write_pcd(path: Path, fields: dict[str, np.ndarray]) -> int:
    """Write columns (each (N,), any int/float dtype) as a binary PCD. Returns bytes written."""
    if not fields:
        raise PcdError("no fields to write")
    n = {len(v) for v in fields.values()}
    if len(n) != 1:
        raise PcdError(f"fields have different lengths: { {k: len(v) for k, v in fields.items()} }")
    count = n.pop()
    arrays = [np.ascontiguousarray(v).astype(np.asarray(v).dtype.newbyteorder("<")) for v in fields.values()]
    dtype = np.dtype([(name, a.dtype) for name, a in zip(fields, arrays, strict=True)])
    table = np.empty(count, dtype)
    for name, a in zip(fields, arrays, strict=True):
        if a.dtype.kind not in _TYPE:
            raise PcdError(f"field {name}: dtype {a.dtype} has no PCD type")
        table[name] = a
    header = (
        "\n".join(
            [
                "# .PCD v0.7 - Point Cloud Data file format",
                "VERSION 0.7",
                "FIELDS " + " ".join(fields),
                "SIZE " + " ".join(str(a.dtype.itemsize) for a in arrays),
                "TYPE " + " ".join(_TYPE[a.dtype.kind] for a in arrays),
                "COUNT " + " ".join("1" for _ in arrays),
                f"WIDTH {count}",
                "HEIGHT 1",
                "VIEWPOINT 0 0 0 1 0 0 0",
                f"POINTS {count}",
                "DATA binary",
            ]
        )
        + "\n"
    )
    blob = header.encode() + table.tobytes()
    Path(path).write_bytes(blob)
    return len(blob)


def read_pcd(path: Path) -> dict[str, np.ndarray]:
    """Read an ascii or binary PCD into columns (fields with COUNT > 1 become (N, COUNT))."""
    raw = Path(path).read_bytes()
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = raw.find(b"\n", offset)
        if end < 0:
            raise PcdError(f"{path}: header has no DATA line")
        line = raw[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        n_points = int(header["POINTS"][0])
        encoding = header["DATA"][0]
    except (KeyError, IndexError, ValueError) as exc:
        raise PcdError(f"{path}: incomplete header ({exc})") from None
    kinds = {"F": "f", "I": "i", "U": "u"}
    dtype = np.dtype(
        [(n, f"<{kinds[t]}{s}", (c,) if c > 1 else ()) for n, s, t, c in zip(names, sizes, types, counts, strict=True)]
    )
    if encoding == "binary":
        need = n_points * dtype.itemsize
        if len(raw) - offset < need:
            raise PcdError(f"{path}: {n_points} points need {need} bytes of data, file has {len(raw) - offset}")
        table = np.frombuffer(raw, dtype, count=n_points, offset=offset)
    elif encoding == "ascii":
        values = np.loadtxt(raw[offset:].decode().splitlines(), ndmin=2)
        if values.shape[0] != n_points:
            raise PcdError(f"{path}: header says {n_points} points, data has {values.shape[0]}")
        table = np.empty(n_points, dtype)
        col = 0
        for name, c in zip(names, counts, strict=True):
            table[name] = values[:, col] if c == 1 else values[:, col : col + c]
            col += c
    else:
        raise PcdError(f"{path}: DATA {encoding} is not supported here (use ascii or binary)")
    return {name: np.array(table[name]) for name in names}
