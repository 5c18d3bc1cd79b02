"""NGSIM I-80 / US-101 (highway, 10 Hz) -> Parquet scenes, with the paper's highway protocol.

Inputs (any number of files, each optionally gz-compressed):

- raw NGSIM text as published: whitespace separated, no header, 18 columns ``Vehicle_ID
  Frame_ID Total_Frames Global_Time Local_X Local_Y Global_X Global_Y v_Length v_Width v_Class
  v_Vel v_Acc Lane_ID Preceding Following Space_Headway Time_Headway``, in feet;
- a CSV export (``*.csv``, ``*.csv.gz``) with a header row: column names in any
  capitalisation, with an optional unit suffix (``local_x(m)``); Vehicle_ID, Frame_ID, Local_X
  and Local_Y are required, Global_Time, v_Class, Lane_ID, v_Length and v_Width are used when
  present (``*.parquet`` with such columns reads the same way).

Units (1 ft = 0.3048 m exactly; everything becomes metres once, after the checks): a ``(m)`` /
``(ft)`` suffix on Local_X / Local_Y says the unit; else ``units`` (``--units``) does; else raw
18-column text is feet (the format is defined in feet). A header without a unit suffix and no
``--units`` is not guessed: it is read as feet (NGSIM's unit) only when the plausibility checks
below show feet, and is an error otherwise (data that look like metres: pass ``--units m``;
nothing to check: pass ``--units``). Because a 0.3048 scale error goes through everything else
silently, each period is checked against road geometry in both readings, and a unit it does not
fit is an error saying which one it looks like: a lane width (Local_X extent / number of
distinct Lane_ID, when there are >= 2) outside 1.5..6 m; the lane spacing of Local_X (the
period, 2.7..4.6 m, on which lateral positions cluster, as vehicles drive at lane centres;
:func:`lane_spacing`); without Lane_ID, a Local_X extent over 48 m (8 lanes of 6 m); a median
v_Length outside 2..12 m; a median v_Width outside 1.2..3 m (v_Length / v_Width with their own
unit suffix are checked in that unit).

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

Labels (the optional ``lane``, ``lat_maneuver`` and ``lon_maneuver`` contract columns, for
Deo & Trivedi's maneuver-based models). Lane, per row: Lane_ID where the period has it (1 =
leftmost; a value outside 1..127 or blank is -1, unknown); else from Local_X (measured from
the road's left edge) in 12 ft lanes, lane = floor(x / 12 ft) + 1, when the period's lane grid
(:func:`lane_grid`, the measure of the unit check) agrees with it; where the measured grid's
spacing differs from 12 ft by more than 2 % or its lane boundaries are offset from multiples
of 12 ft by more than a tenth of a lane, the measured grid is used instead (boundaries half a
spacing from the measured lane centres, the first one nearest x = 0), and where no grid shows
(concentration < 0.4 or under 2 lanes) the 12 ft rule is kept; a position left of the first
boundary is lane 1. The rule used is in the manifest (``periods.<source>.lanes``).
Maneuvers, per agent, at its last observed step of the window, from its lanes and Local_Y
within the window (:func:`grip_lightning.data.contract.maneuver_labels`): lateral 0 keep,
1 left, 2 right lane change (the lane 4 s later / earlier); longitudinal 0 normal, 1 braking
(mean speed over the next 5 s < 0.8 x that over the last 3 s); -1 unknown.
"""

from __future__ import annotations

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

from grip_lightning.data.contract import maneuver_labels
from grip_lightning.prep import output
from grip_lightning.prep.columns import (
    FEET_M,
    UNIT_FACTORS,
    Col,
    check_files,
    describe,
    file_kind,
    read_columns,
    source_names,
    unit_of,
)
from grip_lightning.prep.errors import PrepareError
from grip_lightning.prep.options import NgsimOptions as Options
from grip_lightning.prep.scenes import LABELS, with_labels
from grip_lightning.prep.tracks import (
    SPLITS,
    check_tracks,
    frame_ranges_manifest,
    grid_of,
    segment_steps,
    split_ranges,
    to_steps,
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
    "width": ("v_Width", False, False),
}
V_CLASS_TYPES = {1: 4, 2: 1, 3: 2}
AGENT_TYPES = {"1": "auto", "2": "truck", "4": "motorcycle"}
LANE_WIDTH_M = (1.5, 6.0)
#: Lane centre spacing: 12 ft = 3.66 m lanes in the US, 3..3.75 m elsewhere.
LANE_SPACING_M = (2.7, 4.6)
LENGTH_M = (2.0, 12.0)
WIDTH_M = (1.2, 3.0)
MAX_EXTENT_M = 48.0
#: NGSIM's lane width (the lane rule without Lane_ID): 12 ft.
LANE_M = 12 * FEET_M
#: A measured lane grid counts when Local_X concentrates this much on >= 2 lanes.
GRID_CONCENTRATION = 0.4
#: ... and replaces the 12 ft rule when its spacing is off by more than this fraction, or its
#: first boundary is further than this many lanes from x = 0.
GRID_SPACING_TOL = 0.02
GRID_OFFSET_TOL = 0.1
LANE_ID_MAX = 127
UNIT_WORDS = {"m": "metres", "ft": "feet"}


@dataclass
class _File:
    df: pl.DataFrame  # line + roles, in the file's units
    names: dict[str, str]
    declared: str | None  # the unit suffix of Local_X / Local_Y, if any
    kind: str  # "text", "csv" or "parquet"
    units: str | None = None  # resolved by check_units
    units_from: str = ""


def read_file(path: Path) -> _File:
    """One NGSIM file (raw text or CSV/Parquet with a header), values in the file's units."""
    kind = file_kind(path)
    if kind == "text":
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
    df = got.df
    if "v_class" in df.columns:
        bad = df.filter(~pl.col("v_class").is_in(list(V_CLASS_TYPES)))
        if bad.height:
            r = bad.row(0, named=True)
            raise PrepareError(path, f"{got.names['v_class']} {r['v_class']} is not a vehicle "
                               "class (expected 1 motorcycle, 2 auto or 3 truck)", r["line"])
    return _File(df, got.names, declared.pop() if declared else None, kind)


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


def lane_spacing(x: np.ndarray, lo: float, hi: float) -> tuple[float, float, int]:
    """(concentration, period, lanes): how tightly ``x`` clusters on a grid of lane centres
    with a spacing in ``lo..hi`` (the best one), and how many grid lanes hold >= 2 % of it.

    Concentration is |mean exp(2 pi i x / period)|: near 1 when the lateral positions sit on
    lane centres that far apart, near 0 when that spacing means nothing. Computed on a
    histogram (bins of lo / 256, a negligible phase error) so it costs little on any file.
    """
    r, period, _, lanes = lane_grid(x, lo, hi)
    return r, period, lanes


def lane_grid(x: np.ndarray, lo: float, hi: float) -> tuple[float, float, float, int]:
    """(concentration, period, centre, lanes) of :func:`lane_spacing`, plus where the grid
    lies: ``centre`` is a lane centre, in x's coordinates, in ``[0, period)``."""
    x0 = float(x.min())
    x = x - x0
    extent = float(x.max())
    if extent <= 0 or extent > 60 * hi:  # one position, or far wider than any road
        return 0.0, lo, x0 % lo, 1
    width = lo / 256
    counts = np.bincount(np.floor(x / width).astype(np.int64))
    where = np.flatnonzero(counts)
    centres, weights = (where + 0.5) * width, counts[where] / len(x)
    n = int(np.clip((hi - lo) * 16 * extent / lo**2, 32, 4096))
    periods = np.linspace(lo, hi, n + 1)
    z = np.exp(2j * np.pi * centres[None, :] / periods[:, None]) @ weights
    k = int(np.abs(z).argmax())
    period = float(periods[k])
    phase = float(np.angle(z[k])) / (2 * np.pi) * period  # a lane centre, shifted x
    lane = np.round((centres - phase) / period)
    share = np.bincount((lane - lane.min()).astype(np.int64), weights=weights)
    return float(abs(z[k])), period, (phase + x0) % period, int((share >= 0.02).sum())


def lane_rule(x: np.ndarray) -> dict[str, Any]:
    """How Local_X (metres) becomes a lane index: ``width_m`` and ``first_boundary_m``
    (lane = floor((x - first_boundary_m) / width_m) + 1, at least 1) and why (``rule``)."""
    r, period, centre, lanes = lane_grid(x, *LANE_SPACING_M)
    info: dict[str, Any] = {"from": "Local_X", "concentration": round(r, 3)}
    nominal = {"rule": "12 ft", "width_m": LANE_M, "first_boundary_m": 0.0}
    if r < GRID_CONCENTRATION or lanes < 2:
        return {**info, **nominal, "rule": "12 ft (no lane grid measured)"}
    first = (centre - period / 2) % period
    if first > period / 2:
        first -= period
    info.update(measured_spacing_m=round(period, 4), measured_first_boundary_m=round(first, 4))
    if abs(period - LANE_M) <= GRID_SPACING_TOL * LANE_M and abs(first) <= GRID_OFFSET_TOL * LANE_M:
        return {**info, **nominal}
    return {**info, "rule": "measured grid", "width_m": period, "first_boundary_m": first}


def assign_lanes(df: pl.DataFrame) -> tuple[pl.DataFrame, dict[str, dict[str, Any]]]:
    """``lane`` (Int16, -1 unknown) for every row (x in metres), and each source's rule.

    Lane_ID where the source has any (a value outside 1..127 or blank: -1), else Local_X by
    :func:`lane_rule`.
    """
    rules: dict[str, dict[str, Any]] = {}
    width: dict[str, float] = {}
    first: dict[str, float] = {}
    for (src,), d in df.group_by("source", maintain_order=True):
        src = str(src)
        if "lane" in d.columns and d["lane"].null_count() < d.height:
            ok = d["lane"].is_between(1, LANE_ID_MAX)
            rules[src] = {"from": "Lane_ID", "unknown_rows": int((~ok).fill_null(True).sum())}
            width[src], first[src] = 1.0, 0.0  # unused
        else:
            rules[src] = lane_rule(d["x"].to_numpy())
            width[src], first[src] = rules[src]["width_m"], rules[src]["first_boundary_m"]
    by_x = ((pl.col("x") - pl.col("source").replace_strict(first, return_dtype=pl.Float64))
            / pl.col("source").replace_strict(width, return_dtype=pl.Float64)).floor() + 1
    by_x = by_x.clip(1, LANE_ID_MAX).cast(pl.Int16)
    from_id = [s for s, r in rules.items() if r["from"] == "Lane_ID"]
    if from_id:
        by_id = pl.when(pl.col("lane").is_between(1, LANE_ID_MAX)).then(pl.col("lane")) \
            .otherwise(-1).cast(pl.Int16)
        lane = pl.when(pl.col("source").is_in(from_id)).then(by_id).otherwise(by_x)
    else:
        lane = by_x
    for r in rules.values():
        if r["from"] == "Local_X":
            r["width_m"], r["first_boundary_m"] = (round(r["width_m"], 4),
                                                   round(r["first_boundary_m"], 4))
    return df.with_columns(lane.alias("lane")), rules


def labels(table: pa.Table, centers: pl.DataFrame, rows: pl.DataFrame) -> pa.Table:
    """``table`` (one split) with the lane and maneuver columns: lanes looked up in ``rows``
    (source, step, agent_id, lane) at the valid steps, maneuvers from them and y."""
    n = table.num_rows
    valid = _steps(table, "valid", bool)
    y = _steps(table, "y", np.float64)
    i, t = np.nonzero(valid)
    look = pl.DataFrame({
        "scene_id": table.column("scene_id").to_numpy()[i],
        "agent_id": table.column("agent_id").to_numpy()[i], "t": t.astype(np.int64),
    }).join(centers.select("scene_id", "source", "start_frame"), on="scene_id", how="left",
            maintain_order="left").with_columns(
        (pl.col("start_frame") + pl.col("t")).alias("step")
    ).join(rows.select("source", "step", "agent_id", "lane"), on=["source", "step", "agent_id"],
           how="left", maintain_order="left")
    lane = np.full((n, STEPS), -1, dtype=np.int16)
    lane[i, t] = look["lane"].fill_null(-1).to_numpy()
    lat, lon = maneuver_labels(lane, y, valid, HISTORY, DT_SECONDS)
    return with_labels(table, lane, lat, lon)


def _steps(table: pa.Table, name: str, dtype: type) -> np.ndarray:
    col = table.column(name).combine_chunks()
    flat = col.values.to_numpy(zero_copy_only=False).astype(dtype)
    return flat.reshape(len(col), col.type.list_size)


@dataclass(frozen=True)
class _Evidence:
    """One plausibility measure of a period: the position units it fits, why, and where."""

    fits: frozenset[str]
    text: str
    line: int


def _readings(value: float, lo: float, hi: float, what: str) -> tuple[frozenset[str], str]:
    """Which units put ``value`` (file units) in lo..hi metres, and both readings in words."""
    fits = frozenset(u for u, f in UNIT_FACTORS.items() if lo <= value * f <= hi)
    return fits, (f"{value:.2f} m {what} if metres, {value * FEET_M:.2f} m if feet "
                  f"(expected {lo}..{hi} m)")


def _evidence(d: pl.DataFrame, f: _File, path: Path, src: str) -> list[_Evidence]:
    """The unit checks one period (rows ``d`` in file units) allows, in reporting order.

    v_Length / v_Width with their own unit suffix are checked here (an error at once)
    rather than returned: they say nothing about the positions' unit.
    """
    out = []
    widest = int(d.row(int(d["x"].arg_max()), named=True)["line"])
    first = int(d["line"][0])
    extent = float(d["x"].max() - d["x"].min())
    # several files may differ in their columns: a role all null here is absent here
    present = {r for r in ("lane", "length", "width") if r in d.columns
               and d[r].null_count() < d.height}
    lanes = d["lane"].drop_nulls().n_unique() if "lane" in present else 0
    if lanes >= 2:
        fits, text = _readings(extent / lanes, *LANE_WIDTH_M, "per lane")
        out.append(_Evidence(fits, f"Local_X spans {extent:.2f} across {lanes} lanes "
                             f"(Lane_ID): {text}", widest))
    if d["agent_id"].n_unique() >= 10:
        x = d["x"].to_numpy()
        lo, hi = LANE_SPACING_M
        r_m, p_m, n_m = lane_spacing(x, lo, hi)
        r_ft, p_ft, n_ft = lane_spacing(x, lo / FEET_M, hi / FEET_M)
        # a metre grid read in feet shows as its 3rd..5th multiple (weak unless few lanes are
        # used); a feet grid read in metres as its 3rd / 4th harmonic (never stronger)
        spacing = None
        if r_m >= 0.4 and r_ft <= 0.5 * r_m and n_m >= 3:
            spacing = p_m
        elif r_ft >= 0.4 and r_m <= 1.1 * r_ft and n_ft >= 3:
            spacing = p_ft
        if spacing is not None:
            fits, text = _readings(spacing, lo, hi, "lanes")
            out.append(_Evidence(fits, f"Local_X clusters on lane centres {spacing:.2f} apart: "
                                 f"{text}", first))
    if "lane" not in present:
        fits = frozenset(u for u, k in UNIT_FACTORS.items() if extent * k <= MAX_EXTENT_M)
        out.append(_Evidence(fits, f"Local_X spans {extent:.1f}: {extent:.1f} m if metres, "
                             f"{extent * FEET_M:.1f} m if feet (expected at most "
                             f"{MAX_EXTENT_M:.0f} m across a highway)", widest))
    for role, (lo, hi) in (("length", LENGTH_M), ("width", WIDTH_M)):
        if role not in present:
            continue
        name = f.names[role]
        med = float(d[role].drop_nulls().median())
        own = unit_of(name)
        fits, text = _readings(med, lo, hi, "long" if role == "length" else "wide")
        if own is None:
            out.append(_Evidence(fits, f"median {name} is {text}", first))
        elif own not in fits:
            other = "ft" if own == "m" else "m"
            raise PrepareError(
                path, f"{src}: median {name} is {med * UNIT_FACTORS[own]:.2f} m (expected "
                f"{lo}..{hi} m): is it in {UNIT_WORDS[other]}? (the header says {own})", first,
            )
    return out


def _common(found: Sequence[tuple[str, _Evidence]]) -> frozenset[str]:
    """The units every check fits."""
    return frozenset(UNIT_FACTORS).intersection(*(ev.fits for _, ev in found))


def check_units(df: pl.DataFrame, files: Sequence[_File], paths: Sequence[Path]) -> None:
    """Sets each file's ``units`` / ``units_from``, or stops where the data contradict them.

    Why: metres read as feet (or the reverse) give plausible-looking but wrong scenes (0.3048
    times the distances, a different set of centres), so the unit is checked against the road
    geometry in both readings, and never guessed without such evidence.
    """
    evidence: dict[int, list[tuple[str, _Evidence]]] = {i: [] for i in range(len(files))}
    for (src,), d in df.group_by("source", maintain_order=True):
        fi = int(d["file"][0])
        evidence[fi] += [(str(src), e) for e in _evidence(d, files[fi], paths[fi], str(src))]
    for fi, f in enumerate(files):
        path, found = paths[fi], evidence[fi]
        xy = f"{f.names['x']}/{f.names['y']}"
        if f.declared is not None:
            f.units, f.units_from = f.declared, "header"
            how = f"{f.declared} from the header ({f.names['x']})"
        elif f.units is not None:
            f.units_from, how = "--units", f"--units {f.units}"
        elif f.kind == "text":
            f.units, f.units_from = "ft", "format"
            how = "ft, as the raw NGSIM text format defines"
        else:
            fits = _common(found)
            if fits == {"ft"}:
                f.units, f.units_from = "ft", "checks"
                continue
            if "ft" in fits:  # nothing tells feet from metres
                raise PrepareError(
                    path, f"the header gives no unit for {xy} and nothing in the data tells "
                    "feet from metres (no Lane_ID, v_Length or v_Width, too few vehicles or "
                    "lanes for the lane spacing); expected a unit suffix like local_x(m), or "
                    "pass --units ft or --units m", 1,
                )
            src, e = next((s, e) for s, e in found if "ft" not in e.fits)
            looks = ("the data look like metres, not NGSIM's feet" if "m" in fits else
                     "the data fit neither feet nor metres")
            raise PrepareError(
                path, f"the header gives no unit for {xy} and {looks} ({src}: {e.text}); pass "
                "--units m if they are metres (or name the columns like local_x(m))", 1,
            )
        assert f.units is not None
        bad = next(((s, e) for s, e in found if f.units not in e.fits), None)
        if bad is None:
            continue
        src, e = bad
        other = "ft" if f.units == "m" else "m"
        fix = "" if f.units_from == "header" else f"; pass --units {other}"
        if other in _common(found):
            looks = f"the positions look like {UNIT_WORDS[other]}, not {UNIT_WORDS[f.units]}"
        elif other in e.fits:  # other checks rule the other unit out: this column differs
            looks = (f"this looks like {UNIT_WORDS[other]} but other checks rule "
                     f"{UNIT_WORDS[other]} out (columns in mixed units?)")
            fix = ""
        else:
            looks = "this fits neither feet nor metres"
        raise PrepareError(path, f"{src}: {e.text}: {looks} (units: {how}{fix})", e.line)


def to_metres(df: pl.DataFrame, files: Sequence[_File]) -> pl.DataFrame:
    """x, y (and v_Length / v_Width) in metres, each file by its resolved unit."""
    def factor(role: str) -> pl.Expr:
        per_file = {}
        for i, f in enumerate(files):
            assert f.units is not None
            own = unit_of(f.names[role]) if role in f.names else None
            per_file[i] = UNIT_FACTORS[own or f.units]
        return pl.col("file").replace_strict(per_file, return_dtype=pl.Float64)

    roles = [r for r in ("x", "y", "length", "width") if r in df.columns]
    return df.with_columns(pl.col(r) * factor(r) for r in roles)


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
    paths = check_files([raw] if isinstance(raw, (str, Path)) else raw)
    folder = output.target(out, DATASET, files=paths)  # before any work (see output.py)
    bases = source_names(paths)
    sources = describe(paths)
    fp = output.fingerprint(DATASET, asdict(opts), sources)
    done = output.existing(folder, fp, force)
    if done is not None:
        return done

    with tqdm(total=len(paths) + 1, desc=DATASET, unit="file", disable=not progress) as bar:
        files, parts = [], []
        for i, (path, base) in enumerate(zip(paths, bases, strict=True)):
            f = read_file(path)
            f.units = opts.units
            files.append(f)
            parts.append(assign_periods(f.df, base).with_columns(
                pl.lit(i, dtype=pl.Int32).alias("file")))
            bar.update(1)
        df = pl.concat(parts, how="diagonal_relaxed")
        check_tracks(df, paths, what="vehicle",
                     hint=" (a Vehicle_ID reused for two overlapping tracks?)")
        check_units(df, files, paths)
        df = to_metres(df, files)
        df, lane_rules = assign_lanes(df)
        names = df["source"].unique(maintain_order=True).to_list()
        grid = grid_of(df, dict.fromkeys(names, DOWNSAMPLE))
        kept, dropped = to_steps(df, grid)
        agent_type = (pl.col("v_class").replace_strict(V_CLASS_TYPES, return_dtype=pl.Int8)
                      if "v_class" in kept.columns else pl.lit(1, dtype=pl.Int8))
        rows = kept.select(
            "source", "step", "agent_id", agent_type.alias("agent_type"), "x", "y",
            pl.lit(float("nan"), dtype=pl.Float32).alias("heading"), "lane",
        )
        ranges = {src: split_ranges(first, last, FRACTIONS)
                  for src, first, last in grid.select("source", "first", "last").iter_rows()}
        win = window_starts(grid, ranges, STEPS, opts.stride_steps)
        centers, members = scenes(rows, win)
        splits: dict[str, pa.Table] = {}
        for s in SPLITS:
            c = centers.filter(pl.col("split") == s)
            m = members.join(c.select("scene_id"), on="scene_id", how="semi")
            splits[s] = labels(segment_steps(rows, c, grid, STEPS, HISTORY, members=m), c,
                               rows)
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
            "vehicles": r["vehicles"], "lanes": lane_rules[r["source"]],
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
        "labels": list(LABELS),
        "periods": periods,
        "recordings": {s: sorted(centers.filter(pl.col("split") == s)["source"].unique()
                                 .to_list()) for s in SPLITS},
    }
    result = output.write_dataset(folder, splits, manifest, fp)
    return {**result, "skipped": False, "seconds": time.perf_counter() - t0}
