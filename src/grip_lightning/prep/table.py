"""Any trajectory table -> Parquet scenes: ``grip prepare table``.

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

The shared steps live in :mod:`grip_lightning.prep.columns` (reading files, header names,
units, source names) and :mod:`grip_lightning.prep.tracks` (track checks, the time grid,
resampling, split ranges, windows, :func:`~grip_lightning.prep.tracks.segment_steps`), which
:mod:`grip_lightning.prep.ngsim` uses too; this module is ``grip prepare table`` itself: its
options, the split plan, and :func:`prepare`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import polars as pl
from tqdm import tqdm

from grip_lightning.prep import output
from grip_lightning.prep.columns import (
    Col,
    Columns,
    check_files,
    describe,
    read_columns,
    source_names,
    unit_factor,
    unit_of,
)
from grip_lightning.prep.errors import PrepareError
from grip_lightning.prep.options import TableOptions as Options
from grip_lightning.prep.tracks import (
    SPLITS,
    check_speeds,
    check_tracks,
    frame_ranges_manifest,
    grid_of,
    infer_frame_step,
    present_at,
    resample,
    segment_steps,
    split_ranges,
    to_steps,
    window_starts,
)


# ------------------------------------------------------------------ grip prepare table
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
            None, f"--test_source {opts.test_source!r} is not one of the sources {list(names)}"
        )
    if len(names) < 2:
        raise PrepareError(None, "--split leave-one-out needs at least two sources")
    rest = [("train", 1.0 - opts.val_frac), ("val", opts.val_frac)]
    return {n: [("test", 1.0)] if n == opts.test_source else rest for n in names}


def read_table(path: Path, opts: Options) -> Columns:
    cols = [
        Col("frame", opts.frame, integer=True),
        Col("agent_id", opts.agent, integer=True, flag="--agent"),
        Col("x", opts.x),
        Col("y", opts.y),
    ]
    if opts.type is not None:
        cols.append(Col("agent_type", opts.type, integer=True, flag="--type"))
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
