"""ApolloScape trajectory data (2 Hz, Beijing): raw text -> Parquet scenes.

Raw layout (as the official archives extract): ``prediction_train/result_*_frame.txt``, one
recording each, and ``prediction_test/prediction_test.txt``, the official test input (every
6 consecutive distinct frame ids form one sequence). Rows: ``frame_id object_id object_type
position_x position_y position_z object_length object_width object_height heading``.
Frame ids step by 1 (0.5 s) within a recording, as in every official file; a recording whose
ids step by more (another frame rate) is refused (:func:`check_frame_steps`), and so is a
value that is not finite or beyond float32, and a recording present twice (a copy or link).

Windows: 6 observed + 6 future frames, every ``stride``-th start frame of each recording.
Splits: ``by-file`` (default) puts whole recordings into train/val/test, so no window is
shared; ``grip`` is the authors' interleaved split (every 5th window of each recording held
out, alternately to val and test) whose neighbouring windows overlap, kept for comparison.
The test input becomes the ``submit`` split (observed frames only).
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
from tqdm import tqdm

from grip_lightning.data.contract import AGENT_TYPES
from grip_lightning.prep import output
from grip_lightning.prep.errors import PrepareError, need_file
from grip_lightning.prep.options import ApolloscapeOptions as Options
from grip_lightning.prep.scenes import segment
from grip_lightning.prep.text_table import read_numeric_tables

COLUMNS = [
    "frame_id", "object_id", "object_type", "x", "y", "z", "length", "width", "height", "heading",
]
INT_COLUMNS = ("frame_id", "object_id", "object_type")
OBJECT_TYPES = AGENT_TYPES  # the contract's agent_type codes are ApolloScape's
HISTORY = 6
FUTURE = 6
DT_SECONDS = 0.5
TRAIN_DIR = "prediction_train"
TEST_FILE = "prediction_test/prediction_test.txt"
DATASET = "apolloscape"
#: ApolloScape's own download location; override with --url or GRIP_APOLLO_URL.
DEFAULT_URL = "https://ad-apolloscape.cdn.bcebos.com/trajectory/"

def read_raw(paths: list[Path], on_file: Callable[[Path], None] | None = None) -> pl.DataFrame:
    """Read and validate raw files together; COLUMNS plus ``file`` (index) and ``line``."""
    df = read_numeric_tables(paths, COLUMNS, INT_COLUMNS, on_file=on_file)

    def first_bad(mask: pl.Expr) -> dict[str, Any] | None:
        hits = df.filter(mask)
        return hits.row(0, named=True) if hits.height else None

    r = first_bad(~pl.col("object_type").is_in(OBJECT_TYPES))
    if r:
        raise PrepareError(
            paths[r["file"]], f"unknown object_type {r['object_type']} (expected 1..5)", r["line"]
        )
    r = first_bad(~((pl.col("length") >= 0) & (pl.col("width") >= 0)))
    if r:
        raise PrepareError(
            paths[r["file"]], f"object_length {r['length']}, object_width {r['width']} "
            "(expected sizes >= 0 m)", r["line"])
    r = first_bad(pl.col("frame_id") < pl.col("frame_id").shift(1).over("file"))
    if r:
        raise PrepareError(
            paths[r["file"]],
            f"frame_id {r['frame_id']} goes backwards (expected non-decreasing frame ids)",
            r["line"],
        )
    # the first repeat in file order (not a first occurrence of some duplicated pair)
    r = first_bad(~pl.struct("file", "frame_id", "object_id").is_first_distinct())
    if r:
        raise PrepareError(
            paths[r["file"]],
            f"duplicate row for frame {r['frame_id']} object {r['object_id']} "
            "(expected one row per frame and object)",
            r["line"],
        )
    return df


def check_frame_steps(df: pl.DataFrame, paths: list[Path]) -> None:
    """Each recording's consecutive distinct frame ids step by 1, as ApolloScape numbers its
    frames (one id per 0.5 s; every official recording does). A recording whose ids step by
    k > 1 (ids 200, 202, 204: another frame rate) would give scenes whose agents are valid
    every k-th step only, so a model learns that they stand still; it is refused, as
    ``data.online.scene_arrays`` (``Predictor.predict``) refuses such history. The most
    common step must be 1 (a few gaps, missed frames, are fine: absent steps are invalid).
    ``df``: read_raw's rows (file, line, frame_id; frame ids non-decreasing per file)."""
    d = df.select("file", "line", "frame_id").unique(
        ["file", "frame_id"], keep="first", maintain_order=True
    ).with_columns(
        pl.col("frame_id").shift(1).over("file").alias("prev"),
    ).with_columns((pl.col("frame_id") - pl.col("prev")).alias("step")).drop_nulls("step")
    if d.height == 0:
        return
    counts = d.group_by("file", "step").len()
    modal = counts.sort(["file", "len", "step"], descending=[False, True, False]).unique(
        "file", keep="first").filter(pl.col("step") != 1).sort("file")
    if modal.height == 0:
        return
    f, step = int(modal["file"][0]), int(modal["step"][0])
    r = d.filter((pl.col("file") == f) & (pl.col("step") == step)).row(0, named=True)
    raise PrepareError(
        paths[f], f"frame_id {r['frame_id']} follows {r['prev']}: this recording's frame ids "
        f"step by {step} (expected steps of 1, one frame id per {DT_SECONDS} s as ApolloScape "
        f"numbers them; read at another rate, an agent would be valid at only one "
        f"step in {step})", r["line"],
    )


def train_files(raw: Path) -> list[Path]:
    folder = raw / TRAIN_DIR
    if not folder.is_dir():
        raise PrepareError(folder, f"folder not found (expected {TRAIN_DIR}/result_*_frame.txt)")
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise PrepareError(folder, "no .txt recordings in it (expected result_*_frame.txt)")
    for p in files:  # a folder named *.txt, or a named pipe that would block the reading
        need_file(p, "a recording result_*_frame.txt")
    return files


def long_table(df: pl.DataFrame, names: list[str]) -> pl.DataFrame:
    """Raw rows -> the long table :func:`grip_lightning.prep.scenes.segment` takes."""
    return df.select(
        pl.col("file").replace_strict(dict(enumerate(names)), return_dtype=pl.String)
        .alias("source"),
        pl.col("frame_id").alias("frame"),
        pl.col("object_id").alias("agent_id"),
        pl.col("object_type").alias("agent_type"),
        "x", "y", "heading",
        pl.col("length").cast(pl.Float32), pl.col("width").cast(pl.Float32),
    )


def recording_windows(df: pl.DataFrame, names: list[str], stride: int) -> pl.DataFrame:
    """Start frames of the 12-frame windows of each recording (those that fit inside it).

    A window also needs at least one object at its last observed frame: without one there
    is nothing to score. Ordered by recording (as ``names``), then start frame.
    """
    span = HISTORY + FUTURE
    out = []
    for i, name in enumerate(names):
        frames = df.filter(pl.col("file") == i)["frame_id"].unique().to_numpy()
        first, last = int(frames.min()), int(frames.max())
        starts = np.arange(first, last - span + 2, stride, dtype=np.int64)
        starts = starts[np.isin(starts + HISTORY - 1, frames)]
        out.append(pl.DataFrame({"source": [name] * len(starts), "start_frame": starts},
                                schema={"source": pl.String, "start_frame": pl.Int64}))
    return pl.concat(out)


def assign_splits(names: list[str], opts: Options, where: Path | None = None
                  ) -> dict[str, str]:
    """by-file: recording -> split, deterministic from the seed; ``where``: the folder of
    the recordings, named in the error when they are too few."""
    order = sorted(names)
    random.Random(opts.seed).shuffle(order)
    n = len(order)
    n_test = max(1, round(n * opts.test_frac)) if opts.test_frac > 0 else 0
    n_val = max(1, round(n * opts.val_frac)) if opts.val_frac > 0 else 0
    if n_test + n_val >= n:
        raise PrepareError(where, f"{n} recording(s) are too few for --val_frac "
                           f"{opts.val_frac} and --test_frac {opts.test_frac}: by-file splits "
                           "take whole recordings and train needs one (expected more "
                           "recordings or smaller fractions)")
    out = {name: "test" for name in order[:n_test]}
    out.update({name: "val" for name in order[n_test : n_test + n_val]})
    out.update({name: "train" for name in order[n_test + n_val :]})
    return out


def read_submit(path: Path) -> tuple[pl.DataFrame, pl.DataFrame]:
    """The official test input: long rows and its 415-ish sequences (6 consecutive frames)."""
    df = read_raw([path])
    frames = df["frame_id"].unique(maintain_order=True).to_numpy()
    if len(frames) % HISTORY:
        raise PrepareError(
            path, f"{len(frames)} distinct frame ids is not a multiple of {HISTORY} "
            "(expected sequences of 6 observed frames)",
        )
    seq = frames.reshape(-1, HISTORY)
    gaps = np.nonzero((np.diff(seq, axis=1) != 1).any(axis=1))[0]
    if len(gaps):
        bad_frame = int(seq[gaps[0]][1:][np.diff(seq[gaps[0]]) != 1][0])
        line = int(df.filter(pl.col("frame_id") == bad_frame)["line"][0])
        raise PrepareError(
            path, f"frame_id {bad_frame} breaks a sequence (expected 6 consecutive frame ids)",
            line,
        )
    windows = pl.DataFrame({"source": [path.name] * len(seq), "start_frame": seq[:, 0]})
    return long_table(df, [path.name]), windows


def locate_raw(raw: Path, url: str | None) -> Path:
    """The raw folder, downloading the official archives into it when it is missing."""
    if (raw / TRAIN_DIR).is_dir():
        return raw
    if raw.exists() and not raw.is_dir():
        raise PrepareError(raw, f"is a file, not a folder (expected --raw to be a folder with "
                           f"{TRAIN_DIR}/ and prediction_test/)")
    from grip_lightning.prep.download import fetch_apolloscape

    fetch_apolloscape(raw, url or DEFAULT_URL)
    return raw


def prepare(
    raw: str | Path,
    out: str | Path,
    opts: Options = Options(),
    url: str | None = None,
    progress: bool = True,
    force: bool = False,
) -> dict[str, Any]:
    """Prepare ApolloScape into ``out/apolloscape``; returns the manifest (+ ``skipped``)."""
    t0 = time.perf_counter()
    # before any work: raw and output apart, nothing in the way (and stale temp folders gone)
    folder = output.target(out, DATASET, folders=[Path(raw)])
    raw = locate_raw(Path(raw), url)
    files = train_files(raw)
    test_path = raw / TEST_FILE
    need_file(test_path, "the official test input")
    sources = output.describe_sources([*files, test_path], raw)
    fp = output.fingerprint(DATASET, asdict(opts), sources)
    done = output.existing(folder, fp, force)
    if done is not None:
        return done

    names = [p.name for p in files]
    with tqdm(total=len(files) + 1, desc="apolloscape", unit="file", disable=not progress) as bar:
        df = read_raw(files, on_file=lambda _: bar.update(1))
        check_frame_steps(df, files)
        rows = long_table(df, names)
        win = recording_windows(df, names, opts.stride).with_row_index("scene_id")
        win = win.with_columns(pl.col("scene_id").cast(pl.Int64))
        win = win.with_columns(_split_column(win, names, opts, files[0].parent))
        splits: dict[str, pa.Table] = {}
        for name in ("train", "val", "test"):
            w = win.filter(pl.col("split") == name).select("source", "start_frame", "scene_id")
            splits[name] = segment(rows, w, HISTORY + FUTURE, HISTORY)
        sub_rows, sub_win = read_submit(test_path)
        sub_win = sub_win.with_row_index("scene_id").with_columns(
            pl.col("scene_id").cast(pl.Int64)
        )
        splits["submit"] = segment(sub_rows, sub_win, HISTORY + FUTURE, HISTORY, filled=HISTORY)
        bar.update(1)

    manifest = {
        "dataset": DATASET,
        "options": asdict(opts),
        "sources": sources,
        "dt_seconds": DT_SECONDS,
        "history": HISTORY,
        "future": FUTURE,
        "object_types": {"1": "small vehicle", "2": "big vehicle", "3": "pedestrian",
                         "4": "bicycle", "5": "others"},
        "recordings": {
            s: sorted(win.filter(pl.col("split") == s)["source"].unique().to_list())
            for s in ("train", "val", "test")
        },
    }
    result = output.write_dataset(folder, splits, manifest, fp)
    return {**result, "skipped": False, "seconds": time.perf_counter() - t0}


def _split_column(win: pl.DataFrame, names: list[str], opts: Options,
                  where: Path | None = None) -> pl.Expr:
    if opts.split == "by-file":
        mapping = assign_splits(names, opts, where)
        return pl.col("source").replace_strict(mapping).alias("split")
    k = pl.int_range(pl.len()).over("source")
    return (
        pl.when(k % 10 == 4).then(pl.lit("val"))
        .when(k % 10 == 9).then(pl.lit("test"))
        .otherwise(pl.lit("train"))
        .alias("split")
    )
