"""On-line input -> the data contract: one scene's observed rows (``Predictor.predict``'s
``history``) read as :class:`~grip_lightning.data.contract.SceneArrays`, with the checks a
prepared scene passed in ``grip prepare`` (types, duplicates, frame rate) made here instead.
Rows the model cannot read as given raise :class:`~grip_lightning.data.errors.HistoryError`.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

import numpy as np
import polars as pl

from grip_lightning.data.contract import AGENT_TYPES, SIZE_COLUMNS, SceneArrays, size_columns
from grip_lightning.data.errors import HistoryError


def scene_arrays(history: Any, steps: int, history_len: int, dt_seconds: float = 0.5,
                 frame_step: int = 1, agent_types: Collection[int] | None = None) -> SceneArrays:
    """One scene's observed rows -> SceneArrays (future steps empty).

    ``history``: a Polars/pandas frame or a dict of arrays with columns ``agent_id``,
    ``frame``, ``x``, ``y`` and optionally ``agent_type`` (default 1), ``heading``
    (radians, for models with a heading input) and ``length`` and ``width`` (metres, for
    models with a size input: each agent's latest row counts). The last
    ``history_len`` frames (by frame id, ``frame_step`` apart) are used; agents seen at the
    last frame come first (they are the ones predicted), then by id.

    An agent missing at some frames (a missed detection, or a whole frame missing) is
    invalid there, as in a prepared scene. Frames that all step by a multiple of
    ``frame_step`` (ids 200, 202, 204 with ``frame_step=1``) are refused: that is another
    frame rate, and read as given every other step would be invalid, so the model would
    see no velocity and predict moving agents standing still. ``agent_types``: the types
    accepted (default ApolloScape's 1..5, which ``grip prepare`` also enforces).
    """
    df = history if isinstance(history, pl.DataFrame) else pl.DataFrame(
        history if isinstance(history, dict) else history.to_dict(orient="list")
        if hasattr(history, "to_dict") else history
    )
    need = {"agent_id", "frame", "x", "y"}
    missing = sorted(need - set(df.columns))
    if missing:
        raise HistoryError(f"history is missing columns {missing} (expected agent_id, frame, "
                           "x, y and optionally agent_type)")
    if df.height == 0:
        raise HistoryError("history has no rows")
    if isinstance(frame_step, bool) or not isinstance(frame_step, (int, np.integer)) \
            or frame_step < 1:
        raise HistoryError(f"frame_step={frame_step!r}: expected an integer >= 1")
    if any(df[c].null_count() for c in ("agent_id", "frame", "agent_type") if c in df.columns):
        return _scene_arrays_polars(df, steps, history_len, dt_seconds, frame_step, agent_types)
    _check_dtypes(df)  # (the Polars reading checks them itself)
    aid, frame = (_numpy(df[c], pl.Int64) for c in ("agent_id", "frame"))
    types = _numpy(df["agent_type"], pl.Int64) if "agent_type" in df.columns else \
        np.ones(df.height, np.int64)
    xy = np.column_stack([_numpy(df[c], pl.Float64) for c in ("x", "y")])
    heading = _numpy(df["heading"], pl.Float64) if "heading" in df.columns else None
    size = _sizes(df)
    if not np.isfinite(xy).all():
        raise HistoryError("history has NaN or infinite positions")
    if heading is not None and not np.isfinite(heading).all():
        raise HistoryError("history has NaN or infinite headings")
    order = np.lexsort((frame, aid))
    a_s, f_s = aid[order], frame[order]
    if ((a_s[1:] == a_s[:-1]) & (f_s[1:] == f_s[:-1])).any():
        raise HistoryError("history lists an agent twice in one frame")
    if agent_types is None:
        agent_types = AGENT_TYPES
    allowed = list(agent_types)
    if len(allowed) <= 16:  # a few types: comparisons are cheaper than np.isin's sort
        ok = np.zeros(len(types), dtype=bool)
        for v in allowed:
            ok |= types == v
    else:
        ok = np.isin(types, allowed)
    bad = np.flatnonzero(~ok)
    if len(bad):
        i = bad[0]
        raise HistoryError(f"agent {aid[i]} at frame {frame[i]} has agent_type {types[i]} "
                           f"(expected one of {sorted(agent_types)})")
    last = int(frame.max())
    first = last - (history_len - 1) * frame_step
    keep = (frame >= first) & ((frame - first) % frame_step == 0)
    kept = order[keep[order]]  # the rows kept, by (id, frame): ids come in runs
    all_types = types
    aid, frame, types, xy = aid[kept], frame[kept], types[kept], xy[kept]
    t = (frame - first) // frame_step
    counts = np.bincount(t, minlength=history_len)
    if not counts.all():  # every step seen: consecutive frames, frame_step apart
        _check_frame_rate(first + frame_step * np.flatnonzero(counts), frame_step)
    first_of_id = np.empty(len(aid), dtype=bool)  # np.unique of sorted ids, 4x cheaper
    first_of_id[0] = True
    np.not_equal(aid[1:], aid[:-1], out=first_of_id[1:])
    uniq, inv = aid[first_of_id], np.cumsum(first_of_id) - 1  # ids in order, each row's
    seen = np.zeros(len(uniq), dtype=bool)
    seen[inv[frame == last]] = True
    by_slot = np.concatenate([np.flatnonzero(seen), np.flatnonzero(~seen)])  # seen first
    slot_of = np.empty(len(uniq), dtype=np.int64)
    slot_of[by_slot] = np.arange(len(uniq))
    rows = slot_of[inv]
    pos = np.zeros((len(uniq), steps, 2), dtype=np.float64)  # world: float64, exact
    valid = np.zeros((len(uniq), steps), dtype=bool)
    pos[rows, t] = xy
    valid[rows, t] = True
    head = None
    if heading is not None:
        head = np.zeros((len(uniq), steps), dtype=np.float32)
        head[rows, t] = heading[kept].astype(np.float32)
    agent_size = None
    if size is not None:  # each agent's latest row: the last of its run, rows by (id, frame)
        last_of_id = np.append(first_of_id[1:], True)
        agent_size = np.zeros((len(uniq), 2), dtype=np.float32)
        agent_size[rows[last_of_id]] = size[kept][last_of_id]
    agent_type = np.empty(len(uniq), dtype=np.int64)
    agent_type[rows] = types
    if (agent_type[rows] != types).any():  # a type that changes: its last row's counts
        last_row = np.full(len(uniq), -1, dtype=np.int64)
        np.maximum.at(last_row, rows, kept)  # the last of each agent's rows, as given
        agent_type = all_types[last_row]
    return SceneArrays(
        pos=pos, valid=valid, agent_type=agent_type,
        agent_id=uniq[by_slot], scored=valid[:, history_len - 1].copy(),
        offsets=np.array([0, len(uniq)], dtype=np.int64), scene_id=np.zeros(1, np.int64),
        start_frame=np.array([first], np.int64), source=["online"], history=history_len,
        dt_seconds=dt_seconds, heading=head, agent_size=agent_size,
    )


def _sizes(df: pl.DataFrame) -> np.ndarray | None:
    """The optional ``length`` and ``width`` columns as (rows, 2) float32 metres (both or
    neither; finite, >= 0), else None."""
    try:
        if not size_columns(df.columns):
            return None
    except ValueError as e:
        raise HistoryError(f"history {e}") from None
    size = np.column_stack([_numpy(df[c], pl.Float64) for c in SIZE_COLUMNS])
    if not (np.isfinite(size) & (size >= 0)).all():
        raise HistoryError("history has NaN, infinite or negative sizes (expected length "
                           "and width in metres >= 0)")
    return size.astype(np.float32)


#: columns read as integers (ids, frame numbers, types) and as numbers (metres, radians)
_INTEGER_COLUMNS = ("agent_id", "frame", "agent_type")
_NUMBER_COLUMNS = ("x", "y", "heading", "length", "width")


def _check_dtypes(df: pl.DataFrame) -> None:
    """``HistoryError`` for a column that is not what it must be: text or booleans where
    numbers belong, a fraction where an id, frame or type belongs (a cast would silently
    truncate 12.7 to frame 12), an id or type missing on a row. O(1) for integer columns,
    so the on-line path pays nothing for well-typed rows."""
    for c in (*_INTEGER_COLUMNS, *_NUMBER_COLUMNS):
        if c not in df.columns:
            continue
        s = df[c]
        if s.dtype == pl.Boolean or not (s.dtype.is_numeric() or s.dtype == pl.Null):
            raise HistoryError(f"history column {c} has type {s.dtype} (expected numbers)")
        if c in _INTEGER_COLUMNS and s.dtype.is_float():
            v = s.drop_nulls().to_numpy()
            frac = v[np.isfinite(v) & (v != np.round(v))] if len(v) else v
            if len(frac) or not np.isfinite(v).all():
                bad = frac[0] if len(frac) else v[~np.isfinite(v)][0]
                raise HistoryError(f"history column {c} holds {bad} (expected whole numbers)")
        if c in ("agent_id", "agent_type") and s.null_count():
            raise HistoryError(f"history column {c} is empty on {s.null_count()} row(s) "
                               "(expected a value on every row)")


def _numpy(s: pl.Series, dtype: Any) -> np.ndarray:
    """``s`` cast (strictly, as ``pl.col(...).cast``) to ``dtype``, as numpy."""
    return (s if s.dtype == dtype else s.cast(dtype)).to_numpy()


def _scene_arrays_polars(df: pl.DataFrame, steps: int, history_len: int, dt_seconds: float,
                         frame_step: int, agent_types: Collection[int] | None) -> SceneArrays:
    """:func:`scene_arrays` in Polars, for ids, frames or types with nulls: it keeps what
    Polars does with them (a row of null frame is dropped; a null id or type is refused)."""
    _check_dtypes(df)
    if "agent_type" not in df.columns:
        df = df.with_columns(pl.lit(1).alias("agent_type"))
    has_heading = "heading" in df.columns
    sized = _sizes(df) is not None  # checks them
    df = df.select(pl.col("agent_id").cast(pl.Int64), pl.col("frame").cast(pl.Int64),
                   pl.col("agent_type").cast(pl.Int64), pl.col("x").cast(pl.Float64),
                   pl.col("y").cast(pl.Float64),
                   *([pl.col("heading").cast(pl.Float64)] if has_heading else []),
                   *([pl.col("length").cast(pl.Float32), pl.col("width").cast(pl.Float32)]
                     if sized else []))
    df = df.filter(pl.col("frame").is_not_null())  # a row without a frame says nothing
    if df.height == 0:
        raise HistoryError("history has no row with a frame")
    if not np.isfinite(df.select("x", "y").to_numpy()).all():
        raise HistoryError("history has NaN or infinite positions")
    if has_heading and not np.isfinite(df["heading"].to_numpy()).all():
        raise HistoryError("history has NaN or infinite headings")
    if df.select(pl.struct("agent_id", "frame").is_duplicated().any()).item():
        raise HistoryError("history lists an agent twice in one frame")
    _check_types(df, agent_types)
    last = int(df["frame"].max())
    first = last - (history_len - 1) * frame_step
    df = df.filter((pl.col("frame") >= first) & ((pl.col("frame") - first) % frame_step == 0))
    _check_frame_rate(df["frame"].to_numpy(), frame_step)
    t = ((df["frame"] - first) // frame_step).to_numpy()
    present = df.filter(pl.col("frame") == last)["agent_id"].to_list()
    ids = sorted(set(df["agent_id"].to_list()), key=lambda i: (i not in present, i))
    slot = {a: k for k, a in enumerate(ids)}
    rows = np.array([slot[a] for a in df["agent_id"].to_list()], dtype=np.int64)
    pos = np.zeros((len(ids), steps, 2), dtype=np.float64)  # world: float64, exact
    valid = np.zeros((len(ids), steps), dtype=bool)
    pos[rows, t] = df.select("x", "y").to_numpy().astype(np.float64)
    valid[rows, t] = True
    heading = None
    if has_heading:
        heading = np.zeros((len(ids), steps), dtype=np.float32)
        heading[rows, t] = df["heading"].to_numpy().astype(np.float32)
    types = dict(zip(df["agent_id"].to_list(), df["agent_type"].to_list(), strict=True))
    agent_size = None
    if sized:  # each agent's latest row
        latest = df.sort("frame").group_by("agent_id").last()
        by_id = dict(zip(latest["agent_id"].to_list(),
                         latest.select("length", "width").to_numpy(), strict=True))
        agent_size = np.array([by_id[a] for a in ids], dtype=np.float32).reshape(-1, 2)
    return SceneArrays(
        pos=pos, valid=valid, agent_type=np.array([types[a] for a in ids], dtype=np.int64),
        agent_id=np.array(ids, dtype=np.int64), scored=valid[:, history_len - 1].copy(),
        offsets=np.array([0, len(ids)], dtype=np.int64), scene_id=np.zeros(1, np.int64),
        start_frame=np.array([first], np.int64), source=["online"], history=history_len,
        dt_seconds=dt_seconds, heading=heading, agent_size=agent_size,
    )


def _check_types(df: pl.DataFrame, agent_types: Collection[int] | None) -> None:
    if agent_types is None:
        agent_types = AGENT_TYPES
    bad = df.filter(~pl.col("agent_type").is_in(list(agent_types)))
    if bad.height:
        r = bad.row(0, named=True)
        raise HistoryError(f"agent {r['agent_id']} at frame {r['frame']} has agent_type "
                           f"{r['agent_type']} (expected one of {sorted(agent_types)})")


def _check_frame_rate(frames: np.ndarray, frame_step: int) -> None:
    """Refuse frame ids that all step by k * frame_step, k > 1 (see :func:`scene_arrays`);
    a gap among consecutive frames leaves the greatest common step at frame_step."""
    seen = np.unique(frames)
    if len(seen) < 2:
        return
    step = int(np.gcd.reduce(np.diff(seen)))
    if step != frame_step:
        shown = ", ".join(str(f) for f in seen[-4:])
        raise HistoryError(
            f"history frames step by {step} (frames {shown}) but frame_step is {frame_step}: "
            f"expected one row per agent every {frame_step} frame id(s); rows at another "
            f"frame rate would read as missed steps (pass frame_step={step} only if the ids "
            "advance that much per model time step)")
