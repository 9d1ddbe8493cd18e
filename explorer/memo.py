"""A memo in named tables, kept from one call of a per-version computation to the next (pure,
no I/O): `get(table, key, build)` returns what `build()` gave the last time under the same key,
so a caller keys each entry by exactly what it is built from; `prune` keeps only what the calls
since the last prune used, so the memo follows the map's current contents, not the mission's
history. Used by Model's fragment grouping (explorer/model/fragments.py) and the map node's wire
messages (explorer/message_memo.py)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any


class TableMemo:
    """Entries by table and key; hits / misses count the lookups. A key of None is not kept
    (the value is built every time): for an entry with no exact identity."""

    def __init__(self, tables: Iterable[str]) -> None:
        self._tables: dict[str, dict] = {name: {} for name in tables}
        self._used: dict[str, set] = {name: set() for name in self._tables}
        self.hits = 0
        self.misses = 0

    def get(self, table: str, key: Any, build: Callable[[], Any]) -> Any:
        """build() memoised in `table` under `key` (the exact inputs of build)."""
        if key is None:
            return build()
        values = self._tables[table]
        self._used[table].add(key)
        if key in values:
            self.hits += 1
            return values[key]
        self.misses += 1
        values[key] = value = build()
        return value

    def prune(self) -> None:
        """Forget every entry the calls since the last prune did not use."""
        for name, values in self._tables.items():
            used = self._used[name]
            self._tables[name] = {k: v for k, v in values.items() if k in used}
            used.clear()

    def __len__(self) -> int:
        return sum(len(v) for v in self._tables.values())
