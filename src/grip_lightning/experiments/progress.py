"""Signs of life from a training running elsewhere: its latest validation epoch, read from
the ``metrics.csv`` its CSV logger writes (the ablation's rows run as subprocesses whose
output goes to a log file)."""

from __future__ import annotations

import csv
from pathlib import Path

BEST_BY = "val/wsade"


def latest_epoch(run_dir: Path, metric: str = BEST_BY) -> tuple[int, float] | None:
    """(epoch, metric) of the newest validation row of a run, None before the first one.

    Tolerates a file being written at the same moment (a partial last line is skipped).
    """
    path = Path(run_dir) / "metrics.csv"
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, csv.Error, UnicodeDecodeError):
        return None
    for row in reversed(rows):
        epoch, value = row.get("epoch"), row.get(metric)
        try:
            return int(float(epoch)), float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            continue
    return None
