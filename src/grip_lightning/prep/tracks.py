"""Tracks on a time grid, split ranges and windows: the scene steps every table reader shares.

Once :mod:`grip_lightning.prep.columns` has read a table's frame, agent and position columns,
``grip prepare table`` and ``grip prepare ngsim`` turn them into scenes the same way, apart
from how they pick a scene's agents: :func:`check_tracks` (one row per agent and frame,
frames increasing), :func:`infer_frame_step` / :func:`grid_of` / :func:`to_steps` (frame ids
-> time steps), :func:`resample` (another time step, by linear interpolation),
:func:`split_ranges` / :func:`window_starts` (each split's frame range and the windows inside
it), :func:`segment_steps` (:func:`grip_lightning.prep.scenes.segment` on time steps, storing
original frame ids) and :func:`check_speeds` (units or ``dt`` that make tracks implausibly
fast). This module holds them so that neither reader owns the other's helpers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa

from grip_lightning.prep.errors import PrepareError
from grip_lightning.prep.scenes import segment

SPLITS = ("train", "val", "test")


# ------------------------------------------------------------------ track checks
#: The median speed (m/s) of a table's moving steps above which its units or ``--dt`` must
#: be wrong: 250 km/h, past any road user's typical speed (a table in mm read as metres
#: moves pedestrians at ~1400 m/s, one in cm at ~140).
MAX_MEDIAN_SPEED = 70.0


def check_speeds(rows: pl.DataFrame, step_s: float, paths: Sequence[Path],
                 names: Sequence[str], units: str, dt: float) -> None:
    """Refuse a table whose tracks move implausibly fast for the declared units and dt.

    ``rows``: source, agent_id, step, x, y in metres (after the unit factor); ``step_s``:
    the seconds per ``step`` (``--resample_dt`` once resampled, else ``dt``, the file's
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
                               "several, to infer the frame step; or pass --frame_step)")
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
                "frame step; pass --frame_step to downsample)", r["line"],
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
