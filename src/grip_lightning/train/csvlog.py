"""A CSV logger that keeps its curve across a resume.

Lightning's CSVLogger deletes ``metrics.csv`` when it starts; a run resumed with
``--ckpt_path last`` would lose everything before the checkpoint. This one keeps the rows
up to the checkpoint's epoch (dropping the partial epoch that was interrupted, which the
resumed run replays) and appends after them.
"""

from __future__ import annotations

import csv
import os
import warnings

from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter


def _kept_rows(path: str, through_epoch: int) -> tuple[list[str], list[dict[str, str]]]:
    """The header and the rows of ``path`` up to ``through_epoch`` (the checkpoint's)."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames or []), [r for r in reader if _epoch(r) <= through_epoch]


def _epoch(row: dict[str, str]) -> float:
    try:
        return float(row.get("epoch") or -1)
    except ValueError:
        return -1


class ResumableCSVLogger(CSVLogger):
    """CSVLogger that, given the resumed checkpoint's epoch, continues the same metrics.csv.

    Lightning's writer removes the file when it is made; the rows to keep are read before
    and written back after (with the writer's public ``metrics_keys``), so its own append
    and header handling carry on from them.
    """

    def __init__(self, *args, keep_through_epoch: int | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._keep_through_epoch = keep_through_epoch

    @property
    def experiment(self) -> ExperimentWriter:
        if self._experiment is None:
            os.makedirs(self.root_dir, exist_ok=True)
            path = os.path.join(self.log_dir, ExperimentWriter.NAME_METRICS_FILE)
            kept = (_kept_rows(path, self._keep_through_epoch)
                    if self._keep_through_epoch is not None and os.path.isfile(path) else None)
            with warnings.catch_warnings():
                # Lightning warns, on any non-empty folder, that "previous log files in
                # this directory will be deleted": grip's run folder holds config.yaml
                # before the logger starts, and the writer removes metrics.csv only (its
                # rows kept above on a resume), so the warning would tell every fresh run
                # that files are being deleted when none of the user's are
                warnings.filterwarnings("ignore", message=".*exists and is not empty")
                writer = ExperimentWriter(self.log_dir)
            if kept is not None:
                fields, rows = kept
                tmp = path + ".tmp"
                with open(tmp, "w", newline="") as f:
                    out = csv.DictWriter(f, fieldnames=fields)
                    out.writeheader()
                    out.writerows(rows)
                os.replace(tmp, path)
                writer.metrics_keys = sorted(fields)
            self._experiment = writer
        return self._experiment
