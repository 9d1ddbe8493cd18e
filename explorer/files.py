"""Crash-safe file writes, for every process that keeps state on disk (the map checkpoint, the
handover node's tile table and latest bundle, the Inspector's plan and versions).

Neutral on purpose: standard library only, so the Inspector can write a file atomically
without loading a stage (Track pulled in OpenCV) and a stage never needs the nodes' code.
A reader, or a restart after SIGKILL or power loss, sees either the old file or the new one,
never a torn one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def fsync_dir(path: Path) -> None:
    """Flush a folder's entries (a rename is durable only once its folder is synced)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_synced(path: Path, data: bytes) -> None:
    """Replace `path` with `data`: written and fsynced under a temporary name in the same
    folder, then renamed over it (POSIX rename is atomic). The folder is not synced: for a
    writer of many files that syncs it once after them (`fsync_dir`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_atomic(path: Path, data: bytes) -> None:
    """Replace `path` with `data` atomically and durably: `write_synced`, then the folder synced."""
    write_synced(path, data)
    fsync_dir(Path(path).parent)
