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

from typing import Any

import numpy as np

from explorer.memo import TableMemo


def array_key(value: Any) -> tuple[str, tuple[int, ...], bytes]:
    """An array-like's exact identity: (dtype, shape, bytes)."""
    a = np.ascontiguousarray(value)
    return a.dtype.str, a.shape, a.tobytes()


def floats_key(*values: float) -> bytes:
    """Floats by their float64 bytes (-0.0 is not 0.0, a NaN matches only its own bit pattern)."""
    return np.array(values, np.float64).tobytes()


class MessageMemo(TableMemo):
    """Wire messages by table ("polygon", "box") and content key."""

    def __init__(self) -> None:
        super().__init__(("polygon", "box"))
