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
