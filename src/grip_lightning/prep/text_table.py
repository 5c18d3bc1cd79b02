"""Whitespace-separated numeric tables read with Polars, validated with line numbers.

Why our own reader and not ``pl.read_csv`` with a schema: Polars reports a ragged or
non-numeric row without its line number. Here each line is split once in Polars (vectorised)
and every check names the first offending line, 1-based as an editor shows it. The bytes are
decoded here too (not by a CSV parser), so binary garbage or non-UTF-8 text is reported with
its line instead of surfacing as a Polars exception.
"""

from __future__ import annotations

import gzip
import zlib
from collections.abc import Callable
from pathlib import Path

import polars as pl

from grip_lightning.prep.errors import PrepareError, need_file, os_reason


def read_numeric_table(
    path: str | Path,
    columns: list[str],
    integer_columns: tuple[str, ...] = (),
    min_columns: int | None = None,
) -> pl.DataFrame:
    """Read one headerless whitespace table of numbers; see :func:`read_numeric_tables`."""
    return read_numeric_tables([path], columns, integer_columns, min_columns).drop("file")


#: Integers beyond this lose precision as float64 (how numbers are parsed) and overflow
#: nothing downstream; larger "ids" such as 1e30 are garbage, not identifiers.
MAX_INTEGER = 2**53
#: The largest float32 (3.4e38): a coordinate beyond it is stored as inf in float32 (with
#: only a RuntimeWarning), so it is refused on reading, whatever the storage type.
MAX_FLOAT = 3.4028234663852886e38


def read_bytes(path: Path) -> bytes:
    """The file's bytes, gunzipped when it starts with the gzip magic (as Polars would)."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise PrepareError(path, f"cannot read it ({os_reason(e)})") from None
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as e:
            raise PrepareError(path, f"not a readable gzip file ({e})") from None
    return data


def _read_lines(path: Path, columns: list[str], rows: str | None = None) -> pl.DataFrame:
    """Every line of a text file as ``line`` (1-based) + ``text`` (blank lines kept).

    Decoded here as strict UTF-8: invalid bytes (binary garbage, Latin-1 text) are an error
    naming the line, where a CSV parser would raise without one or split on a stray byte.
    ``rows`` describes the expected rows in messages (default: rows of ``columns``).
    """
    need_file(path)
    what = rows or "rows of " + " ".join(columns)
    if path.stat().st_size == 0:
        raise PrepareError(path, f"file is empty (expected {what})")
    data = read_bytes(path)
    if not data:
        raise PrepareError(path, f"file is empty (expected {what})")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line_start = data.rfind(b"\n", 0, e.start) + 1
        raise PrepareError(
            path, f"byte 0x{data[e.start]:02x} at column {e.start - line_start + 1} is not "
            f"UTF-8 text (expected text: {what}; a binary or non-UTF-8 file?)",
            data.count(b"\n", 0, e.start) + 1,
        ) from None
    text = text.removeprefix("\ufeff")
    if text.endswith("\n"):
        text = text[:-1]
    lines = pl.Series("text", [text], dtype=pl.String).str.split("\n").explode(empty_as_null=False)
    return lines.to_frame().with_row_index("line", offset=1)


def read_numeric_tables(
    paths: list[str | Path],
    columns: list[str],
    integer_columns: tuple[str, ...] = (),
    min_columns: int | None = None,
    on_file: Callable[[Path], None] | None = None,
) -> pl.DataFrame:
    """Read headerless whitespace tables of numbers, validated together in one pass.

    Returns the columns plus ``file`` (index into ``paths``) and ``line`` (1-based).
    Blank lines are skipped (but counted for line numbers). ``min_columns`` allows extra
    trailing columns (ignored); by default the count must equal ``len(columns)``.
    Raises PrepareError on an empty file, a wrong field count, a non-numeric, NaN or
    infinite field, one beyond float32's range (:data:`MAX_FLOAT`), or a non-integer value in
    ``integer_columns``. ``on_file`` is called
    after each file is read (progress bars).
    """
    paths = [Path(p) for p in paths]
    parts = []
    for i, path in enumerate(paths):
        lines = _read_lines(path, columns)
        lines = lines.with_columns(pl.col("text").str.strip_chars()).filter(pl.col("text") != "")
        if lines.height == 0:
            raise PrepareError(path, "file has no data rows (expected " + " ".join(columns) + ")")
        parts.append(lines.with_columns(pl.lit(i, dtype=pl.Int32).alias("file")))
        if on_file is not None:
            on_file(path)
    df = pl.concat(parts)

    def fail(row_index: int, message: str) -> PrepareError:
        return PrepareError(
            paths[int(df["file"][row_index])], message, int(df["line"][row_index])
        )

    df = df.with_columns(
        pl.col("text").str.replace_all(r"\s+", " ").str.split(" ").alias("f")
    ).with_columns(pl.col("f").list.len().alias("n"))
    want = len(columns)
    bad = (pl.col("n") < min_columns) if min_columns is not None else (pl.col("n") != want)
    bad_mask = df.select(bad.alias("b"))["b"]
    if bad_mask.any():
        i = int(bad_mask.arg_max())
        expected = f"at least {min_columns}" if min_columns is not None else str(want)
        raise fail(
            i,
            f"expected {expected} whitespace-separated fields ({' '.join(columns)}), "
            f"got {df['n'][i]}",
        )
    df = df.select(
        "file",
        "line",
        *[pl.col("f").list.get(i).alias(c) for i, c in enumerate(columns)],
    )
    parsed = df.with_columns(pl.col(c).cast(pl.Float64, strict=False) for c in columns)
    checks = parsed.select(
        *[(pl.col(c).is_null() | pl.col(c).is_nan() | pl.col(c).is_infinite()).alias(c)
          for c in columns],
        *[(pl.col(c) != pl.col(c).floor()).alias(f"int:{c}") for c in integer_columns],
        *[(pl.col(c).abs() > MAX_INTEGER).alias(f"range:{c}") for c in integer_columns],
        *[(pl.col(c).abs() > MAX_FLOAT).alias(f"float:{c}") for c in columns
          if c not in integer_columns],
    )
    flags = checks.select(pl.all().any()).row(0, named=True)
    for c in columns:
        if flags[c]:
            i = int(checks[c].arg_max())
            what = "NaN or infinite" if parsed[c][i] is not None else "not a number"
            raise fail(i, f"column {c} is {what}: {df[c][i]!r} (expected a finite number)")
    for c in integer_columns:
        if flags[f"int:{c}"]:
            i = int(checks[f"int:{c}"].arg_max())
            raise fail(i, f"column {c} must be an integer, got {df[c][i]!r}")
        if flags[f"range:{c}"]:
            i = int(checks[f"range:{c}"].arg_max())
            raise fail(i, f"column {c} is out of range: {df[c][i]!r} (expected an integer "
                       f"within +-{MAX_INTEGER})")
    for c in columns:
        if flags.get(f"float:{c}"):
            i = int(checks[f"float:{c}"].arg_max())
            raise fail(i, f"column {c} is out of range: {df[c][i]!r} (expected a finite number "
                       f"within +-{MAX_FLOAT:.1e}, storable as float32)")
    return parsed.with_columns(pl.col(c).cast(pl.Int64) for c in integer_columns)
