"""Training scalars: CSV files (always) and TensorBoard (when installed)."""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path
from typing import Any


class ScalarLog:
    """CSV files (always) and TensorBoard scalars (when tensorboard is installed)."""

    def __init__(self, folder: Path, log: Callable[[str], None]) -> None:
        self.folder = folder
        self.writer: Any = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(folder / "tb"))
            log(f"logging: CSV in {folder} and TensorBoard in {folder / 'tb'}")
        except ImportError:
            log(f"logging: CSV in {folder} (tensorboard is not installed: no TensorBoard "
                "scalars; pip install tensorboard to get them)")

    def write(self, name: str, step: int, values: dict[str, float]) -> None:
        path = self.folder / f"{name}.csv"
        row = {"step": step, **values}
        new = not path.is_file()
        with open(path, "a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)
        if self.writer is not None:
            for key, value in values.items():
                self.writer.add_scalar(f"{name}/{key}", value, step)
            self.writer.flush()

    def truncate(self, name: str, step: int) -> None:
        """Drop rows after ``step`` (written by a run killed after its last checkpoint)."""
        path = self.folder / f"{name}.csv"
        if not path.is_file():
            return
        with open(path, newline="") as handle:
            rows = list(csv.DictReader(handle))
        if not rows:
            return
        with open(path, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(r for r in rows if int(r["step"]) <= step)
