"""Checkpoints: atomic writes, weights-only loads, a schema version, clear errors."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

PACKAGE_DIR = Path(__file__).resolve().parent  # the installed shoal package

SCHEMA_VERSION = 2  # 2: learners own their data (replay inside "algo"), actor records, env state


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, truncated or of another schema."""


def inside_package(path: str | Path) -> bool:
    """True for a path inside the installed shoal package: its shipped data files (weights,
    tables, configs) are read-only to the tools, which write elsewhere."""
    try:
        Path(path).resolve().relative_to(PACKAGE_DIR)
    except ValueError:
        return False
    return True


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> None:
    """Create or replace ``path`` atomically: ``write(tmp)`` fills a temp file, then os.replace.

    The temp file lives in the same folder (created if missing), so the replace is atomic:
    readers see the old file or the new one, never a partial write. The temp file's data is
    flushed to the disk (fsync) before the replace and the folder's entry after it, so a power
    cut leaves the old file or the whole new one too. If ``write`` raises, the temp file is
    removed and ``path`` is left as it was. The new file is mode 0644.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        with open(tmp, "rb") as f:  # the data on the disk before the name points at it
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _sync_folder(path.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


def _sync_folder(folder: Path) -> None:
    """fsync a folder's entries (the rename just made); a no-op where folders cannot be
    opened (Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on a folder: the rename is still atomic
    finally:
        os.close(fd)


def write_json(path: str | Path, data: Any, indent: int = 2) -> None:
    """Write ``data`` as JSON (and a final newline) atomically, see :func:`atomic_write`."""
    text = json.dumps(data, indent=indent) + "\n"
    atomic_write(path, lambda tmp: tmp.write_text(text))


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` (plus the schema version) atomically, see :func:`atomic_write`."""
    atomic_write(path, lambda tmp: torch.save({"schema": SCHEMA_VERSION, **payload}, tmp))


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True``; raise CheckpointError on any problem."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(
            f"{path}: corrupt or truncated checkpoint ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else ''})"
        ) from exc
    if not isinstance(blob, dict) or "schema" not in blob:
        raise CheckpointError(f"{path}: not a shoal checkpoint")
    if blob["schema"] != SCHEMA_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint schema {blob['schema']}, this shoal reads schema {SCHEMA_VERSION}"
        )
    return blob
