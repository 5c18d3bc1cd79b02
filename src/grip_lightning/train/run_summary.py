"""A run's figures as its ``metrics.csv`` holds them: the best epoch's validation metrics and
the test metrics. One home, so that ``grip compare``, the wandb summary and TensorBoard's
HPARAMS tab show the same numbers for a run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import polars as pl

from grip_lightning.util.errors import GripError

#: the metric a run's best epoch is chosen by (the checkpoint callback's monitor)
BEST_BY = "val/wsade"


class MetricsError(GripError):
    """A metrics.csv that is not a Lightning CSV log of numbers."""


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """Nested dicts to ``"a.b.c" -> value``, so configs can be compared key by key.

    Lists stay whole values (a list of callbacks is one setting); an empty dict is kept as a
    value so that it is not silently lost.
    """
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict) and v:
            out.update(flatten(v, key))
        else:
            out[key] = v
    return out


def _first_line(e: BaseException) -> str:
    lines = [s.strip() for s in str(e).splitlines() if s.strip()]
    return lines[0] if lines else type(e).__name__


def read_metrics(csv_path: Path, error: type[Exception] = MetricsError) -> pl.DataFrame:
    """All of metrics.csv as Float64 (empty cells null), whatever polars would infer.

    Read as text first: a column that is empty in the first rows (test/* before the test
    row) would otherwise be typed wrongly; a cell that is not a number is an error, not a
    silent null.
    """
    try:
        raw = pl.read_csv(csv_path, infer_schema=False)
    except pl.exceptions.NoDataError:
        raise error(f"{csv_path}: empty (expected a CSV header and metric rows)") from None
    except (pl.exceptions.PolarsError, OSError, UnicodeDecodeError) as e:
        raise error(f"{csv_path}: cannot be read as CSV ({_first_line(e)})") from None
    if raw.height == 0:
        raise error(f"{csv_path}: no rows (expected at least one row of logged metrics)")
    if "epoch" not in raw.columns:
        raise error(f"{csv_path}: no 'epoch' column (expected a Lightning CSV log)")
    text = raw.with_columns(pl.all().str.strip_chars())
    num = text.select(pl.all().cast(pl.Float64, strict=False))
    for c in raw.columns:
        bad = text[c].is_not_null() & (text[c] != "") & num[c].is_null()
        if bad.any():
            value = text[c].filter(bad)[0]
            raise error(f"{csv_path}: column {c!r} holds {value!r} (expected numbers)")
    return num


def row_dict(row: dict[str, Any], prefix: str) -> dict[str, float]:
    return {k: float(v) for k, v in row.items() if k.startswith(prefix) and v is not None}


def val_rows(df: pl.DataFrame) -> pl.DataFrame:
    """The last validation row of each epoch, in epoch order."""
    val_cols = [c for c in df.columns if c.startswith("val/")]
    if not val_cols:
        return df.clear()
    has_val = pl.any_horizontal([pl.col(c).is_not_null() for c in val_cols])
    return (df.filter(has_val & pl.col("epoch").is_not_null())
            .group_by("epoch", maintain_order=True).last().sort("epoch"))


def best(val: pl.DataFrame) -> tuple[dict[str, float], int | None]:
    """(val/* metrics, epoch) of the epoch with the lowest val/wsade."""
    if BEST_BY in val.columns:
        # NaN (a diverged epoch) is never the best; polars would sort it last anyway, be explicit
        scored = val.filter(pl.col(BEST_BY).is_not_null() & pl.col(BEST_BY).is_not_nan())
        if scored.height:
            row = scored.row(int(scored[BEST_BY].arg_min()), named=True)
            return row_dict(row, "val/"), int(row["epoch"])
    return {}, None


def last_test(df: pl.DataFrame) -> dict[str, float]:
    """The test/* metrics of the last test row (a run tested again reports its last test)."""
    test_cols = [c for c in df.columns if c.startswith("test/")]
    if not test_cols:
        return {}
    tested = df.filter(pl.any_horizontal([pl.col(c).is_not_null() for c in test_cols]))
    return row_dict(tested.row(-1, named=True), "test/") if tested.height else {}


def summary(csv_path: Path) -> dict[str, float]:
    """``best/epoch``, ``best/val/*`` (the best epoch's validation metrics) and ``test/*``:
    what a dashboard shows for the run, as ``grip compare`` reads it."""
    df = read_metrics(csv_path)
    best_val, epoch = best(val_rows(df))
    out: dict[str, float] = {f"best/{k}": v for k, v in best_val.items()}
    if epoch is not None:
        out["best/epoch"] = float(epoch)
    out.update(last_test(df))
    return out
