"""NGSIM I-80 / US-101 (highway, 10 Hz) -> Parquet scenes, with the paper's highway protocol.

Inputs (any number of files, each optionally gz-compressed):

- raw NGSIM text as published: whitespace separated, no header, 18 columns ``Vehicle_ID
  Frame_ID Total_Frames Global_Time Local_X Local_Y Global_X Global_Y v_Length v_Width v_Class
  v_Vel v_Acc Lane_ID Preceding Following Space_Headway Time_Headway``, in feet;
- a CSV export (``*.csv``, ``*.csv.gz``) with a header row: column names in any
  capitalisation, with an optional unit suffix (``local_x(m)``); Vehicle_ID, Frame_ID, Local_X
  and Local_Y are required, Global_Time, v_Class, Lane_ID and v_Length are used when present
  (``*.parquet`` with such columns reads the same way).

Units: a ``(m)`` / ``(ft)`` suffix on Local_X / Local_Y says the unit; otherwise ``units``
(``--units``, default ft as in the raw files) does. Everything is converted to metres once, on
reading (1 ft = 0.3048 m exactly). Mistakes that can be seen are errors: a lane width
(Local_X extent / number of distinct Lane_ID, when there are >= 2) outside 1.5..6 m, a
median v_Length outside 2..12 m, or, without Lane_ID, a Local_X extent over 48 m (8 lanes
of 6 m).

Periods (one ``source`` each): the recordings are 15-minute periods whose Frame_ID restarts
(near 0) and whose Vehicle_IDs are reused. Within a period Global_Time (ms since 1970) is
``Global_Time = t0 + 100 * Frame_ID`` with one constant t0, the period's frame-0 time; t0
differs by about 15 minutes between periods (and by months between I-80 and US-101). So
rows are grouped by ``Global_Time - 100 * Frame_ID``: sorted distinct values more than 60 s
apart start a new period. A file with one period is the source ``<stem>``; one with several
(the shared US-101 subset concatenates 07:50-08:05, 08:05-08:20 and 08:20-08:35) gives
``<stem>.p1``, ``<stem>.p2``, ... in time order. Without Global_Time a file is one period.
The subset's periods cannot be told apart by time of day alone (period 1 runs until 08:05:25
while period 2 starts at 08:04:26, local time), nor by Vehicle_ID, nor by frame resets in
file order (rows are sorted by Vehicle_ID, periods interleaved). Within a period, a
(vehicle, frame) twice is an error (a Vehicle_ID reused for overlapping tracks), and so is a
vehicle whose frames go backwards in file order.

Resampling 10 Hz -> 5 Hz: from frame ids, not row order. Each period keeps the frame ids
of its first frame's parity (a fixed phase) and time step = Frame_ID // 2; a frame missing
from a track is an invalid step, never interpolated.

Protocol (docs/datasets.md): windows of 15 history + 25 future steps (8 s at 0.2 s). Window
start steps every ``stride_s`` seconds (default 5 s: 25 steps) inside each split's frame
range. At each start, the centre candidates are the vehicles present at the last observed
step (step 14) and at every future step; sorted by Local_Y there (then Vehicle_ID), they are
picked greedily: the first is a centre, and each next candidate whose Local_Y is less than
2 x 90 ft = 54.864 m beyond the last picked centre's is skipped, so scenes at the same time do
not overlap. A scene holds every vehicle present at the last observed step whose Local_Y is
within 90 ft = 27.432 m (inclusive) of the centre's: all of them are scored. Slot 0 is the
centre (``center`` column true), then the rest by Vehicle_ID. x = Local_X (lateral), y =
Local_Y (longitudinal), metres. agent_type from v_Class: 1 motorcycle -> 4, 2 auto -> 1,
3 truck -> 2; 1 without a v_Class column. heading is NaN (not in the data).

Splits by time within each period: its frame range (first..last Frame_ID) is cut into the
first 65 % (train), next 10 % (val) and last 25 % (test); a window belongs to a split only if
all its 40 steps lie in that split's range. The ranges are in the manifest (``periods``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
from tqdm import tqdm

from grip_lightning.prep import output
from grip_lightning.prep.errors import PrepareError
from grip_lightning.prep.table import (
    FEET_M,
    SPLITS,
    UNIT_FACTORS,
    Col,
    check_files,
    check_tracks,
    describe,
    file_kind,
    frame_ranges_manifest,
    grid_of,
    read_columns,
    segment_steps,
    source_names,
    split_ranges,
    to_steps,
    unit_of,
    window_starts,
)

DATASET = "ngsim"
HISTORY = 15
FUTURE = 25
STEPS = HISTORY + FUTURE
FRAME_DT_SECONDS = 0.1
DOWNSAMPLE = 2
DT_SECONDS = FRAME_DT_SECONDS * DOWNSAMPLE
#: Scene extent: vehicles within +-90 ft (longitudinal) of the centre.
HALF_LENGTH_M = 90 * FEET_M
#: Centres picked at one start are at least this far apart (scenes do not overlap).
CENTER_SPACING_M = 2 * HALF_LENGTH_M
#: Distinct Global_Time - 100 * Frame_ID values further apart than this are two periods.
PERIOD_GAP_MS = 60_000
FRACTIONS = (("train", 0.65), ("val", 0.10), ("test", 0.25))
RAW_COLUMNS = [
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X",
    "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding",
    "Following", "Space_Headway", "Time_Headway",
]
#: role -> (NGSIM column, required, integer)
ROLES = {
    "agent_id": ("Vehicle_ID", True, True),
    "frame": ("Frame_ID", True, True),
    "time": ("Global_Time", False, True),
    "x": ("Local_X", True, False),
    "y": ("Local_Y", True, False),
    "v_class": ("v_Class", False, True),
    "lane": ("Lane_ID", False, True),
    "length": ("v_Length", False, False),
}
V_CLASS_TYPES = {1: 4, 2: 1, 3: 2}
AGENT_TYPES = {"1": "auto", "2": "truck", "4": "motorcycle"}
LANE_WIDTH_M = (1.5, 6.0)
LENGTH_M = (2.0, 12.0)
MAX_EXTENT_M = 48.0


@dataclass(frozen=True)
class Options:
    """Everything that changes the prepared output (recorded in the manifest)."""

    units: str = "ft"
    stride_s: float = 5.0

    def check(self) -> None:
        if self.units not in UNIT_FACTORS:
            raise PrepareError(None, f"--units must be ft or m, got {self.units!r}")
        steps = self.stride_s / DT_SECONDS
        if not (math.isfinite(steps) and steps >= 1 - 1e-9 and abs(steps - round(steps)) < 1e-6):
            raise PrepareError(
                None, f"--stride-s must be a positive multiple of {DT_SECONDS} s, got "
                f"{self.stride_s}",
            )

    @property
    def stride_steps(self) -> int:
        return round(self.stride_s / DT_SECONDS)


@dataclass
class _File:
    df: pl.DataFrame  # line + roles, positions in metres
    names: dict[str, str]
    units: str
    units_from: str


def read_file(path: Path, units: str) -> _File:
    """One NGSIM file (raw text or CSV/Parquet with a header), positions in metres."""
    if file_kind(path) == "text":
        cols = [Col(r, RAW_COLUMNS.index(n), req, integer) for r, (n, req, integer)
                in ROLES.items()]
        got = read_columns(path, cols, text_fields=len(RAW_COLUMNS), text_names=RAW_COLUMNS)
    else:
        cols = [Col(r, n, req, integer) for r, (n, req, integer) in ROLES.items()]
        expected = ", ".join(n for n, req, _ in ROLES.values() if req) + " (any capitalisation, "\
            "optional unit suffix like local_x(m))"
        got = read_columns(path, cols, expected=expected)
    declared = {u for u in (unit_of(got.names["x"]), unit_of(got.names["y"])) if u}
    if len(declared) > 1:
        raise PrepareError(path, f"columns {got.names['x']} and {got.names['y']} declare "
                           "different units (expected both m or both ft)", 1)
    unit = declared.pop() if declared else units
    units_from = "header" if unit_of(got.names["x"]) or unit_of(got.names["y"]) else "--units"
    f = UNIT_FACTORS[unit]
    df = got.df.with_columns(pl.col("x") * f, pl.col("y") * f)
    if "length" in df.columns:
        lf = UNIT_FACTORS[unit_of(got.names["length"]) or unit]
        df = df.with_columns(pl.col("length") * lf)
    if "v_class" in df.columns:
        bad = df.filter(~pl.col("v_class").is_in(list(V_CLASS_TYPES)))
        if bad.height:
            r = bad.row(0, named=True)
            raise PrepareError(path, f"{got.names['v_class']} {r['v_class']} is not a vehicle "
                               "class (expected 1 motorcycle, 2 auto or 3 truck)", r["line"])
    return _File(df, got.names, unit, units_from)


def assign_periods(df: pl.DataFrame, base: str) -> pl.DataFrame:
    """Adds ``source``: ``base``, or ``base.pK`` when the file holds several periods."""
    if "time" not in df.columns:
        return df.with_columns(pl.lit(base).alias("source"))
    offset = pl.col("time") - 100 * pl.col("frame")
    offs = df.select(offset.alias("off")).unique().sort("off")
    offs = offs.with_columns(
        (pl.col("off").diff().fill_null(0) > PERIOD_GAP_MS).cum_sum().alias("period")
    )
    n = int(offs["period"].max()) + 1
    names = {k: base if n == 1 else f"{base}.p{k + 1}" for k in range(n)}
    offs = offs.with_columns(
        pl.col("period").replace_strict(names, return_dtype=pl.String).alias("source")
    )
    return df.with_columns(offset.alias("off")).join(
        offs.select("off", "source"), on="off", how="left", maintain_order="left"
    ).drop("off")


def check_units(df: pl.DataFrame, files: Sequence[_File], paths: Sequence[Path]) -> None:
    """Feet read as metres (or the reverse) where the road geometry shows it."""
    for (src,), d in df.group_by("source", maintain_order=True):
        fi = int(d["file"][0])
        f, path = files[fi], paths[fi]
        how = (f"{f.units} from the header ({f.names['x']})" if f.units_from == "header"
               else f"--units {f.units}")
        other = "feet" if f.units == "m" else "metres"
        fix = ("" if f.units_from == "header"
               else f"; pass --units {'ft' if f.units == 'm' else 'm'}")
        widest = d.row(int(d["x"].arg_max()), named=True)
        extent = float(d["x"].max() - d["x"].min())
        if "lane" in d.columns and d["lane"].n_unique() >= 2:
            lanes = d["lane"].n_unique()
            width = extent / lanes
            if not LANE_WIDTH_M[0] <= width <= LANE_WIDTH_M[1]:
                raise PrepareError(
                    path, f"{src}: Local_X spans {extent:.2f} m across {lanes} lanes (Lane_ID), "
                    f"{width:.2f} m per lane (expected {LANE_WIDTH_M[0]}..{LANE_WIDTH_M[1]} m): "
                    f"are the positions in {other}? (units: {how}{fix})", widest["line"],
                )
        elif extent > MAX_EXTENT_M:
            raise PrepareError(
                path, f"{src}: Local_X spans {extent:.1f} m (expected at most {MAX_EXTENT_M:.0f} m"
                f" across a highway): are the positions in feet? (units: {how}{fix})",
                widest["line"],
            )
        if "length" in d.columns:
            med = float(d["length"].median())
            if not LENGTH_M[0] <= med <= LENGTH_M[1]:
                raise PrepareError(
                    path, f"{src}: median v_Length is {med:.2f} m (expected {LENGTH_M[0]}.."
                    f"{LENGTH_M[1]} m): is it in {other}? (units: {how}{fix})",
                    int(d["line"][0]),
                )


def pick_centers(cand: pl.DataFrame) -> pl.DataFrame:
    """Greedy non-overlapping centres per (source, start_frame), from low Local_Y up.

    ``cand``: source, start_frame, agent_id, y, ... A candidate is picked when its y is at
    least CENTER_SPACING_M beyond the last picked centre's (the first one always is).
    """
    cand = cand.sort("source", "start_frame", "y", "agent_id")
    if cand.height == 0:
        return cand
    change = (
        (pl.col("source") != pl.col("source").shift(1))
        | (pl.col("start_frame") != pl.col("start_frame").shift(1))
    ).fill_null(True)
    bounds = np.flatnonzero(cand.select(change.alias("c"))["c"].to_numpy())
    bounds = np.append(bounds, cand.height)
    y = cand["y"].to_numpy()
    keep = np.zeros(cand.height, dtype=bool)
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        i = lo
        while i < hi:
            keep[i] = True
            i = lo + int(np.searchsorted(y[lo:hi], y[i] + CENTER_SPACING_M, side="left"))
    return cand.filter(pl.Series(keep))


def scenes(
    rows: pl.DataFrame, win: pl.DataFrame
) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Centres (scene_id, source, split, start_frame, agent_id, y) and members (scene_id,
    agent_id, center) for the windows ``win`` (source, split, start_frame in steps)."""
    last = HISTORY - 1
    # a run = consecutive steps of one vehicle; a complete future = the run at the last
    # observed step reaches the window's last step
    runs = rows.sort("source", "agent_id", "step").with_columns(
        (pl.col("step") - pl.int_range(pl.len()).over("source", "agent_id")).alias("run")
    ).with_columns(pl.col("step").max().over("source", "agent_id", "run").alias("run_end"))
    at_last = win.with_columns((pl.col("start_frame") + last).alias("step")).join(
        runs.select("source", "step", "agent_id", "y", "run_end"), on=["source", "step"]
    )
    cand = at_last.filter(pl.col("run_end") >= pl.col("start_frame") + STEPS - 1)
    centers = pick_centers(cand).select("source", "split", "start_frame", "agent_id", "y")
    centers = centers.with_row_index("scene_id").with_columns(pl.col("scene_id").cast(pl.Int64))
    members = at_last.join(
        centers.select("source", "start_frame", "scene_id", pl.col("agent_id").alias("c_id"),
                       pl.col("y").alias("c_y")),
        on=["source", "start_frame"],
    ).filter((pl.col("y") - pl.col("c_y")).abs() <= HALF_LENGTH_M).select(
        "scene_id", "agent_id", (pl.col("agent_id") == pl.col("c_id")).alias("center")
    )
    return centers, members


def _utc(ms: int) -> str:
    return datetime.fromtimestamp(ms / 1000, tz=timezone.utc).isoformat(timespec="milliseconds")


def prepare(
    raw: str | Path | Sequence[str | Path],
    out: str | Path,
    opts: Options = Options(),
    progress: bool = True,
    force: bool = False,
) -> dict[str, Any]:
    """Prepare NGSIM files into ``out/ngsim``; returns the manifest (+ ``skipped``)."""
    t0 = time.perf_counter()
    opts.check()
    paths = check_files([raw] if isinstance(raw, (str, Path)) else raw)
    bases = source_names(paths)
    sources = describe(paths)
    fp = output.fingerprint(DATASET, asdict(opts), sources)
    folder = Path(out) / DATASET
    if not force and output.up_to_date(folder, fp):
        return {**output.json_load(folder / output.MANIFEST), "skipped": True}

    with tqdm(total=len(paths) + 1, desc=DATASET, unit="file", disable=not progress) as bar:
        files, parts = [], []
        for i, (path, base) in enumerate(zip(paths, bases, strict=True)):
            f = read_file(path, opts.units)
            files.append(f)
            parts.append(assign_periods(f.df, base).with_columns(
                pl.lit(i, dtype=pl.Int32).alias("file")))
            bar.update(1)
        df = pl.concat(parts, how="diagonal_relaxed")
        check_tracks(df, paths, what="vehicle",
                     hint=" (a Vehicle_ID reused for two overlapping tracks?)")
        check_units(df, files, paths)
        names = df["source"].unique(maintain_order=True).to_list()
        grid = grid_of(df, dict.fromkeys(names, DOWNSAMPLE))
        kept, dropped = to_steps(df, grid)
        agent_type = (pl.col("v_class").replace_strict(V_CLASS_TYPES, return_dtype=pl.Int8)
                      if "v_class" in kept.columns else pl.lit(1, dtype=pl.Int8))
        rows = kept.select(
            "source", "step", "agent_id", agent_type.alias("agent_type"), "x", "y",
            pl.lit(float("nan"), dtype=pl.Float32).alias("heading"),
        )
        ranges = {src: split_ranges(first, last, FRACTIONS)
                  for src, first, last in grid.select("source", "first", "last").iter_rows()}
        win = window_starts(grid, ranges, STEPS, opts.stride_steps)
        centers, members = scenes(rows, win)
        splits: dict[str, pa.Table] = {}
        for s in SPLITS:
            c = centers.filter(pl.col("split") == s)
            m = members.join(c.select("scene_id"), on="scene_id", how="semi")
            splits[s] = segment_steps(rows, c, grid, STEPS, HISTORY, members=m)
        bar.update(1)

    periods = frame_ranges_manifest(grid, ranges)
    stats = df.group_by("source").agg(
        pl.col("file").first(), pl.len().alias("rows"),
        pl.col("agent_id").n_unique().alias("vehicles"),
        *([pl.col("time").min().alias("t0"), pl.col("time").max().alias("t1")]
          if "time" in df.columns else []),
    )
    for r in stats.iter_rows(named=True):
        f = files[r["file"]]
        info = periods[r["source"]]
        info.update({
            "file": sources[r["file"]]["name"], "units": f.units, "units_from": f.units_from,
            "rows": r["rows"], "rows_5hz": r["rows"] - dropped.get(r["source"], 0),
            "vehicles": r["vehicles"],
        })
        if r.get("t0") is not None:
            info["global_time_utc"] = [_utc(r["t0"]), _utc(r["t1"])]
    manifest = {
        "dataset": DATASET,
        "reader": "ngsim",
        "options": asdict(opts),
        "sources": sources,
        "dt_seconds": DT_SECONDS,
        "history": HISTORY,
        "future": FUTURE,
        "frame_dt_seconds": FRAME_DT_SECONDS,
        "downsample": DOWNSAMPLE,
        "center_column": True,
        "scene_half_length_m": HALF_LENGTH_M,
        "center_spacing_m": CENTER_SPACING_M,
        "stride_steps": opts.stride_steps,
        "split_fractions": dict(FRACTIONS),
        "agent_types": AGENT_TYPES,
        "periods": periods,
        "recordings": {s: sorted(centers.filter(pl.col("split") == s)["source"].unique()
                                 .to_list()) for s in SPLITS},
    }
    result = output.write_dataset(folder, splits, manifest, fp)
    return {**result, "skipped": False, "seconds": time.perf_counter() - t0}
