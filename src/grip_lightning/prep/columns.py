"""Reading the columns of any trajectory table file, as every table reader does.

``grip prepare table`` and ``grip prepare ngsim`` both read user files whose layout they
only partly know: CSV with a header row (names in any capitalisation, with an optional unit
suffix like ``local_x(m)``), Parquet, or headerless whitespace text (columns as 0-based
indices). This module is that shared reader, kept apart from either dataset's scene rules:
:func:`read_columns` returns the wanted roles as numbers, each bad value or missing column one
error naming the file, the line and what was expected; :func:`find_column` matches header
names; :func:`unit_of` / :data:`FEET_M` handle length units; :func:`source_names`,
:func:`describe` and :func:`check_files` name and fingerprint the input files.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import polars as pl

from grip_lightning.prep import output
from grip_lightning.prep.errors import PrepareError, need_file
from grip_lightning.prep.text_table import MAX_FLOAT, MAX_INTEGER, _read_lines

#: One international foot in metres (exact): feet are converted once, on reading.
FEET_M = 0.3048
UNIT_FACTORS = {"m": 1.0, "ft": FEET_M}
_UNIT_NAMES = {
    "m": "m", "meter": "m", "meters": "m", "metre": "m", "metres": "m",
    "ft": "ft", "feet": "ft", "foot": "ft",
}
PARQUET_SUFFIXES = (".parquet", ".pq")


# ------------------------------------------------------------------ names and units
def split_unit(name: str) -> tuple[str, str | None]:
    """``"local_x(m)"`` -> ``("local_x", "m")``; ``"Local_X"`` -> ``("Local_X", None)``.

    The suffix is returned as written (lower-cased); :func:`unit_of` maps it to m / ft.
    """
    m = re.fullmatch(r"\s*(.*?)\s*\(\s*([^()]*?)\s*\)\s*", name)
    if not m or not m.group(1):
        return name.strip(), None
    return m.group(1), m.group(2).lower()


def unit_of(name: str) -> str | None:
    """The unit a column name declares by its suffix: "m", "ft", or None (no unit suffix).

    A suffix that is not a length unit (``v_Acc(m/s2)``) counts as none.
    """
    return _UNIT_NAMES.get(split_unit(name)[1] or "")


def unit_factor(unit: str) -> float:
    if unit not in UNIT_FACTORS:
        raise PrepareError(None, f"--units must be m or ft, got {unit!r}")
    return UNIT_FACTORS[unit]


def find_column(header: Sequence[str], wanted: str, path: Path | None = None) -> str | None:
    """The header name meaning ``wanted``: exact, else any capitalisation, else the same name
    without a unit suffix (``Local_X`` finds ``local_x(m)``). None when absent; two equally
    good matches are an error (line 1 of ``path``)."""
    levels: list[Callable[[str], bool]] = [
        lambda h: h == wanted,
        lambda h: h.strip().casefold() == wanted.strip().casefold(),
        lambda h: split_unit(h)[0].casefold() == split_unit(wanted)[0].casefold(),
    ]
    for match in levels:
        hits = [h for h in header if match(h)]
        if len(hits) == 1:
            return hits[0]
        if len(hits) > 1:
            raise PrepareError(
                path, f"column {wanted!r} is ambiguous: the header has {hits} "
                "(expected exactly one such column)", 1,
            )
    return None


def source_names(paths: Sequence[Path]) -> list[str]:
    """One source name per file: its stem (``us101_subset.csv.gz`` -> ``us101_subset``);
    the path relative to the files' common folder when two stems clash."""
    def stem(p: Path) -> str:
        name = p.name
        if name.endswith(".gz"):
            name = name[:-3]
        return Path(name).stem

    names = [stem(p) for p in paths]
    if len(set(names)) < len(names):
        root = common_root(paths)
        names = [(Path(os.path.abspath(p)).parent.relative_to(root) / stem(p)).as_posix()
                 for p in paths]
    if len(set(names)) < len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise PrepareError(paths[names.index(dup)], f"given twice (source {dup!r})")
    return names


def common_root(paths: Sequence[Path]) -> Path:
    """The deepest folder holding all ``paths`` (manifest source names are relative to it)."""
    return Path(os.path.commonpath([os.path.dirname(os.path.abspath(p)) for p in paths]))


def describe(paths: Sequence[Path]) -> list[dict[str, Any]]:
    """:func:`~grip_lightning.prep.output.describe_sources` of files given by any paths."""
    absolute = [Path(os.path.abspath(p)) for p in paths]
    return output.describe_sources(absolute, common_root(paths))


def check_files(paths: Sequence[str | Path]) -> list[Path]:
    out = [Path(p) for p in paths]
    if not out:
        raise PrepareError(None, "no input files given (expected --raw FILE [FILE ...])")
    for p in out:
        need_file(p)
    return out


# ------------------------------------------------------------------ reading columns
@dataclass(frozen=True)
class Col:
    """A column a reader wants: ``spec`` is a header name, or a 0-based index in text files;
    ``flag`` the option that gave ``spec``, as messages name it (default ``--ROLE``)."""

    role: str
    spec: str | int
    required: bool = True
    integer: bool = False
    flag: str | None = None

    @property
    def option(self) -> str:
        """The flag that names this column (``--agent`` for role ``agent_id``)."""
        return self.flag or f"--{self.role}"


@dataclass
class Columns:
    """What :func:`read_columns` read: ``df`` has ``line`` plus one column per found role
    (Int64 for integer roles, else Float64); ``names`` is role -> the file's column name."""

    df: pl.DataFrame
    names: dict[str, str]


def file_kind(path: Path) -> Literal["csv", "parquet", "text"]:
    name = path.name.lower()
    if name.endswith(".gz"):
        name = name[:-3]
    if name.endswith(".csv"):
        return "csv"
    if name.endswith(PARQUET_SUFFIXES):
        return "parquet"
    return "text"


def read_columns(
    path: Path,
    cols: Sequence[Col],
    *,
    text_fields: int | None = None,
    text_names: Sequence[str] | None = None,
    expected: str = "",
) -> Columns:
    """Read the wanted columns of one file (CSV with header, Parquet, or headerless text),
    validated: every error names the file, the line (CSV: the header is line 1; Parquet: the
    row number) and what was expected.

    Text files: whitespace or tab separated; ``text_fields`` fixes the field count (else at
    least the largest index + 1), ``text_names`` names the fields in messages. ``expected``
    describes the wanted columns in a missing-column message.
    """
    kind = file_kind(path)
    if kind == "text":
        raw, names = _read_text(path, cols, text_fields, text_names)
    else:
        raw, names = (_read_csv if kind == "csv" else _read_parquet)(path, cols, expected)
    return Columns(_to_numbers(raw, path, [c for c in cols if c.role in names], names), names)


def _column_index(c: Col, path: Path) -> int:
    spec = c.spec
    if isinstance(spec, str):
        if not spec.strip().isdigit():
            raise PrepareError(
                path, f"{c.option} {spec!r}: this file has no header (whitespace text), so "
                f"columns are 0-based indices (expected e.g. {c.option} 0)",
            )
        spec = int(spec)
    if spec < 0:
        raise PrepareError(path, f"{c.option} {spec}: column indices start at 0")
    return spec


def _read_text(
    path: Path, cols: Sequence[Col], fields: int | None, field_names: Sequence[str] | None
) -> tuple[pl.DataFrame, dict[str, str]]:
    index = {c.role: _column_index(c, path) for c in cols}
    need = max(index.values()) + 1
    if fields is not None and need > fields:
        raise PrepareError(path, f"column index {need - 1} >= the {fields} fields of this format")

    def field_name(i: int) -> str:
        return field_names[i] if field_names and i < len(field_names) else f"{i}"

    described = list(field_names) if field_names else [
        f"{c.role}(column {index[c.role]})" for c in sorted(cols, key=lambda c: index[c.role])
    ]
    lines = _read_lines(path, described)
    lines = lines.with_columns(pl.col("text").str.strip_chars()).filter(pl.col("text") != "")
    if lines.height == 0:
        raise PrepareError(path, "file has no data rows (expected " + " ".join(described) + ")")
    df = lines.select(
        "line", pl.col("text").str.replace_all(r"\s+", " ").str.split(" ").alias("f")
    ).with_columns(pl.col("f").list.len().alias("n"))
    bad = (pl.col("n") != fields) if fields is not None else (pl.col("n") < need)
    hits = df.filter(bad)
    if hits.height:
        r = hits.row(0, named=True)
        want = str(fields) if fields is not None else f"at least {need}"
        names = f" ({' '.join(field_names)})" if field_names else ""
        raise PrepareError(
            path, f"expected {want} whitespace-separated fields{names}, got {r['n']}", r["line"]
        )
    names = {c.role: field_name(index[c.role]) for c in cols}
    raw = df.select("line", *[pl.col("f").list.get(index[c.role]).alias(c.role) for c in cols])
    return raw, names


def _lookup(
    header: Sequence[str], cols: Sequence[Col], path: Path, expected: str
) -> dict[str, str]:
    names: dict[str, str] = {}
    missing = []
    for c in cols:
        if isinstance(c.spec, int):
            raise PrepareError(path, f"{c.option} {c.spec}: this file has a header; name the "
                               "column instead of giving an index", 1)
        found = find_column(header, c.spec, path)
        if found is not None:
            names[c.role] = found
        elif c.required:
            missing.append(c.spec)
    if missing:
        what = ", ".join(missing)
        plural = "s" if len(missing) > 1 else ""
        hint = f"; expected {expected}" if expected else ""
        raise PrepareError(
            path, f"missing required column{plural} {what} (the header has "
            f"{', '.join(header)}{hint})", 1,
        )
    return names


def _read_csv(
    path: Path, cols: Sequence[Col], expected: str
) -> tuple[pl.DataFrame, dict[str, str]]:
    if path.stat().st_size == 0:
        raise PrepareError(path, "file is empty (expected a header row, then data rows)")
    with path.open("rb") as f:
        first = f.readline(400)
    # UTF-16 (a spreadsheet's "Unicode text"): Polars would read NULs into every column
    # name; binary elsewhere in a file is reported at its line by the UTF-8 check below
    compressed = first.startswith((b"\x1f\x8b", b"\x28\xb5\x2f\xfd"))  # gzip, zstd
    if first.startswith((b"\xff\xfe", b"\xfe\xff")) or (
            not compressed and len(first) >= 4 and first.count(b"\x00") * 3 >= len(first)):
        raise PrepareError(path, "not UTF-8 text: its first line is UTF-16 (save the table as "
                           "UTF-8 CSV)", 1)
    try:
        df = pl.read_csv(path, infer_schema=False)
    except pl.exceptions.NoDataError:
        raise PrepareError(path, "file is empty (expected a header row, then data rows)") from None
    except (pl.exceptions.PolarsError, OSError) as e:
        # Polars names no line: find it (bad bytes, a quote, a ragged row) ourselves
        raise _ragged_csv(path) or PrepareError(
            path, f"not a readable CSV file ({_first_line(e)}; expected a header row, then "
            "comma-separated rows)",
        ) from None
    names = _lookup(df.columns, cols, path, expected)
    # blank lines read as all-null rows: skip them, keep the line numbers (header = line 1)
    df = df.with_row_index("line", offset=2).with_columns(pl.col("line").cast(pl.Int64))
    df = df.filter(~pl.all_horizontal(pl.exclude("line").is_null()))
    if df.height == 0:
        raise PrepareError(path, "file has no data rows (expected rows after the header)")
    raw = df.select("line", *[pl.col(names[c.role]).alias(c.role) for c in cols
                              if c.role in names])
    return raw, names


def _first_line(e: BaseException, limit: int = 120) -> str:
    """A library's exception text cut to its first line (our errors are one line)."""
    text = str(e).strip()
    text = text.splitlines()[0] if text else type(e).__name__
    return text if len(text) <= limit else text[:limit] + "..."


def _ragged_csv(path: Path) -> PrepareError | None:
    """The first line with an unclosed double quote, else the first one with more
    comma-separated fields than the header, if any (a line that is not UTF-8 text raises its
    own PrepareError)."""
    lines = _read_lines(path, [], rows="comma-separated values under a header row")
    lines = lines.filter(pl.col("text").is_not_null())
    quotes = lines.filter(pl.col("text").str.count_matches('"', literal=True) % 2 == 1)
    if quotes.height:
        return PrepareError(path, "unclosed double quote (expected comma-separated values, "
                            "each quoted field closed on its line)", int(quotes["line"][0]))
    n = lines.with_columns((pl.col("text").str.count_matches(",") + 1).alias("n"))
    want = int(n["n"][0])
    hits = n.filter(pl.col("n") > want)
    if not hits.height:
        return None
    r = hits.row(0, named=True)
    return PrepareError(
        path, f"expected {want} comma-separated fields (as in the header), got {r['n']}",
        r["line"],
    )


def _read_parquet(
    path: Path, cols: Sequence[Col], expected: str
) -> tuple[pl.DataFrame, dict[str, str]]:
    try:
        header = list(pl.read_parquet_schema(path))
    except Exception as e:  # noqa: BLE001 - any unreadable file is bad input
        raise PrepareError(path, f"not a readable Parquet file ({_first_line(e)})") from None
    names = _lookup(header, cols, path, expected)
    wanted = list(dict.fromkeys(names.values()))
    try:
        df = pl.read_parquet(path, columns=wanted)
    except Exception as e:  # noqa: BLE001 - a damaged data page is bad input too
        raise PrepareError(path, f"not a readable Parquet file ({_first_line(e)})") from None
    if df.height == 0:
        raise PrepareError(path, "file has no rows")
    raw = df.with_row_index("line", offset=1).select(
        pl.col("line").cast(pl.Int64), *[pl.col(names[c.role]).alias(c.role) for c in cols
                                         if c.role in names]
    )
    return raw, names


def _to_numbers(
    raw: pl.DataFrame, path: Path, cols: Sequence[Col], names: dict[str, str]
) -> pl.DataFrame:
    """Cast each role column to a number; the first bad value (in line order) is an error."""
    values, checks = [], []
    for c in cols:
        col = pl.col(c.role)
        if raw.schema[c.role] == pl.String:
            text = col.str.strip_chars()
            empty = col.is_null() | (text == "")
            val = text.cast(pl.Float64, strict=False)
        else:
            empty = col.is_null()
            val = col.cast(pl.Float64, strict=False)
        values.append(val.alias(c.role))
        checks += [
            empty.alias(f"empty:{c.role}"),
            (~empty & val.is_null()).alias(f"nan:{c.role}"),  # not a number
            (val.is_nan() | val.is_infinite()).fill_null(False).alias(f"inf:{c.role}"),
        ]
        if c.integer:
            checks.append((val != val.floor()).fill_null(False).alias(f"int:{c.role}"))
            checks.append((val.abs() > MAX_INTEGER).fill_null(False).alias(f"range:{c.role}"))
        else:  # beyond float32 it would be stored as inf (whatever the storage type, refused)
            checks.append((val.abs() > MAX_FLOAT).fill_null(False).alias(f"float:{c.role}"))
    flags = raw.select(*checks)
    any_bad = flags.select(pl.any_horizontal(pl.all()).alias("bad"))["bad"]
    if any_bad.any():
        i = int(any_bad.arg_max())
        row = flags.row(i, named=True)
        kind, role = next(k for k, v in row.items() if v).split(":")
        name, text = names[role], raw[role][i]
        message = {
            "empty": f"column {name} is empty (expected a number)",
            "nan": f"column {name} is not a number: {text!r} (expected a finite number)",
            "inf": f"column {name} is NaN or infinite: {_shown(text)} (expected a finite number)",
            "int": f"column {name} must be an integer, got {_shown(text)}",
            "range": f"column {name} is out of range: {_shown(text)} (expected an integer "
                     f"within +-{MAX_INTEGER})",
            "float": f"column {name} is out of range: {_shown(text)} (expected a finite "
                     f"number within +-{MAX_FLOAT:.1e}, storable as float32)",
        }[kind]
        raise PrepareError(path, message, int(raw["line"][i]))
    out = raw.select(pl.col("line").cast(pl.Int64), *values)
    return out.with_columns(pl.col(c.role).cast(pl.Int64) for c in cols if c.integer)


def _shown(value: Any) -> str:
    return repr(value) if isinstance(value, str) else repr(str(value))
