"""Chunk store: content addressing, verification on read, atomicity under SIGKILL, concurrency."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from explorer.handover import chunk_store as cs


@pytest.fixture()
def store(tmp_path) -> cs.ChunkStore:
    return cs.ChunkStore(tmp_path / "store")


def test_put_get_round_trip_and_idempotence(store):
    h = store.put(b"tile bytes")
    assert h == cs.chunk_id(b"tile bytes") and len(h) == 64
    assert store.get(h) == b"tile bytes"
    mtime = store.path(h).stat().st_mtime_ns
    assert store.put(b"tile bytes") == h
    assert store.path(h).stat().st_mtime_ns == mtime, "an intact chunk must not be rewritten"
    assert store.has(h) and h in store and len(store) == 1
    assert store.put(bytearray(b"")) == cs.chunk_id(b"")
    assert store.stats() == cs.StoreStats(chunks=2, bytes=10)


@settings(max_examples=30, deadline=None)
@given(chunks=st.lists(st.binary(max_size=2000), max_size=12))
def test_list_and_accounting_match_contents(tmp_path_factory, chunks):
    store = cs.ChunkStore(tmp_path_factory.mktemp("s"))
    ids = {store.put(c): c for c in chunks}
    assert store.list() == sorted(ids)
    assert store.stats() == cs.StoreStats(len(ids), sum(len(c) for c in ids.values()))
    for h, c in ids.items():
        assert store.get(h) == c
    assert store.missing([*ids, "0" * 64]) == ["0" * 64]


def test_persists_across_reopen(tmp_path):
    h = cs.ChunkStore(tmp_path).put(b"x" * 1000)
    assert cs.ChunkStore(tmp_path).get(h) == b"x" * 1000


def test_corrupt_file_is_detected_removed_and_refetchable(store):
    h = store.put(b"a" * 4096)
    path = store.path(h)
    raw = bytearray(path.read_bytes())
    raw[100] ^= 0x01  # one flipped bit on disk, same size
    path.write_bytes(bytes(raw))
    with pytest.raises(cs.ChunkCorruptError, match="does not match"):
        store.get(h)
    assert not store.has(h), "a corrupt chunk must be removed so it is fetched again"
    with pytest.raises(cs.ChunkNotFoundError):
        store.get(h)
    assert store.put(b"a" * 4096) == h and store.get(h) == b"a" * 4096


def test_truncated_file_is_corrupt_and_put_repairs_a_damaged_copy(store):
    h = store.put(b"0123456789" * 100)
    store.path(h).write_bytes(b"0123")
    assert store.verify(h) is False and not store.has(h)
    h = store.put(b"0123456789" * 100)
    store.path(h).write_bytes(b"x" * 1000)  # same size, wrong bytes: put must not trust it
    assert store.put(b"0123456789" * 100) == h
    assert store.get(h) == b"0123456789" * 100


def test_missing_and_invalid_ids(store):
    with pytest.raises(cs.ChunkNotFoundError) as err:
        store.get("ab" * 32)
    assert isinstance(err.value, KeyError) and isinstance(err.value, ValueError)
    for bad in [
        "../" + "a" * 61,
        "A" * 64,
        "a" * 63,
        "a" * 65,
        "",
        None,
        7,
        "g" * 64,
        "a" * 63 + "\n",
    ]:
        with pytest.raises(cs.InvalidChunkId):
            store.get(bad)  # type: ignore[arg-type]
        assert bad not in store


def test_size_limit(tmp_path):
    store = cs.ChunkStore(tmp_path, max_chunk_bytes=100)
    with pytest.raises(cs.ChunkTooLargeError):
        store.put(b"x" * 101)
    with pytest.raises(cs.ChunkStoreError, match="bytes"):
        store.put("text")  # type: ignore[arg-type]
    # A file that grew past the limit on disk is treated as corrupt, never read whole.
    h = store.put(b"y" * 100)
    store.path(h).write_bytes(b"y" * 5000)
    with pytest.raises(cs.ChunkCorruptError, match="limit"):
        store.get(h)


def test_remove_and_stray_files_are_not_listed(store):
    h = store.put(b"keep")
    (store.root / "objects" / h[:2] / "notes.txt").write_text("not a chunk")
    (store.root / "objects" / "zz").mkdir()
    (store.root / "objects" / "ff").mkdir(exist_ok=True)
    (store.root / "objects" / "ff" / h).write_bytes(b"keep")  # wrong shard
    assert store.list() == [h]
    assert store.remove(h) and not store.remove(h)
    assert store.list() == []


def _die_mid_write(root: str) -> None:
    store = cs.ChunkStore(root)
    data = os.urandom(1 << 20)
    tmp = store._tmp / f"{cs.chunk_id(data)}.{os.getpid()}.deadbeef0000"
    with open(tmp, "wb") as f:
        f.write(data[: len(data) // 2])
        f.flush()
        os.kill(os.getpid(), signal.SIGKILL)


def _put_forever(root: str, seed: int) -> None:
    store = cs.ChunkStore(root)
    i = 0
    while True:
        store.put(bytes([seed % 256]) * (1 << 22) + i.to_bytes(4, "little"))
        i += 1


def test_sigkill_mid_write_leaves_no_partial_chunk(tmp_path):
    ctx = mp.get_context("spawn")
    p = ctx.Process(target=_die_mid_write, args=(str(tmp_path),))
    p.start()
    p.join(60)
    assert p.exitcode == -signal.SIGKILL
    assert len(list((tmp_path / "tmp").iterdir())) == 1
    store = cs.ChunkStore(tmp_path)
    assert store.removed_tmp == 1 and list((tmp_path / "tmp").iterdir()) == []
    assert store.list() == []


def test_sigkill_during_real_puts_keeps_every_listed_chunk_intact(tmp_path):
    ctx = mp.get_context("spawn")
    p = ctx.Process(target=_put_forever, args=(str(tmp_path), 7))
    p.start()
    deadline = time.time() + 60
    while time.time() < deadline and len(cs.ChunkStore(tmp_path, tmp_max_age_s=1e9)) < 3:
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.join(30)
    store = cs.ChunkStore(tmp_path)
    ids = store.list()
    assert len(ids) >= 3
    assert all(store.verify(h) for h in ids)
    assert list((tmp_path / "tmp").iterdir()) == []


def _put_same(args: tuple[str, int]) -> list[str]:
    root, worker = args
    store = cs.ChunkStore(root)
    shared = b"same tile " * 50_000
    return [store.put(shared if i % 2 == 0 else shared + bytes([worker, i])) for i in range(30)]


def test_concurrent_writers_of_the_same_chunk(tmp_path):
    ctx = mp.get_context("spawn")
    with ctx.Pool(4) as pool:
        results = pool.map(_put_same, [(str(tmp_path), w) for w in range(4)])
    store = cs.ChunkStore(tmp_path)
    shared_id = cs.chunk_id(b"same tile " * 50_000)
    assert all(r[0] == shared_id for r in results)
    expected = {h for r in results for h in r}
    assert set(store.list()) == expected and len(expected) == 1 + 4 * 15
    assert all(store.verify(h) for h in expected)
    assert list((tmp_path / "tmp").iterdir()) == []
