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

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from grip_lightning.data.contract import ContractError, SceneArrays
from grip_lightning.prep.errors import PrepareError
from grip_lightning.prep.text_table import read_numeric_table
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
@dataclass
class FrameFile:
    """A frames file read back: rows with ``line`` and ``run`` (the k-th frame of the file)."""

    path: Path
    rows: pl.DataFrame  # line, frame_id, object_id, object_type, x, y, run

    @property
    def num_frames(self) -> int:
        return int(self.rows["run"].max()) + 1 if self.rows.height else 0

    def frame_ids(self) -> np.ndarray:
        """Frame id of each run, (num_frames,)."""
        first = self.rows.group_by("run").agg(pl.col("frame_id").first()).sort("run")
        return first["frame_id"].to_numpy()

    def first_line_of_run(self, run: int) -> int:
        return int(self.rows.filter(pl.col("run") == run)["line"][0])


def read_frames(path: str | Path, extra_columns_ok: bool = False) -> FrameFile:
    """Read a submission or ground-truth file; bad lines raise ``PrepareError`` (file:line).

    Text files as above; ``.parquet`` is the table ``grip predict`` writes (its rows count
    as lines, from 1). Frames are runs of equal ``frame_id``; an object listed twice in one
    run is an error.
    """
    path = Path(path)
    if path.suffix == ".parquet":
        df = _parquet_rows(path)
    else:
        df = read_numeric_table(
            path, FRAME_COLUMNS, INT_COLUMNS, min_columns=5 if extra_columns_ok else None
        )
    df = df.with_columns(
        (pl.col("frame_id").diff().fill_null(0) != 0).cum_sum().cast(pl.Int64).alias("run")
    )
    dup = df.select(pl.struct("run", "object_id").is_duplicated().alias("d"))["d"]
    if dup.any():
        i = int(dup.arg_max())
        later = df.filter(
            (pl.col("run") == df["run"][i]) & (pl.col("object_id") == df["object_id"][i])
        )["line"]
        raise PrepareError(
            path,
            f"object {df['object_id'][i]} listed twice in frame {df['frame_id'][i]} "
            f"(also line {int(later[0])}; expected one line per (frame, object))",
            int(later[1]),
        )
    return FrameFile(path, df)


def _parquet_rows(path: Path) -> pl.DataFrame:
    """``grip predict`` Parquet as (line, frame_id, object_id, object_type, x, y), checked."""
    if not path.is_file():
        raise PrepareError(path, "file not found")
    df = pl.read_parquet(path)
    need = {"frame_id", "agent_id", "agent_type", "x", "y"}
    if not need <= set(df.columns):
        raise PrepareError(path, f"missing columns {sorted(need - set(df.columns))} "
                           "(expected the Parquet written by grip predict)")
    rows = df.select(
        pl.int_range(1, df.height + 1, dtype=pl.Int64).alias("line"),
        pl.col("frame_id").cast(pl.Int64), pl.col("agent_id").cast(pl.Int64).alias("object_id"),
        pl.col("agent_type").cast(pl.Int64).alias("object_type"),
        pl.col("x").cast(pl.Float64), pl.col("y").cast(pl.Float64),
    )
    bad = rows.filter(~(pl.col("x").is_finite() & pl.col("y").is_finite()))
    if bad.height:
        raise PrepareError(path, "x/y must be finite numbers", int(bad["line"][0]))
    return rows


def read_objects(path: str | Path) -> list[np.ndarray]:
    """One line per sequence: the scored object ids (integers, space separated)."""
    path = Path(path)
    if not path.is_file():
        raise PrepareError(path, "file not found (expected the scored-objects list)")
    out = []
    lines = path.read_text().splitlines()
    while lines and not lines[-1].strip():  # trailing blank lines are not sequences
        lines.pop()
    for no, line in enumerate(lines, start=1):
        fields = line.split()
        try:
            ids = np.array([int(v) for v in fields], dtype=np.int64)
        except ValueError:
            bad = next(v for v in fields if not v.lstrip("-").isdigit())
            raise PrepareError(path, f"object id {bad!r} is not an integer", no) from None
        if len(np.unique(ids)) != len(ids):
            raise PrepareError(path, "an object id is listed twice in this sequence", no)
        out.append(ids)
    if not out:
        raise PrepareError(path, "file is empty (expected one line of object ids per sequence)")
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
    observed frame, with its own type, frames in sequence order, and nothing else.
    """
    got = read_frames(path)
    want = expected_rows(arrays, future)
    n_frames = arrays.num_scenes * future
    ids = got.frame_ids()
    if len(ids) != n_frames:
        raise PrepareError(got.path, f"{len(ids)} frames, expected {future} for each of "
                           f"{arrays.num_scenes} sequences = {n_frames}")
    per_scene = np.add.reduceat(arrays.scored.astype(np.int64), arrays.offsets[:-1]) \
        if len(arrays.scored) else np.zeros(arrays.num_scenes, np.int64)
    if (per_scene == 0).any():
        s = int(np.flatnonzero(per_scene == 0)[0])
        raise ContractError(f"scene {arrays.scene_id[s]} has no scored agent: a submission "
                            "cannot hold a frame for it")
    want_ids = (arrays.start_frame[:, None] + arrays.history + np.arange(future)).reshape(-1)
    bad = np.flatnonzero(ids != want_ids)
    if len(bad):
        k = int(bad[0])
        raise PrepareError(got.path, f"frame {ids[k]} where frame {want_ids[k]} was expected "
                           f"(sequence {k // future + 1}, step {k % future + 1})",
                           got.first_line_of_run(k))
    extra = got.rows.join(want, on=["run", "object_id"], how="anti")
    if extra.height:
        r = extra.row(0, named=True)
        raise PrepareError(got.path, f"object {r['object_id']} is not scored in the sequence "
                           f"of frame {r['frame_id']}", int(r["line"]))
    lacking = want.join(got.rows, on=["run", "object_id"], how="anti")
    if lacking.height:
        r = lacking.row(0, named=True)
        raise PrepareError(got.path, f"{lacking.height} (frame, object) lines missing, first: "
                           f"object {r['object_id']} at frame {r['frame_id']}")
    both = got.rows.join(want, on=["run", "object_id"], suffix="_want")
    wrong = both.filter(pl.col("object_type") != pl.col("object_type_want"))
    if wrong.height:
        r = wrong.row(0, named=True)
        raise PrepareError(got.path, f"object {r['object_id']} has type {r['object_type']}, "
                           f"expected {r['object_type_want']}", int(r["line"]))
    return {"sequences": arrays.num_scenes, "objects": int(arrays.scored.sum()),
            "frames": n_frames, "lines": got.rows.height}
