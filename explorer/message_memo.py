"""The scene graph's wire messages kept from one version to the next (pure, no I/O).

Each version sends the whole scene graph, so `pipeline.to_schema` turns every polygon of every
deposit into a validated `InspectionPolygon` and every deposit's box into a `DepositBox`. Most
deposits did not change since the last version (Model took them from its cache), and building
and validating their messages again is the part of a publish that follows all deposits rather
than what changed. `MessageMemo` keeps each message under a key made of exactly the values it
is built from (arrays by dtype, shape and bytes; floats by their float64 bytes, so -0.0 and 0.0
never stand for each other and a NaN only for its own bit pattern), so a hit returns a message
equal to the one a fresh construction would give and the encoded graph is byte for byte the
same. `prune` keeps only what the latest call used: the memo follows the map's deposits, not the
mission's history.

The messages a hit returns are shared between versions: callers must not modify them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np


def array_key(value: Any) -> tuple[str, tuple[int, ...], bytes]:
    """An array-like's exact identity: (dtype, shape, bytes)."""
    a = np.ascontiguousarray(value)
    return a.dtype.str, a.shape, a.tobytes()


def floats_key(*values: float) -> bytes:
    """Floats by their float64 bytes (-0.0 is not 0.0, a NaN matches only its own bit pattern)."""
    return np.array(values, np.float64).tobytes()


class MessageMemo:
    """Messages by table ("polygon", "box") and content key; hits / misses count the lookups."""

    def __init__(self) -> None:
        self._tables: dict[str, dict] = {"polygon": {}, "box": {}}
        self._used: dict[str, set] = {name: set() for name in self._tables}
        self.hits = 0
        self.misses = 0

    def get(self, table: str, key: tuple, build: Callable[[], Any]) -> Any:
        """build() memoised in `table` under `key` (the exact inputs of build)."""
        values = self._tables[table]
        self._used[table].add(key)
        if key in values:
            self.hits += 1
            return values[key]
        self.misses += 1
        values[key] = message = build()
        return message

    def prune(self) -> None:
        """Forget every entry the calls since the last prune did not use."""
        for name, values in self._tables.items():
            used = self._used[name]
            self._tables[name] = {k: v for k, v in values.items() if k in used}
            used.clear()

    def __len__(self) -> int:
        return sum(len(v) for v in self._tables.values())
