"""`log.csv` files: one row per rollout, epoch or generation, appended as work completes."""

from __future__ import annotations

import csv
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from worldmodels.core import tensorboard
from worldmodels.core.artefacts import atomic_write


class CSVLog:
    """Append rows with fixed columns to a CSV file, writing the header when the file is new.

    Each row is flushed at once, so the log survives a crash up to the last completed row.
    `resume_after=(COLUMN, VALUE)`: a run resuming from a snapshot taken at VALUE drops the rows
    logged after it (COLUMN > VALUE), which the resumed run logs again. With `tensorboard` installed
    each row also goes to the folder's event files, at the step of the first column
    (`worldmodels.core.tensorboard`).
    """

    def __init__(self, path: str | os.PathLike, columns: Sequence[str],
                 resume_after: tuple[str, float] | None = None):
        self.path = Path(path)
        self.columns = list(columns)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and self.path.stat().st_size > 0:
            with open(self.path, newline="") as file:
                header = next(csv.reader(file), [])
            if header != self.columns:
                # A log from another version of the stage: keep it beside the new one.
                self.path.rename(self.path.with_suffix(".old.csv"))
            elif resume_after is not None:
                self._drop_after(*resume_after)
        new = not self.path.exists()
        if resume_after is not None:  # the events after the snapshot go too
            tensorboard.writer(self.path.parent, purge_step=int(resume_after[1]) + 1)
        self._file = open(self.path, "a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=self.columns)
        if new:
            self._writer.writeheader()
            self._file.flush()

    def _drop_after(self, column: str, value: float) -> None:
        rows = read_log(self.path)
        kept = [row for row in rows if _number(row.get(column)) <= value]
        if len(kept) < len(rows):
            with atomic_write(self.path) as temporary, open(temporary, "w", newline="") as file:
                writer = csv.DictWriter(file, fieldnames=self.columns)
                writer.writeheader()
                writer.writerows(kept)

    def write(self, row: Mapping) -> None:
        self._writer.writerow({key: row[key] for key in self.columns})
        self._file.flush()
        tensorboard.log_row(self.path.parent, {key: row[key] for key in self.columns}, self.columns[0])

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> CSVLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _number(text: str | None) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return float("inf")  # a torn last row: dropped


def read_log(path: str | os.PathLike) -> list[dict[str, str]]:
    """The rows of a log as dicts of strings."""
    with open(path, newline="") as file:
        return list(csv.DictReader(file))
