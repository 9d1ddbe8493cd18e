"""Checkpoint files of the deposit map: the I/O edge of Track.

Writes are atomic (temporary file in the same folder, fsync, rename, fsync of the folder), so a
mapper killed mid-write leaves either the previous checkpoint or the new one, never a torn file.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from explorer.config import TrackConfig
from explorer.track.mapper import DepositMap


def write_atomic(path: Path, data: bytes) -> None:
    """Replace `path` with `data` atomically (POSIX rename semantics)."""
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
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def save_checkpoint(deposit_map: DepositMap, path: Path) -> int:
    """Write the whole map to `path` (npz); returns the bytes written."""
    data = deposit_map.to_bytes()
    write_atomic(path, data)
    return len(data)


def load_checkpoint(path: Path, config: TrackConfig | None = None) -> DepositMap:
    """Read a map written by `save_checkpoint`; config None = the checkpoint's own."""
    return DepositMap.from_bytes(Path(path).read_bytes(), config)
