"""explorer/files.py: a write replaces the file whole or not at all."""

from __future__ import annotations

import pytest

from explorer import files


def test_write_atomic_replaces_and_creates_the_folder(tmp_path):
    path = tmp_path / "a" / "b" / "plan.json"
    files.write_atomic(path, b"one")
    files.write_atomic(path, b"two")
    assert path.read_bytes() == b"two"
    assert [p.name for p in path.parent.iterdir()] == ["plan.json"]  # no temporary left


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "versions.json"
    files.write_atomic(path, b"old")

    def killed(fd):
        raise OSError("disk gone")

    monkeypatch.setattr(files.os, "fsync", killed)
    with pytest.raises(OSError, match="disk gone"):
        files.write_synced(path, b"new")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["versions.json"]
