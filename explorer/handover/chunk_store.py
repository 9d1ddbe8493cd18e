"""Immutable content-addressed chunk store on disk (the handover's map tiles, both robots).

Layout under ``root``::

    objects/<h[:2]>/<h>     one file per chunk, named by the sha256 hex of its bytes
    tmp/<h>.<pid>.<rand>    a write in progress; renamed into objects/ once complete and fsynced

A chunk is written to ``tmp/``, fsynced, then renamed over its final name (atomic on POSIX) and the
directory fsynced, so a reader or a restart after SIGKILL or power loss sees either the whole chunk
or none of it. Two writers of the same chunk write the same bytes and the last rename wins, which is
harmless. Every read re-hashes the bytes: a file damaged on disk is removed and reported as
:class:`ChunkCorruptError`, so the caller fetches it again. Leftover temporary files of dead
processes are removed when the store is opened and are never listed.
"""

from __future__ import annotations

import hashlib
import os
import re
import secrets
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from explorer.files import fsync_dir

_HEX64 = re.compile(r"[0-9a-f]{64}")
DEFAULT_MAX_CHUNK_BYTES = 256 * 1024 * 1024


class ChunkStoreError(ValueError):
    """Base class of chunk store errors."""


class InvalidChunkId(ChunkStoreError):
    """A chunk id that is not 64 lowercase hex digits (never used to build a path)."""


class ChunkNotFoundError(ChunkStoreError, KeyError):
    """The store does not hold this chunk."""

    def __str__(self) -> str:  # KeyError would print the repr of the message
        return str(self.args[0]) if self.args else ""


class ChunkCorruptError(ChunkStoreError):
    """The stored bytes do not hash to their name; the file was removed so it can be fetched again."""


class ChunkTooLargeError(ChunkStoreError):
    """A chunk above the store's size limit."""


@dataclass(frozen=True)
class StoreStats:
    """Number of chunks and their total size in bytes."""

    chunks: int
    bytes: int


def chunk_id(data: bytes) -> str:
    """sha256 hex digest (64 lowercase hex digits) of ``data``: the chunk's name."""
    return hashlib.sha256(data).hexdigest()


def check_chunk_id(h: str) -> str:
    """Return ``h`` if it is a valid chunk id, else raise :class:`InvalidChunkId`."""
    if not isinstance(h, str) or _HEX64.fullmatch(h) is None:
        raise InvalidChunkId(f"chunk id must be 64 lowercase hex digits, got {h!r:.80}")
    return h


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


class ChunkStore:
    """Content-addressed chunk store rooted at a directory (created if missing).

    Args:
        root: store directory.
        max_chunk_bytes: refuse to store or read chunks larger than this.
        tmp_max_age_s: temporary files older than this are removed on open even if their writer's
            pid is alive (pid reuse after a crash).
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES,
        tmp_max_age_s: float = 3600.0,
    ) -> None:
        self.root = Path(root)
        self.max_chunk_bytes = int(max_chunk_bytes)
        self._objects = self.root / "objects"
        self._tmp = self.root / "tmp"
        self._objects.mkdir(parents=True, exist_ok=True)
        self._tmp.mkdir(parents=True, exist_ok=True)
        self.removed_tmp = self.clean_tmp(tmp_max_age_s)

    # --- paths ---

    def path(self, h: str) -> Path:
        """Final path of chunk ``h`` (validated, so it always stays inside the store)."""
        check_chunk_id(h)
        return self._objects / h[:2] / h

    # --- writing ---

    def put(self, data: bytes) -> str:
        """Store ``data`` and return its id; idempotent (an intact existing copy is kept as is)."""
        if not isinstance(data, bytes | bytearray | memoryview):
            raise ChunkStoreError(f"chunk must be bytes, got {type(data).__name__}")
        data = bytes(data)
        if len(data) > self.max_chunk_bytes:
            raise ChunkTooLargeError(f"chunk of {len(data)} bytes is above the store limit of {self.max_chunk_bytes}")
        h = chunk_id(data)
        final = self.path(h)
        if self._intact(final, h, len(data)):
            return h
        shard = final.parent
        new_shard = not shard.exists()
        shard.mkdir(exist_ok=True)
        tmp = self._tmp / f"{h}.{os.getpid()}.{secrets.token_hex(6)}"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            tmp.unlink(missing_ok=True)
            raise
        os.close(fd)
        os.replace(tmp, final)
        fsync_dir(shard)
        if new_shard:
            fsync_dir(self._objects)
        return h

    def _intact(self, final: Path, h: str, size: int) -> bool:
        # Re-hash an existing copy so a damaged file is replaced rather than kept forever.
        try:
            if final.stat().st_size != size:
                return False
            return chunk_id(final.read_bytes()) == h
        except FileNotFoundError:
            return False

    # --- reading ---

    def has(self, h: str) -> bool:
        """Whether a file for chunk ``h`` exists (not re-hashed: :meth:`get` or :meth:`verify` do)."""
        return self.path(h).is_file()

    def get(self, h: str) -> bytes:
        """The bytes of chunk ``h``, re-hashed on every read.

        Raises:
            InvalidChunkId: ``h`` is not a chunk id.
            ChunkNotFoundError: not stored.
            ChunkCorruptError: the file did not match its hash; it has been removed.
        """
        final = self.path(h)
        try:
            fd = os.open(final, os.O_RDONLY)
        except FileNotFoundError:
            raise ChunkNotFoundError(f"chunk {h} is not in the store {self.root}") from None
        try:
            st = os.fstat(fd)
            if st.st_size > self.max_chunk_bytes:
                data = None
            else:
                with os.fdopen(os.dup(fd), "rb") as f:
                    data = f.read(self.max_chunk_bytes + 1)
        finally:
            os.close(fd)
        if data is not None and chunk_id(data) == h:
            return data
        self._remove_if_same(final, st)
        what = "above the size limit" if data is None else "does not match its hash"
        raise ChunkCorruptError(f"chunk {h} on disk {what}; removed so it can be fetched again")

    def verify(self, h: str) -> bool:
        """True if chunk ``h`` is stored intact; a corrupt copy is removed and False returned."""
        try:
            self.get(h)
        except (ChunkNotFoundError, ChunkCorruptError):
            return False
        return True

    def _remove_if_same(self, final: Path, st: os.stat_result) -> None:
        # Only remove the file we read: a concurrent writer may already have renamed a good copy in.
        try:
            now = final.stat()
        except FileNotFoundError:
            return
        if (now.st_ino, now.st_dev) == (st.st_ino, st.st_dev):
            final.unlink(missing_ok=True)

    # --- listing and accounting ---

    def _iter_files(self) -> Iterator[tuple[str, Path]]:
        for shard in sorted(self._objects.iterdir()):
            if not shard.is_dir() or len(shard.name) != 2:
                continue
            for f in sorted(shard.iterdir()):
                if _HEX64.fullmatch(f.name) and f.name[:2] == shard.name and f.is_file():
                    yield f.name, f

    def list(self) -> list[str]:
        """Ids of all stored chunks, sorted (files are not re-hashed)."""
        return [h for h, _ in self._iter_files()]

    def __contains__(self, h: object) -> bool:
        return isinstance(h, str) and _HEX64.fullmatch(h) is not None and self.has(h)

    def __len__(self) -> int:
        return sum(1 for _ in self._iter_files())

    def stats(self) -> StoreStats:
        """Chunk count and total stored bytes."""
        n = total = 0
        for _, f in self._iter_files():
            try:
                total += f.stat().st_size
                n += 1
            except FileNotFoundError:
                continue
        return StoreStats(chunks=n, bytes=total)

    def missing(self, ids: list[str]) -> list[str]:
        """The ids in ``ids`` (order kept) that the store does not hold."""
        return [h for h in ids if not self.has(h)]

    def remove(self, h: str) -> bool:
        """Delete chunk ``h`` (garbage collection of unreferenced tiles); True if it existed."""
        final = self.path(h)
        try:
            final.unlink()
        except FileNotFoundError:
            return False
        return True

    def clean_tmp(self, max_age_s: float = 3600.0) -> int:
        """Remove temporary files of dead writers (or older than ``max_age_s``); returns the count."""
        removed = 0
        now = time.time()
        for f in self._tmp.iterdir():
            parts = f.name.split(".")
            pid = int(parts[1]) if len(parts) == 3 and parts[1].isdigit() else None
            try:
                age = now - f.stat().st_mtime
            except FileNotFoundError:
                continue
            if pid is None or not _pid_alive(pid) or age > max_age_s:
                f.unlink(missing_ok=True)
                removed += 1
        return removed
