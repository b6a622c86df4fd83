"""A run folder's ownership and identity.

One training at a time owns a run folder: :class:`RunLock` takes an OS lock on
run_dir/.lock (``flock``; it dies with the process, so a killed run leaves no stale lock), and
a second training into the folder gets :class:`RunFolderBusy`. A resume checks that the
checkpoint it continues belongs to the folder (:func:`check_same_run`: its config is the
folder's config.yaml, compared key by key so the error names the first difference).
"""

from __future__ import annotations

import fcntl
import io
import os
import time
from pathlib import Path
from typing import Any

import yaml

from shoal.checkpoint import CheckpointError
from shoal.config import ConfigError, ExperimentConfig, load_yaml


class RunFolderBusy(RuntimeError):
    """Another training (another process, or another Runner here) owns the run folder."""


LOCK_NAME = ".lock"


class RunLock:
    """An exclusive ``flock`` on ``run_dir/.lock`` (the file holds the owner's pid).

    The OS drops the lock when the process ends, however it ends, so a killed run leaves no
    stale lock; the file itself stays (removing it would let two trainings lock two files).
    The lock is held through a Python file object, so a RunLock dropped without ``release``
    closes it in the file object's own (C-level) finaliser: no ``__del__`` of ours runs
    Python code at exit, where a late Ctrl-C would print a traceback.
    """

    def __init__(self, run_dir: Path) -> None:
        self.path = run_dir / LOCK_NAME
        self.fh: io.FileIO | None = None

    def acquire(self) -> None:
        """Take the lock (creating the folder and the lock file); RunFolderBusy if taken."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        fh = io.FileIO(fd, "r+", closefd=True)
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = fh.read(32).decode(errors="replace").strip()
            fh.close()
            raise RunFolderBusy(
                f"{self.path.parent}: another training is using this run folder"
                + (f" (pid {owner})" if owner.isdigit() else "")
                + "; wait for it to end, or train into another --out"
            ) from None
        fh.truncate(0)
        fh.write(f"{os.getpid()}\n".encode())
        self.fh = fh

    def release(self) -> None:
        """Give the lock back (closing the file drops it)."""
        fh, self.fh = self.fh, None
        if fh is not None:
            fh.close()

    @property
    def held(self) -> bool:
        """True while this object holds the lock."""
        return self.fh is not None


def first_difference(a: Any, b: Any, key: str = "") -> tuple[str, Any, Any] | None:
    """The first difference between two plain-data trees: (its dotted key, the value in
    ``a``, the value in ``b``; a missing key reads None), or None when they are equal. Keys
    are joined as they are, so a key that holds a dot (``train.seed``) reads as written."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            diff = first_difference(a.get(k), b.get(k), f"{key}.{k}" if key else str(k))
            if diff is not None:
                return diff
        return None
    return None if a == b else (key or "<top level>", a, b)


def check_same_run(run_dir: Path, blob: dict[str, Any], source: str) -> None:
    """CheckpointError unless the checkpoint's config is the run folder's config.yaml (a
    checkpoint copied in from another run must not take the folder over). A training writes
    config.yaml before its first checkpoint, so a folder without one is not a run folder."""
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise CheckpointError(
            f"{source}: {run_dir} has no config.yaml, so it is not a run folder a training "
            "wrote (a checkpoint copied in does not make one); copy the run's config.yaml "
            "with it, or resume the run in its own folder (nothing was written)"
        )
    try:
        folder = load_yaml(path)
    except ConfigError as exc:
        raise CheckpointError(f"{path}: unreadable ({exc}); refusing to resume") from None
    ours = yaml.safe_load(yaml.safe_dump(blob.get("config"), sort_keys=False))
    diff = first_difference(ours, folder)
    if diff is not None:
        key, theirs, here = diff
        raise CheckpointError(
            f"{source}: belongs to another run: its config has {key}={theirs!r}, "
            f"{path} has {key}={here!r}; refusing to resume (nothing was written)"
        )


def new_run_dir(cfg: ExperimentConfig, root: str | Path = "runs") -> Path:
    """runs/<name>-s<seed>-<time>."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(root) / f"{cfg.name}-s{cfg.seed}-{stamp}"


__all__ = [
    "LOCK_NAME",
    "RunFolderBusy",
    "RunLock",
    "check_same_run",
    "first_difference",
    "new_run_dir",
]
