"""Run logs: metrics.csv always, TensorBoard events beside it (run_dir/tensorboard)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from torch.utils.tensorboard import SummaryWriter


class RunLogger:
    """Appends rows to metrics.csv and scalars to TensorBoard (run_dir/tensorboard)."""

    def __init__(self, run_dir: str | Path, fields: list[str]) -> None:
        self.path = Path(run_dir) / "metrics.csv"
        new = not self.path.exists() or self.path.stat().st_size == 0
        if not new:  # a resumed run keeps its file's columns (a run of an older release too)
            with self.path.open(newline="") as fh:
                header = next(csv.reader(fh), None)
            fields = header or fields
        self.fields = fields
        self._fh = self.path.open("a", newline="")
        self._csv = csv.DictWriter(self._fh, fieldnames=fields, extrasaction="ignore")
        if new:
            self._csv.writeheader()
        self.tb: SummaryWriter | None = SummaryWriter(str(Path(run_dir) / "tensorboard"))

    def log(self, row: dict[str, Any], step: int) -> None:
        """Append ``row`` to metrics.csv and its numbers (not ``episodes``) at ``step`` to TB."""
        self._csv.writerow(row)
        self._fh.flush()
        if self.tb is not None:
            for k, v in row.items():
                if isinstance(v, int | float) and k != "episodes":
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        """Close metrics.csv and the TensorBoard writer."""
        self._fh.close()
        if self.tb is not None:
            self.tb.close()


def check_metrics(run_dir: str | Path) -> None:
    """ValueError naming metrics.csv unless it reads as this project's metrics: UTF-8 CSV
    whose header has ``episodes`` and whose rows are numbers (a last row cut short by a kill
    is allowed: a resume drops it). Nothing is changed. Called before a resume appends."""
    path = Path(run_dir) / "metrics.csv"
    if not path.exists():
        return
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{path}: not a metrics file ({exc}); move it away to resume") from None
    if not rows or "episodes" not in rows[0]:
        raise ValueError(
            f"{path}: no metrics header (no 'episodes' column); move it away to resume"
        )
    width = len(rows[0])
    for k, row in enumerate(rows[1:], start=2):
        if len(row) != width or not all(v == "" or _is_number(v) for v in row):
            if k < len(rows):  # the last row may be cut short by a kill
                raise ValueError(
                    f"{path}: line {k} is not a row of numbers; move the file away to resume"
                )


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_metrics(run_dir: str | Path) -> list[dict[str, float]]:
    """metrics.csv rows as floats (empty cells dropped)."""
    path = Path(run_dir) / "metrics.csv"
    if not path.exists():
        return []
    with path.open() as fh:
        rows = []
        for row in csv.DictReader(fh):
            rows.append({k: float(v) for k, v in row.items() if v not in ("", None)})
        return rows
