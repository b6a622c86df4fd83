"""Atomic writes and checkpoints: a failed write loses nothing and leaves no temp file."""

import pytest
import torch

from shoal.checkpoint import (
    SCHEMA_VERSION,
    CheckpointError,
    atomic_write,
    load_checkpoint,
    save_checkpoint,
)


def test_atomic_write_creates_and_replaces(tmp_path):
    path = tmp_path / "new" / "folder" / "file.bin"  # folders are created
    atomic_write(path, lambda tmp: tmp.write_bytes(b"one"))
    assert path.read_bytes() == b"one"
    atomic_write(path, lambda tmp: tmp.write_bytes(b"two"))
    assert path.read_bytes() == b"two"
    assert path.stat().st_mode & 0o777 == 0o644
    assert [p.name for p in path.parent.iterdir()] == ["file.bin"]


def test_failed_write_keeps_the_old_file_and_removes_the_temp_file(tmp_path):
    path = tmp_path / "file.bin"
    path.write_bytes(b"keep me")

    def half_then_fail(tmp):
        tmp.write_bytes(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, half_then_fail)
    assert path.read_bytes() == b"keep me"
    assert [p.name for p in tmp_path.iterdir()] == ["file.bin"]


def test_checkpoint_round_trip_and_bad_files(tmp_path):
    path = tmp_path / "ck.pt"
    save_checkpoint(path, {"w": torch.arange(3.0)})
    blob = load_checkpoint(path)
    assert blob["schema"] == SCHEMA_VERSION and torch.equal(blob["w"], torch.arange(3.0))
    path.write_bytes(path.read_bytes()[:20])  # truncated
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
