"""A CSV logger that keeps its curve across a resume.

Lightning's CSVLogger deletes ``metrics.csv`` when it starts; a run resumed with
``--ckpt_path last`` would lose everything before the checkpoint. This one keeps the rows
up to the checkpoint's epoch (dropping the partial epoch that was interrupted, which the
resumed run replays) and appends after them.
"""

from __future__ import annotations

import csv
import os

from lightning.fabric.loggers.csv_logs import _ExperimentWriter
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter


class _KeepingWriter(ExperimentWriter):
    def __init__(self, log_dir: str, keep_through_epoch: int | None) -> None:
        self._keep_through_epoch = keep_through_epoch
        super().__init__(log_dir)

    def _check_log_dir_exists(self) -> None:
        if self._keep_through_epoch is None or not os.path.isfile(self.metrics_file_path):
            return _ExperimentWriter._check_log_dir_exists(self)
        with open(self.metrics_file_path, newline="") as f:
            reader = csv.DictReader(f)
            fields = list(reader.fieldnames or [])
            rows = [r for r in reader if _epoch(r) <= self._keep_through_epoch]
        tmp = self.metrics_file_path + ".tmp"
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp, self.metrics_file_path)
        self.metrics_keys = sorted(fields)


def _epoch(row: dict[str, str]) -> float:
    try:
        return float(row.get("epoch") or -1)
    except ValueError:
        return -1


class ResumableCSVLogger(CSVLogger):
    """CSVLogger that, given the resumed checkpoint's epoch, continues the same metrics.csv."""

    def __init__(self, *args, keep_through_epoch: int | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._keep_through_epoch = keep_through_epoch

    @property
    def experiment(self) -> _ExperimentWriter:
        if self._experiment is None:
            os.makedirs(self.root_dir, exist_ok=True)
            self._experiment = _KeepingWriter(self.log_dir, self._keep_through_epoch)
        return self._experiment
