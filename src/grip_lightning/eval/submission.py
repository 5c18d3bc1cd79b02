"""ApolloScape text files: submissions, ground truth and scored-object lists.

Formats (the official rule, see docs/evaluation.md):

* submission / ground truth: one line per (frame, object), ``frame_id object_id object_type
  x y``, world metres. The lines of one frame are together; frames come in sequence order,
  each sequence's future frames (last observed + 1..F) in turn. The k-th frame of a
  submission is scored against the k-th frame of the ground truth, as the official scorer
  does, so sequence s is frames s·F .. s·F+F-1 of the file. Ground-truth files may carry the
  raw data's extra columns (z, size, heading), which are ignored.
* scored objects: one line per sequence, the ids of the objects scored in it.

All writes go to a temporary file in the target folder and are renamed into place, so an
earlier good file survives any failure.
"""

from __future__ import annotations

import math
import re
from array import array
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from grip_lightning.data.contract import ContractError, SceneArrays
from grip_lightning.prep.errors import PrepareError, need_file
from grip_lightning.util.atomic import atomic_write

FRAME_COLUMNS = ["frame_id", "object_id", "object_type", "x", "y"]
INT_COLUMNS = ("frame_id", "object_id", "object_type")
FLOAT_DECIMALS = 4  # 0.1 mm: far below any error worth reporting


def write_frames(rows: pl.DataFrame, path: str | Path) -> Path:
    """Write ``frame_id object_id object_type x y`` lines in the order of ``rows``."""
    out = rows.select(
        pl.col("frame_id").cast(pl.Int64), pl.col("object_id").cast(pl.Int64),
        pl.col("object_type").cast(pl.Int64), pl.col("x").round(FLOAT_DECIMALS),
        pl.col("y").round(FLOAT_DECIMALS),
    )
    return atomic_write(path, lambda tmp: out.write_csv(
        tmp, separator=" ", include_header=False, float_precision=FLOAT_DECIMALS
    ))


def write_submission(predictions: pl.DataFrame, path: str | Path) -> Path:
    """Predictions (``Predictor.predict_split`` rows) as an official submission file."""
    return write_frames(
        predictions.rename({"agent_id": "object_id", "agent_type": "object_type"}), path
    )


def ground_truth_rows(arrays: SceneArrays) -> tuple[pl.DataFrame, list[np.ndarray]]:
    """A split's future as submission-ordered rows, plus each sequence's scored ids.

    Every agent seen at a future step is written (as the official ground truth lists every
    object of a frame); which of them count comes from the scored lists.
    """
    h, f = arrays.history, arrays.steps - arrays.history
    if f <= 0:
        raise ContractError("split has no future steps to export")
    scene_of = np.repeat(np.arange(arrays.num_scenes), arrays.sizes)
    fut = arrays.valid[:, h:]
    empty = ~np.logical_or.reduceat(fut, arrays.offsets[:-1], axis=0) if len(fut) else fut
    if empty.any():
        s, t = np.argwhere(empty)[0]
        raise ContractError(
            f"scene {arrays.scene_id[s]} has no object at future step {t + 1}: the text "
            "format cannot represent an empty frame (this split has no ground truth?)"
        )
    first = arrays.start_frame + h
    last = first + f - 1
    clash = np.flatnonzero(last[:-1] == first[1:])
    if len(clash):
        s = clash[0]
        raise ContractError(
            f"scenes {arrays.scene_id[s]} and {arrays.scene_id[s + 1]} meet at frame "
            f"{last[s]}: in the text format their frames would merge into one"
        )
    agent, step = np.nonzero(fut)
    scene = scene_of[agent]
    order = np.lexsort((agent, step, scene))  # scene -> step -> slot (agents are slot-ordered)
    agent, step, scene = agent[order], step[order], scene[order]
    rows = pl.DataFrame({
        "frame_id": first[scene] + step,
        "object_id": arrays.agent_id[agent],
        "object_type": arrays.agent_type[agent],
        "x": arrays.pos[agent, h + step, 0].astype(np.float64),
        "y": arrays.pos[agent, h + step, 1].astype(np.float64),
    })
    scored = [
        arrays.agent_id[lo:hi][arrays.scored[lo:hi]]
        for lo, hi in zip(arrays.offsets[:-1], arrays.offsets[1:], strict=True)
    ]
    return rows, scored


def write_objects(scored: list[np.ndarray], path: str | Path) -> Path:
    text = "".join(" ".join(str(int(i)) for i in ids) + "\n" for ids in scored)
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def export_ground_truth(arrays: SceneArrays, out_dir: str | Path, prefix: str) -> tuple[Path, Path]:
    """Write ``{prefix}_gt.txt`` and ``{prefix}_objects.txt`` into ``out_dir``."""
    rows, scored = ground_truth_rows(arrays)
    out_dir = Path(out_dir)
    gt = write_frames(rows, out_dir / f"{prefix}_gt.txt")
    objects = write_objects(scored, out_dir / f"{prefix}_objects.txt")
    return gt, objects


# -- reading --------------------------------------------------------------------------------
#: Longest line a reader takes (a real line is < 100 bytes): garbage without newlines is
#: reported at its first line instead of being read whole.
MAX_LINE_BYTES = 4096
MAX_OBJECTS_LINE_BYTES = 1 << 20  # one sequence's ids: thousands of objects still fit
INT_LIMIT = 2.0**53  # ids and frames beyond this lose digits as float64: garbage, not ids
_OBJECT_ID = re.compile(r"[+-]?[0-9]+")


@dataclass
class FrameFile:
    """A frames file read back: rows with ``line`` and ``run`` (the k-th frame of the file)."""

    path: Path
    rows: pl.DataFrame  # line, frame_id, object_id, object_type, x, y, run
    run_frame: np.ndarray  # (num_frames,) frame id of each run
    run_line: np.ndarray  # (num_frames,) first line of each run

    @property
    def num_frames(self) -> int:
        return len(self.run_frame)

    def frame_ids(self) -> np.ndarray:
        """Frame id of each run, (num_frames,)."""
        return self.run_frame

    def first_line_of_run(self, run: int) -> int:
        return int(self.run_line[run])


#: ``check_frame(k, frame_id)``: why the k-th frame of a file may not carry ``frame_id``
#: (an error message), or None when it may.
FrameCheck = Callable[[int, int], str | None]


class _Frames:
    """Collects rows in file order and applies the per-line checks as each line arrives.

    So the first offending line is the one reported, whatever check it fails, and a bad
    early line stops the read before the rest of the file is looked at.
    """

    def __init__(self, path: Path, check_frame: FrameCheck | None) -> None:
        self.path, self.check_frame = path, check_frame

    def read(self, records: Iterable[tuple[int, int, int, int, float, float]]) -> FrameFile:
        ints = {c: array("q") for c in ("line", *INT_COLUMNS, "run")}
        floats = {c: array("d") for c in ("x", "y")}
        line_a, frame_a, obj_a, typ_a, run_a = ints.values()
        x_a, y_a = floats.values()
        run_frame: list[int] = []
        run_line: list[int] = []
        seen: dict[int, int] = {}  # object id -> its line, in the current run
        run, current = -1, None
        for line, frame, obj, typ, x, y in records:
            if frame != current:
                if self.check_frame is not None:
                    why = self.check_frame(run + 1, frame)
                    if why is not None:
                        raise PrepareError(self.path, why, line)
                run, current = run + 1, frame
                run_frame.append(frame)
                run_line.append(line)
                seen = {}
            if obj in seen:
                raise PrepareError(self.path, f"object {obj} listed twice in frame {frame} "
                                   f"(also line {seen[obj]}; expected one line per (frame, "
                                   "object))", line)
            seen[obj] = line
            line_a.append(line)
            frame_a.append(frame)
            obj_a.append(obj)
            typ_a.append(typ)
            run_a.append(run)
            x_a.append(x)
            y_a.append(y)
        data = {c: np.array(a, dtype=np.int64) for c, a in ints.items()}
        data.update({c: np.array(a, dtype=np.float64) for c, a in floats.items()})
        order = ["line", *INT_COLUMNS, "x", "y", "run"]
        return FrameFile(self.path, pl.DataFrame({c: data[c] for c in order}),
                         np.array(run_frame, np.int64), np.array(run_line, np.int64))


def read_frames(
    path: str | Path, extra_columns_ok: bool = False, check_frame: FrameCheck | None = None
) -> FrameFile:
    """Read a submission or ground-truth file; the first bad line raises ``PrepareError``.

    Text files as above, read line by line (a garbage file is reported at its first bad
    line, in small memory); ``.parquet`` is the table ``grip predict`` writes (its rows
    count as lines, from 1). Frames are runs of equal ``frame_id``; an object listed twice
    in one run is an error, and so is a frame ``check_frame`` refuses.
    """
    path = Path(path)
    records = _parquet_records(path) if path.suffix == ".parquet" \
        else _text_records(path, extra_columns_ok)
    return _Frames(path, check_frame).read(records)


def _lines(path: Path, limit: int, expected: str) -> Iterator[tuple[int, str]]:
    """(line number, text) of each line, 1-based; checked for length and UTF-8 on the way."""
    need_file(path, expected)
    with path.open("rb") as f:
        no = 0
        while raw := f.readline(limit + 1):
            no += 1
            if len(raw) > limit:
                raise PrepareError(path, f"line longer than {limit} bytes: not a text file "
                                   f"of {expected}?", no)
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError as e:
                raise PrepareError(path, f"not UTF-8 text (byte 0x{raw[e.start]:02x} at "
                                   f"column {e.start + 1}): expected {expected}", no) from None
            yield no, text
        if no == 0:
            raise PrepareError(path, f"file is empty (expected {expected})")


def _text_records(path: Path, extra_columns_ok: bool) -> Iterator[tuple]:
    """``(line, frame_id, object_id, object_type, x, y)`` of each non-blank line, checked."""
    want = len(FRAME_COLUMNS)
    names = " ".join(FRAME_COLUMNS)
    any_rows = False
    isfinite, lim = math.isfinite, INT_LIMIT
    for no, text in _lines(path, MAX_LINE_BYTES, f"lines of {names}"):
        fields = text.split()
        if not fields:
            continue  # blank lines are skipped (but counted)
        n = len(fields)
        if n < want or (n > want and not extra_columns_ok):
            expected = f"at least {want}" if extra_columns_ok else str(want)
            raise PrepareError(path, f"expected {expected} whitespace-separated fields "
                               f"({names}), got {n}", no)
        odd = not text.isascii() or "_" in text  # float() takes '1_0' and other digits
        why = _bad_field(fields) if odd else None  # None: odd only in ignored columns
        if why is not None:
            raise PrepareError(path, why, no)
        try:
            frame, obj, typ, x, y = map(float, fields[:want])
        except ValueError:
            raise PrepareError(path, str(_bad_field(fields)), no) from None
        # is_integer() is False for nan and inf
        if not (isfinite(x) and isfinite(y) and frame.is_integer() and obj.is_integer()
                and typ.is_integer() and -lim < frame < lim and -lim < obj < lim
                and -lim < typ < lim):
            raise PrepareError(path, str(_bad_field(fields)), no)
        any_rows = True
        yield no, int(frame), int(obj), int(typ), x, y
    if not any_rows:
        raise PrepareError(path, f"file has no data rows (expected {names})")


def _bad_field(fields: list[str]) -> str | None:
    """What is wrong with the first bad one of a line's fields (numbers first, then ints)."""
    def show(v: str) -> str:
        return repr(v if len(v) <= 24 else v[:24] + "...")

    def number(v: str) -> float | None:
        try:
            return float(v) if v.isascii() and "_" not in v else None
        except ValueError:
            return None

    for c, v in zip(FRAME_COLUMNS, fields, strict=False):
        f = number(v)
        if f is None or not math.isfinite(f):
            what = "not a number" if f is None else "NaN or infinite"
            return f"column {c} is {what}: {show(v)} (expected a finite number)"
    for c, v in zip(FRAME_COLUMNS, fields, strict=False):
        if c in INT_COLUMNS and not (float(v).is_integer() and abs(float(v)) < INT_LIMIT):
            return f"column {c} must be an integer, got {show(v)}"
    return None


def _parquet_records(path: Path) -> Iterator[tuple]:
    """``grip predict`` Parquet as (line, frame_id, object_id, object_type, x, y), checked."""
    need_file(path)
    try:
        df = pl.read_parquet(path)
    except (pl.exceptions.PolarsError, OSError) as e:
        first = str(e).strip().splitlines()[0][:120] if str(e).strip() else type(e).__name__
        raise PrepareError(path, f"not a readable Parquet file ({first}); expected the "
                           "Parquet written by grip predict") from None
    need = {"frame_id", "agent_id", "agent_type", "x", "y"}
    if not need <= set(df.columns):
        raise PrepareError(path, f"missing columns {sorted(need - set(df.columns))} "
                           "(expected the Parquet written by grip predict)")
    try:
        rows = df.select(
            pl.col("frame_id").cast(pl.Int64), pl.col("agent_id").cast(pl.Int64),
            pl.col("agent_type").cast(pl.Int64), pl.col("x").cast(pl.Float64),
            pl.col("y").cast(pl.Float64),
        )
    except pl.exceptions.PolarsError:
        raise PrepareError(path, "frame_id, agent_id, agent_type must be integers and x, y "
                           "numbers (expected the Parquet written by grip predict)") from None
    if rows.height == 0:
        raise PrepareError(path, "no rows (expected the Parquet written by grip predict)")
    cols = [rows[c].to_list() for c in rows.columns]
    for i, (frame, obj, typ, x, y) in enumerate(zip(*cols, strict=True)):
        if frame is None or obj is None or typ is None:
            raise PrepareError(path, "frame_id, agent_id, agent_type must not be null", i + 1)
        if x is None or y is None or not (math.isfinite(x) and math.isfinite(y)):
            raise PrepareError(path, "x/y must be finite numbers", i + 1)
        yield i + 1, frame, obj, typ, x, y


def read_objects(path: str | Path) -> list[np.ndarray]:
    """One line per sequence: the scored object ids (integers, space separated)."""
    path = Path(path)
    expected = "one line of object ids per sequence"
    need_file(path, "the scored-objects list")
    out: list[np.ndarray] = []
    blank = 0  # blank lines so far not followed by ids: trailing ones are not sequences
    for no, line in _lines(path, MAX_OBJECTS_LINE_BYTES, expected):
        fields = line.split()
        if not fields:
            blank += 1
            continue
        bad = next((v for v in fields if not (len(v) <= 20 and _OBJECT_ID.fullmatch(v)
                                               and abs(int(v)) < INT_LIMIT)), None)
        if bad is not None:
            show = bad if len(bad) <= 24 else bad[:24] + "..."
            raise PrepareError(path, f"object id {show!r} is not an integer (below 2^53)", no)
        ids = np.array([int(v) for v in fields], dtype=np.int64)
        if len(np.unique(ids)) != len(ids):
            raise PrepareError(path, "an object id is listed twice in this sequence", no)
        out.extend([np.zeros(0, np.int64)] * blank)
        blank = 0
        out.append(ids)
    if not out:
        raise PrepareError(path, f"file is empty (expected {expected})")
    return out


def expected_rows(arrays: SceneArrays, future: int) -> pl.DataFrame:
    """(run, frame_id, object_id, object_type) a complete submission for ``arrays`` holds."""
    scene_of = np.repeat(np.arange(arrays.num_scenes), arrays.sizes)
    agent = np.flatnonzero(arrays.scored)
    a_rep = np.repeat(agent, future)
    t_rep = np.tile(np.arange(future), len(agent))
    s_rep = scene_of[a_rep]
    order = np.lexsort((a_rep, t_rep, s_rep))
    a_rep, t_rep, s_rep = a_rep[order], t_rep[order], s_rep[order]
    return pl.DataFrame({
        "run": s_rep * future + t_rep,
        "frame_id": arrays.start_frame[s_rep] + arrays.history + t_rep,
        "object_id": arrays.agent_id[a_rep],
        "object_type": arrays.agent_type[a_rep],
    })


def check_submission(path: str | Path, arrays: SceneArrays, future: int = 6) -> dict[str, int]:
    """Check a submission file covers ``arrays`` exactly; raise ``PrepareError`` if not.

    Every scored agent of every sequence must appear at each of the F frames after its last
    observed frame, with its own type, frames in sequence order, and nothing else. Of the
    checks that name a line, the first offending line in the file is the one reported.
    """
    per_scene = np.add.reduceat(arrays.scored.astype(np.int64), arrays.offsets[:-1]) \
        if len(arrays.scored) else np.zeros(arrays.num_scenes, np.int64)
    if (per_scene == 0).any():
        s = int(np.flatnonzero(per_scene == 0)[0])
        raise ContractError(f"scene {arrays.scene_id[s]} has no scored agent: a submission "
                            "cannot hold a frame for it")
    n_frames = arrays.num_scenes * future
    want_ids = (arrays.start_frame[:, None] + arrays.history + np.arange(future)).reshape(-1)
    want_list = want_ids.tolist()

    def check_frame(k: int, frame: int) -> str | None:
        if k >= n_frames:
            return (f"frame {frame} is frame {k + 1} of the file: expected {future} for each "
                    f"of {arrays.num_scenes} sequences = {n_frames}")
        if frame != want_list[k]:
            return (f"frame {frame} where frame {want_list[k]} was expected "
                    f"(sequence {k // future + 1}, step {k % future + 1})")
        return None

    got = read_frames(path, check_frame=check_frame)
    want = expected_rows(arrays, future)
    extra = got.rows.join(want, on=["run", "object_id"], how="anti")
    both = got.rows.join(want, on=["run", "object_id"], suffix="_want")
    wrong = both.filter(pl.col("object_type") != pl.col("object_type_want"))
    found = []  # (line, message) of the first line failing each check
    if extra.height:
        r = extra.sort("line").row(0, named=True)
        found.append((int(r["line"]), f"object {r['object_id']} is not scored in the sequence "
                      f"of frame {r['frame_id']}"))
    if wrong.height:
        r = wrong.sort("line").row(0, named=True)
        found.append((int(r["line"]), f"object {r['object_id']} has type {r['object_type']}, "
                      f"expected {r['object_type_want']}"))
    if found:
        line, message = min(found)
        raise PrepareError(got.path, message, line)
    if got.num_frames != n_frames:
        raise PrepareError(got.path, f"{got.num_frames} frames, expected {future} for each of "
                           f"{arrays.num_scenes} sequences = {n_frames}")
    lacking = want.join(got.rows, on=["run", "object_id"], how="anti")
    if lacking.height:
        r = lacking.row(0, named=True)
        raise PrepareError(got.path, f"{lacking.height} (frame, object) lines missing, first: "
                           f"object {r['object_id']} at frame {r['frame_id']}")
    return {"sequences": arrays.num_scenes, "objects": int(arrays.scored.sum()),
            "frames": n_frames, "lines": got.rows.height}
