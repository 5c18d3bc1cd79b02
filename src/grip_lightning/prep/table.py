"""Any trajectory table -> Parquet scenes; and the helpers every table reader shares.

``grip prepare table`` reads CSV (header row), Parquet, or whitespace/tab text without a
header (columns then given as 0-based indices), one ``source`` per file (its stem). The
user names the frame, agent, x and y columns (optionally a type column), the units (no
guessing), the seconds per time step (``dt``) and the frame-id increment per time step
(``frame_step``; inferred when not given as the most common positive difference of
consecutive distinct frame ids of each file: ETH/UCY step by 10). With ``frame_step``
inferred, a frame id off that grid is an error; with ``frame_step`` given, rows off the
grid ``first frame + k * frame_step`` are dropped (downsampling) and counted in the manifest.
``resample_dt`` puts every track on another time step by linear interpolation (ETH/UCY's
0.4 s onto ApolloScape's 0.5 s, so the two can train one model); the output's frame ids
are then the new steps' numbers (time / resample_dt).

Scenes: a window of history + future steps starts every ``stride`` steps; it needs at least
one agent at its last observed step and holds every agent present in any of its steps
(no spatial filter); scored = present at the last observed step. agent_type comes from the
``type`` column, else ``default_type`` (1); heading is NaN (not read).

Splits (the frame range of each source, first..last frame id, inclusive):
``time``: per source, the first 1 - val - test of the range is train, then val, then test;
``leave-one-out``: the ``test_source`` is the test split as a whole; every other source
puts the first 1 - val of its range in train and the last val in val. A window goes to a
split only when all its steps lie in that split's frame range (no window crosses a
boundary). The ranges are in the manifest.

Shared with :mod:`grip_lightning.prep.ngsim`: the file readers (:func:`read_columns`,
header-insensitive :func:`find_column`, unit suffixes like ``local_x(m)``), unit conversion
(:data:`FEET_M`), track checks (:func:`check_tracks`), the time grid (:func:`grid_of`,
:func:`to_steps`), split ranges and windows (:func:`split_ranges`, :func:`window_starts`) and
:func:`segment_steps`, which runs :func:`grip_lightning.prep.scenes.segment` on time steps and
stores original frame ids.
"""

from __future__ import annotations

import math
import os
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import numpy as np
import polars as pl
import pyarrow as pa
from tqdm import tqdm

from grip_lightning.prep import output
from grip_lightning.prep.errors import PrepareError, need_file
from grip_lightning.prep.scenes import segment
from grip_lightning.prep.text_table import MAX_FLOAT, MAX_INTEGER, _read_lines

#: One international foot in metres (exact): feet are converted once, on reading.
FEET_M = 0.3048
UNIT_FACTORS = {"m": 1.0, "ft": FEET_M}
_UNIT_NAMES = {
    "m": "m", "meter": "m", "meters": "m", "metre": "m", "metres": "m",
    "ft": "ft", "feet": "ft", "foot": "ft",
}
SPLITS = ("train", "val", "test")
PARQUET_SUFFIXES = (".parquet", ".pq")

Split = Literal["time", "leave-one-out"]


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
    """A column a reader wants: ``spec`` is a header name, or a 0-based index in text files."""

    role: str
    spec: str | int
    required: bool = True
    integer: bool = False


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
                path, f"--{c.role} {spec!r}: this file has no header (whitespace text), so "
                f"columns are 0-based indices (expected e.g. --{c.role} 0)",
            )
        spec = int(spec)
    if spec < 0:
        raise PrepareError(path, f"--{c.role} {spec}: column indices start at 0")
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
            raise PrepareError(path, f"--{c.role} {c.spec}: this file has a header; name the "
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


# ------------------------------------------------------------------ track checks
#: The median speed (m/s) of a table's moving steps above which its units or ``--dt`` must
#: be wrong: 250 km/h, past any road user's typical speed (a table in mm read as metres
#: moves pedestrians at ~1400 m/s, one in cm at ~140).
MAX_MEDIAN_SPEED = 70.0


def check_speeds(rows: pl.DataFrame, step_s: float, paths: Sequence[Path],
                 names: Sequence[str], units: str, dt: float) -> None:
    """Refuse a table whose tracks move implausibly fast for the declared units and dt.

    ``rows``: source, agent_id, step, x, y in metres (after the unit factor); ``step_s``:
    the seconds per ``step`` (``--resample-dt`` once resampled, else ``dt``, the file's
    ``--dt``, which the message names: it sets the times either way). Per source,
    the median speed between consecutive steps of each agent, over steps that move at all
    (standing agents would hide a wrong scale), must stay under ``MAX_MEDIAN_SPEED``.
    """
    key = ["source", "agent_id"]
    speed = rows.sort(*key, "step").select(
        "source",
        ((pl.col("x").diff().over(key) ** 2 + pl.col("y").diff().over(key) ** 2).sqrt()
         / (pl.col("step").diff().over(key) * step_s)).alias("v"),
    ).filter(pl.col("v") > 0)
    med = speed.group_by("source").agg(pl.col("v").median()).filter(
        pl.col("v") > MAX_MEDIAN_SPEED)
    if not med.height:
        return
    src, v = med.sort("v", descending=True).row(0)
    path = paths[list(names).index(src)] if src in names else None
    raise PrepareError(
        path, f"its tracks move at a median {v:.0f} m/s with --units {units} and --dt {dt} s "
        f"(expected under {MAX_MEDIAN_SPEED:.0f} m/s for road users: is the table in "
        "another unit, e.g. cm or mm, or is --dt wrong?)",
    )


def check_tracks(
    df: pl.DataFrame, paths: Sequence[Path], what: str = "agent", hint: str = ""
) -> None:
    """One row per (source, agent_id, frame); frames increase per agent in file order.

    ``df``: file (index into ``paths``), line, source, agent_id, frame, in file order. The
    first offending row in file order is reported: a repeated (agent, frame) (with the
    line of its first row), else a frame lower than the agent's previous row's.
    """
    key = ["source", "agent_id"]
    d = df.select("file", "line", *key, "frame").with_columns(
        (~pl.struct(*key, "frame").is_first_distinct()).alias("dup"),
        pl.col("frame").shift(1).over(key).alias("prev"),
        pl.col("line").shift(1).over(key).alias("prev_line"),
    )
    hits = d.filter(pl.col("dup") | (pl.col("frame") < pl.col("prev")))
    if not hits.height:
        return
    r = hits.row(0, named=True)
    path = paths[r["file"]]
    if r["dup"]:
        first = d.filter(
            (pl.col("source") == r["source"]) & (pl.col("agent_id") == r["agent_id"])
            & (pl.col("frame") == r["frame"])
        )["line"][0]
        raise PrepareError(
            path, f"{what} {r['agent_id']} has a second row for frame {r['frame']} (the first is "
            f"line {first}){hint}; expected one row per {what} and frame", r["line"],
        )
    raise PrepareError(
        path, f"frame {r['frame']} of {what} {r['agent_id']} goes backwards (its previous row, "
        f"line {r['prev_line']}, has frame {r['prev']}); expected increasing frame ids per "
        f"{what} in file order", r["line"],
    )


# ------------------------------------------------------------------ time grid and windows
def infer_frame_step(df: pl.DataFrame, paths: Sequence[Path]) -> dict[str, int]:
    """source -> the most common positive difference of its consecutive distinct frame ids
    (the smallest one on a tie). ``df``: file, source, frame."""
    d = (
        df.select("file", "source", "frame").unique(["source", "frame"])
        .sort("source", "frame")
        .with_columns(pl.col("frame").diff().over("source").alias("d"))
    )
    steps = (
        d.filter(pl.col("d") > 0).group_by("source", "d").len()
        .sort(["source", "len", "d"], descending=[False, True, False])
        .group_by("source", maintain_order=True).first()
    )
    out = dict(zip(steps["source"].to_list(), steps["d"].to_list(), strict=True))
    for src, file in d.select("source", "file").unique("source").iter_rows():
        if src not in out:
            raise PrepareError(paths[file], f"source {src!r} has a single frame id (expected "
                               "several, to infer the frame step; or pass --frame-step)")
    return out


def grid_of(df: pl.DataFrame, frame_step: dict[str, int]) -> pl.DataFrame:
    """Per source: frame_step, phase (first frame mod step), first and last frame id."""
    g = df.group_by("source").agg(
        pl.col("frame").min().alias("first"), pl.col("frame").max().alias("last")
    )
    g = g.with_columns(
        pl.col("source").replace_strict(frame_step, return_dtype=pl.Int64).alias("frame_step")
    )
    return g.with_columns((pl.col("first") % pl.col("frame_step")).alias("phase")).sort("source")


def to_steps(
    df: pl.DataFrame, grid: pl.DataFrame, paths: Sequence[Path] | None = None
) -> tuple[pl.DataFrame, dict[str, int]]:
    """Rows on each source's grid (frame = phase + k * frame_step) with ``step`` = k.

    ``paths`` given (``df`` has file and line): a row off the grid is an error; else such
    rows are dropped. Returns the rows and source -> rows dropped.
    """
    d = df.join(grid.select("source", "frame_step", "phase", "first"), on="source", how="left")
    off = (pl.col("frame") % pl.col("frame_step")) != pl.col("phase")
    if paths is not None:
        hits = d.filter(off)
        if hits.height:
            r = hits.row(0, named=True)
            raise PrepareError(
                paths[r["file"]], f"frame {r['frame']} is off the time grid of this file "
                f"(expected first frame {r['first']} + k * {r['frame_step']}, the most common "
                "frame step; pass --frame-step to downsample)", r["line"],
            )
    dropped = d.filter(off).group_by("source").len()
    counts = {s: 0 for s in grid["source"]}
    counts.update(dict(dropped.iter_rows()))
    kept = d.filter(~off).with_columns((pl.col("frame") // pl.col("frame_step")).alias("step"))
    return kept.drop("frame_step", "phase", "first"), counts


def resample(rows: pl.DataFrame, dt: float, new_dt: float) -> pl.DataFrame:
    """Each track linearly interpolated onto the time grid ``k * new_dt`` (k an integer).

    ``rows``: source, agent_id, step (time = step * dt), x, y, optional agent_type. A new
    step exists where the track is seen at that time, or at both neighbouring steps of the
    old grid (no interpolation across a gap, nor extrapolation past either end); its type is
    that of the old step at or before it. Times are compared as exact fractions (0.4 s * 5
    and 0.5 s * 4 are one time). Returns the same columns with ``step`` = k.
    """
    a, b = Fraction(dt).limit_denominator(10**6).as_integer_ratio()
    c, d = Fraction(new_dt).limit_denominator(10**6).as_integer_ratio()
    lcm = math.lcm(b, d)
    unit_old, unit_new = a * (lcm // b), c * (lcm // d)  # one step, in units of 1/lcm s
    r = rows.sort("source", "agent_id", "step")
    src = r["source"].to_numpy()
    aid = r["agent_id"].to_numpy()
    step = r["step"].to_numpy().astype(np.int64)
    n = len(step)
    if n == 0:
        return r.select(rows.columns)
    starts = np.flatnonzero(np.r_[True, (src[1:] != src[:-1]) | (aid[1:] != aid[:-1])])
    ends = np.r_[starts[1:], n] - 1
    track = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, n]))
    t = step * unit_old
    t0 = t.min()
    span = int(t.max() - t0) + 1
    key = track * span + (t - t0)
    k_lo = -(-t[starts] // unit_new)  # ceil: the first new step inside each track
    k_hi = t[ends] // unit_new
    count = np.maximum(k_hi - k_lo + 1, 0)
    q_track = np.repeat(np.arange(len(starts)), count)
    first = np.cumsum(count) - count  # each track's first query
    k = np.arange(count.sum()) + np.repeat(k_lo - first, count)
    q = q_track * span + (k * unit_new - t0)
    i = np.searchsorted(key, q, side="right") - 1  # the old step at or before each new one
    j = np.minimum(i + 1, n - 1)
    exact = key[i] == q
    ok = exact | ((step[j] == step[i] + 1) & (track[j] == track[i]))  # no gap between
    i, j, k, q, exact = i[ok], j[ok], k[ok], q[ok], exact[ok]
    w = np.where(exact, 0.0, (q - key[i]) / np.maximum(key[j] - key[i], 1))
    out = {"source": src[i], "agent_id": aid[i], "step": k}
    for col in ("x", "y"):
        v = r[col].to_numpy().astype(np.float64)
        out[col] = v[i] * (1.0 - w) + v[j] * w
    if "agent_type" in r.columns:
        out["agent_type"] = r["agent_type"].to_numpy()[i]
    return pl.DataFrame(out).cast({c: r.schema[c] for c in out if c not in ("x", "y")})


def split_ranges(
    first: int, last: int, fractions: Sequence[tuple[str, float]]
) -> dict[str, list[int] | None]:
    """Consecutive frame ranges [a, b] (inclusive) of first..last, in ``fractions`` order;
    None for an empty one. Edges at ``first + round(cumulative fraction * frames)``."""
    n = last - first + 1
    out: dict[str, list[int] | None] = {}
    lo, cum = first, 0.0
    for k, (name, frac) in enumerate(fractions):
        cum += frac
        hi = last + 1 if k == len(fractions) - 1 else first + round(cum * n)
        out[name] = [lo, hi - 1] if hi > lo else None
        lo = max(lo, hi)
    return out


def window_starts(
    grid: pl.DataFrame, ranges: dict[str, dict[str, list[int] | None]], steps: int, stride: int
) -> pl.DataFrame:
    """Windows inside each split's frame range: source, split, start_frame (time steps).

    Starts every ``stride`` steps from the first grid step of the range; a window's last
    step must still be inside the range. Ordered by source (as ``grid``), then start.
    """
    parts = []
    for src, fs, phase in grid.select("source", "frame_step", "phase").iter_rows():
        for split in SPLITS:
            r = ranges[src].get(split)
            if r is None:
                continue
            lo = -((phase - r[0]) // fs)  # ceil((a - phase) / fs): first step at or after a
            hi = (r[1] - phase) // fs - (steps - 1)  # last start whose window ends by b
            starts = np.arange(lo, hi + 1, stride, dtype=np.int64)
            parts.append(pl.DataFrame(
                {"source": [src] * len(starts), "split": [split] * len(starts),
                 "start_frame": starts},
                schema={"source": pl.String, "split": pl.String, "start_frame": pl.Int64},
            ))
    empty = pl.DataFrame(schema={"source": pl.String, "split": pl.String,
                                 "start_frame": pl.Int64})
    return pl.concat([empty, *parts]).sort("source", "start_frame", maintain_order=True)


def segment_steps(
    rows: pl.DataFrame,
    windows: pl.DataFrame,
    grid: pl.DataFrame,
    steps: int,
    history: int,
    members: pl.DataFrame | None = None,
) -> pa.Table:
    """:func:`grip_lightning.prep.scenes.segment` on time steps; the table's start_frame is put back
    in the file's frame ids (phase + start step * frame_step).

    rows: source, step, agent_id, agent_type, x, y, heading. windows: source, start_frame
    (a step), scene_id. members: see :func:`~grip_lightning.prep.scenes.segment`.
    """
    long = rows.select(
        "source", pl.col("step").alias("frame"), "agent_id", "agent_type", "x", "y", "heading"
    )
    table = segment(long, windows, steps, history, members=members)
    sf = pl.from_arrow(table.select(["source", "start_frame"]))
    assert isinstance(sf, pl.DataFrame)
    orig = sf.with_columns(pl.col("source").cast(pl.String)).join(
        grid.select("source", "frame_step", "phase"), on="source", how="left",
        maintain_order="left",
    ).select(pl.col("start_frame") * pl.col("frame_step") + pl.col("phase"))
    i = table.schema.get_field_index("start_frame")
    values = orig.to_series().to_numpy().astype(np.int64)
    return table.set_column(i, "start_frame", pa.array(values, type=pa.int64()))


def present_at(rows: pl.DataFrame, windows: pl.DataFrame, offset: int) -> pl.DataFrame:
    """The windows with at least one row at step start_frame + offset."""
    at = rows.select("source", "step").unique()
    return windows.join(
        at, left_on=["source", pl.col("start_frame") + offset], right_on=["source", "step"],
        how="semi",
    )


def frame_ranges_manifest(
    grid: pl.DataFrame, ranges: dict[str, dict[str, list[int] | None]]
) -> dict[str, dict[str, Any]]:
    return {
        src: {"frames": [first, last], "frame_step": fs, "phase": phase, "splits": ranges[src]}
        for src, first, last, fs, phase in grid.select(
            "source", "first", "last", "frame_step", "phase").iter_rows()
    }


# ------------------------------------------------------------------ grip prepare table
@dataclass(frozen=True)
class Options:
    """Everything that changes the prepared output (recorded in the manifest)."""

    name: str
    frame: str | int
    agent: str | int
    x: str | int
    y: str | int
    units: str
    dt: float
    history: int
    future: int
    type: str | int | None = None
    frame_step: int | None = None
    split: Split = "time"
    test_source: str | None = None
    val_frac: float = 0.1
    test_frac: float = 0.25
    stride: int = 1
    default_type: int = 1
    resample_dt: float | None = None

    def check(self) -> None:
        name = self.name
        if not name or name in (".", "..") or "/" in name or "\\" in name:
            raise PrepareError(None, f"--name must be a plain folder name, got {name!r}")
        unit_factor(self.units)
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise PrepareError(None, f"--dt must be > 0 seconds, got {self.dt}")
        r = self.resample_dt
        if r is not None and not (r > 0 and math.isfinite(r)):
            raise PrepareError(None, f"--resample-dt must be > 0 seconds, got {r}")
        for opt in ("history", "future", "stride"):
            if getattr(self, opt) < 1:
                raise PrepareError(None, f"--{opt} must be >= 1, got {getattr(self, opt)}")
        if self.frame_step is not None and self.frame_step < 1:
            raise PrepareError(None, f"--frame-step must be >= 1, got {self.frame_step}")
        if not -128 <= self.default_type <= 127:
            raise PrepareError(None, f"--default-type must fit int8, got {self.default_type}")
        if self.split not in ("time", "leave-one-out"):
            raise PrepareError(None, f"--split must be time or leave-one-out, got {self.split!r}")
        for opt in ("val_frac", "test_frac"):
            v = getattr(self, opt)
            if not 0.0 <= v < 1.0:
                raise PrepareError(None, f"--{opt.replace('_', '-')} must be in [0, 1), got {v}")
        if self.split == "time" and self.val_frac + self.test_frac >= 1.0:
            raise PrepareError(None, "--val-frac + --test-frac must be < 1 (train would be empty)")
        if self.split == "leave-one-out" and not self.test_source:
            raise PrepareError(None, "--split leave-one-out needs --test-source NAME")


def fraction_plan(
    names: Sequence[str], opts: Options
) -> dict[str, list[tuple[str, float]]]:
    """source -> (split, fraction of its frame range) in time order."""
    if opts.split == "time":
        train = 1.0 - opts.val_frac - opts.test_frac
        plan = [("train", train), ("val", opts.val_frac), ("test", opts.test_frac)]
        return {n: plan for n in names}
    if opts.test_source not in names:
        raise PrepareError(
            None, f"--test-source {opts.test_source!r} is not one of the sources {list(names)}"
        )
    if len(names) < 2:
        raise PrepareError(None, "--split leave-one-out needs at least two sources")
    rest = [("train", 1.0 - opts.val_frac), ("val", opts.val_frac)]
    return {n: [("test", 1.0)] if n == opts.test_source else rest for n in names}


def read_table(path: Path, opts: Options) -> Columns:
    cols = [
        Col("frame", opts.frame, integer=True),
        Col("agent_id", opts.agent, integer=True),
        Col("x", opts.x),
        Col("y", opts.y),
    ]
    if opts.type is not None:
        cols.append(Col("agent_type", opts.type, integer=True))
    got = read_columns(path, cols)
    for role in ("x", "y"):
        declared = unit_of(got.names[role])
        if declared is not None and declared != opts.units:
            raise PrepareError(
                path, f"column {got.names[role]} says {declared} but --units is {opts.units} "
                "(expected them to agree)", 1,
            )
    if "agent_type" in got.df.columns:
        bad = got.df.filter((pl.col("agent_type") < -128) | (pl.col("agent_type") > 127))
        if bad.height:
            r = bad.row(0, named=True)
            raise PrepareError(path, f"column {got.names['agent_type']} value {r['agent_type']} "
                               "does not fit an int8 agent type (expected -128..127)", r["line"])
    return got


def prepare(
    raw: str | Path | Sequence[str | Path],
    out: str | Path,
    opts: Options,
    progress: bool = True,
    force: bool = False,
) -> dict[str, Any]:
    """Prepare trajectory tables into ``out/<opts.name>``; returns the manifest (+ skipped)."""
    t0 = time.perf_counter()
    opts.check()
    paths = check_files([raw] if isinstance(raw, (str, Path)) else raw)
    folder = output.target(out, opts.name, files=paths)  # before any work (see output.py)
    names = source_names(paths)
    plan = fraction_plan(names, opts)
    sources = describe(paths)
    fp = output.fingerprint(f"table:{opts.name}", asdict(opts), sources)
    done = output.existing(folder, fp, force)
    if done is not None:
        return done

    factor = unit_factor(opts.units)
    steps = opts.history + opts.future
    with tqdm(total=len(paths) + 1, desc=opts.name, unit="file", disable=not progress) as bar:
        parts = []
        for i, (path, name) in enumerate(zip(paths, names, strict=True)):
            got = read_table(path, opts)
            parts.append(got.df.with_columns(
                pl.lit(i, dtype=pl.Int32).alias("file"), pl.lit(name).alias("source")
            ))
            bar.update(1)
        df = pl.concat(parts, how="diagonal_relaxed")
        check_tracks(df, paths)
        inferred = opts.frame_step is None
        frame_step = (infer_frame_step(df, paths) if inferred
                      else dict.fromkeys(names, opts.frame_step))
        grid = grid_of(df, frame_step)
        kept, dropped = to_steps(df, grid, paths if inferred else None)
        if opts.resample_dt is not None:
            kept = resample(kept.select("source", "agent_id", "step", "x", "y",
                                        *(["agent_type"] if "agent_type" in kept.columns
                                          else [])), opts.dt, opts.resample_dt)
            # the new steps are the output's frame ids: one id per step, no phase
            grid = grid_of(kept.with_columns(pl.col("step").alias("frame")),
                           dict.fromkeys(names, 1))
        if "agent_type" not in kept.columns:
            kept = kept.with_columns(pl.lit(opts.default_type).alias("agent_type"))
        rows = kept.select(
            "source", "step", "agent_id", pl.col("agent_type").cast(pl.Int8),
            (pl.col("x") * factor).alias("x"), (pl.col("y") * factor).alias("y"),
            pl.lit(float("nan"), dtype=pl.Float32).alias("heading"),
        )
        check_speeds(rows, opts.dt if opts.resample_dt is None else opts.resample_dt,
                     paths, names, opts.units, opts.dt)
        ranges = {src: split_ranges(first, last, plan[src])
                  for src, first, last in grid.select("source", "first", "last").iter_rows()}
        win = window_starts(grid, ranges, steps, opts.stride)
        win = present_at(rows, win, opts.history - 1)
        if win.height == 0:  # an empty dataset would replace a good one without a word
            span = int(grid.select((pl.col("last") - pl.col("first") + 1).max()).item())
            raise PrepareError(paths[0] if len(paths) == 1 else None,
                               f"no window of {steps} steps (--history {opts.history} + "
                               f"--future {opts.future}) with an agent at its last observed "
                               f"step: the longest recording spans {span} steps")
        win = win.with_row_index("scene_id").with_columns(pl.col("scene_id").cast(pl.Int64))
        splits = {
            s: segment_steps(rows, win.filter(pl.col("split") == s), grid, steps, opts.history)
            for s in SPLITS
        }
        bar.update(1)

    frames = frame_ranges_manifest(grid, ranges)
    for src, info in frames.items():
        info["rows_off_grid"] = dropped.get(src, 0)
    manifest = {
        "dataset": opts.name,
        "reader": "table",
        "options": asdict(opts),
        "sources": sources,
        "source_names": dict(zip([s["name"] for s in sources], names, strict=True)),
        "dt_seconds": opts.dt if opts.resample_dt is None else opts.resample_dt,
        "history": opts.history,
        "future": opts.future,
        "units": opts.units,
        "frame_step_inferred": inferred,
        "frame_ranges": frames,
        "recordings": {s: sorted(win.filter(pl.col("split") == s)["source"].unique().to_list())
                       for s in SPLITS},
    }
    result = output.write_dataset(folder, splits, manifest, fp)
    return {**result, "skipped": False, "seconds": time.perf_counter() - t0}
