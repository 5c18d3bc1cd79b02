"""Shared pytest fixtures. Keep each group under its own banner (several people add here)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

# One compute thread per test process (and the `grip` subprocesses tests start): pytest -n 2
# on 2 cores with 2 threads each oversubscribes, and OpenMP then stalls small ops badly.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("WANDB_MODE", "offline")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

# =====================================================================================
# Real data under ../shared/data (ApolloScape): raw folder, one prepared output per session
# Used by the prep/, deploy/, experiments/ and CLI tests and the real-data facts elsewhere;
# unit tests that only need some prepared data use `synthetic_scenes` below.
# =====================================================================================

#: The repository's sibling ``shared/data`` folder (CI clones the repo beside ``shared/``).
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
APOLLO_RAW = SHARED_DATA / "apolloscape"


@pytest.fixture(scope="session")
def apollo_raw() -> Path:
    """The real ApolloScape raw folder (prediction_train/, prediction_test/, the two zips)."""
    if not (APOLLO_RAW / "prediction_train").is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"CI: real ApolloScape data missing at {APOLLO_RAW}")
        pytest.skip(f"real ApolloScape data not found at {APOLLO_RAW} (expected ../shared/data "
                    "beside the repository)")
    return APOLLO_RAW


NGSIM_RAW = SHARED_DATA / "ngsim_us101_subset" / "us101_subset.csv.gz"


@pytest.fixture(scope="session")
def ngsim_raw_file() -> Path:
    """The real US-101 subset (one CSV, metres in the header)."""
    if not NGSIM_RAW.is_file():
        if os.environ.get("CI"):
            pytest.fail(f"CI: real NGSIM subset missing at {NGSIM_RAW}")
        pytest.skip(f"real NGSIM subset not found at {NGSIM_RAW}")
    return NGSIM_RAW


@pytest.fixture(scope="session")
def prepared_apollo(apollo_raw: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``<tmp>/apolloscape`` prepared once per session with the default options. Read only."""
    from grip_lightning.prep import apolloscape

    out = tmp_path_factory.mktemp("prepared")
    apolloscape.prepare(apollo_raw, out, progress=False)
    return out / apolloscape.DATASET


def _copy_apollo_raw(src: Path, dest: Path, recordings: list[str] | None = None) -> Path:
    """Copy (a subset of) a raw ApolloScape folder to ``dest`` as plain writable files.

    ``recordings``: names under prediction_train/ to copy (all when None). The zips are not
    copied. The shared files are read-only; copyfile does not carry their mode over.
    """
    (dest / "prediction_train").mkdir(parents=True)
    (dest / "prediction_test").mkdir()
    names = recordings or sorted(p.name for p in (src / "prediction_train").glob("*.txt"))
    for name in names:
        shutil.copyfile(src / "prediction_train" / name, dest / "prediction_train" / name)
    test_file = "prediction_test/prediction_test.txt"
    shutil.copyfile(src / test_file, dest / test_file)
    return dest


@pytest.fixture(scope="session")
def apollo_raw_copy(apollo_raw: Path):
    """Factory: ``apollo_raw_copy(dest, recordings=None)`` copies the real raw folder (or
    some of its recordings, plus the test file) to ``dest`` as writable files; returns dest."""

    def copy(dest: Path, recordings: list[str] | None = None) -> Path:
        return _copy_apollo_raw(apollo_raw, Path(dest), recordings)

    return copy


# ===================================================================== end real data ==


# =====================================================================================
# Synthetic ApolloScape-like prepared data (no ../shared needed; builds in well under 1 s)
# A raw frame table made with numpy from a fixed seed goes through the real preparation's
# own functions: apolloscape.long_table / recording_windows / assign_splits (by-file, the
# default Options), scenes.segment, output.fingerprint / write_dataset. Used by the unit
# tests of data/, train/test_module.py and eval/test_metrics.py.
# =====================================================================================

#: Recordings of SYNTH_FRAMES frames each: 15 windows apiece; by-file with the default
#: fractions puts 4 recordings in train, 1 in val, 1 in test (60/15/15 scenes).
SYNTH_RECORDINGS = 6
SYNTH_FRAMES = 26
SYNTH_SEED = 7
SYNTH_SUBMIT = "prediction_test.txt"
SYNTH_SUBMIT_SEQUENCES = 8
#: speed range (m/s) and heading noise per step (rad) of each ApolloScape type: small
#: vehicle, big vehicle, pedestrian, bicycle, others
SYNTH_SPEED = {1: (4.0, 12.0), 2: (3.0, 9.0), 3: (0.6, 1.8), 4: (2.0, 6.0), 5: (0.0, 1.0)}
SYNTH_TURN = {1: 0.03, 2: 0.02, 3: 0.25, 4: 0.08, 5: 0.3}
SYNTH_TYPE_P = (0.35, 0.1, 0.3, 0.15, 0.1)
#: length, width (m) of each type (ApolloScape's means, rounded)
SYNTH_SIZE = {1: (3.5, 1.6), 2: (9.6, 2.6), 3: (0.5, 0.5), 4: (1.3, 0.6), 5: (1.7, 1.0)}


def _synth_track(rng, agent_type: int, n: int, xy0) -> tuple:
    """``n`` steps of one agent at 2 Hz: (x, y, heading) arrays, plausible for its type."""
    lo, hi = SYNTH_SPEED[agent_type]
    speed = rng.uniform(lo, hi) * (1 + rng.normal(0, 0.05, n))
    heading = rng.uniform(-np.pi, np.pi) + np.cumsum(rng.normal(0, SYNTH_TURN[agent_type], n))
    step = 0.5 * speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    xy = np.asarray(xy0, dtype=float) + np.cumsum(step, axis=0) - step[0]
    return xy[:, 0], xy[:, 1], np.angle(np.exp(1j * heading))


def _synth_rows(frames, ids, types, xs, ys, hs, file: int):
    """Raw-reader-shaped frame table (the columns long_table/recording_windows read)."""
    import polars as pl

    types_a, ids_a = np.asarray(types, dtype=np.int64), np.asarray(ids, dtype=np.int64)
    # each agent's size from its type, a few per cent apart by id (no draw from the rng,
    # so the tracks stay what they were before the size columns)
    base = np.array([[0, 0], *SYNTH_SIZE.values()], dtype=float)[types_a]
    size = base * (1 + 0.05 * ((ids_a * 37) % 7 - 3))[:, None]
    df = pl.DataFrame({
        "length": size[:, 0],
        "width": size[:, 1],
        "file": np.full(len(frames), file, dtype=np.int32),
        "frame_id": np.asarray(frames, dtype=np.int64),
        "object_id": np.asarray(ids, dtype=np.int64),
        "object_type": np.asarray(types, dtype=np.int64),
        "x": np.asarray(xs, dtype=float),
        "y": np.asarray(ys, dtype=float),
        "heading": np.asarray(hs, dtype=float),
    })
    return df.sort("frame_id", "object_id")  # as the raw files are: by frame


def _synth_recording(rng, file: int):
    """One recording, frames 0..SYNTH_FRAMES-1: a lone vehicle throughout, and a crowd of
    48-63 agents (every type) in frames 0..13 that stands, arrives and leaves mid-window,
    some with a missed frame. So windows 0..2 hold > 40 agents (some only in the future),
    later ones thin out, and window 14 (frames 14..25) holds the lone vehicle alone."""
    frames, ids, types, xs, ys, hs = [], [], [], [], [], []
    n_crowd = int(rng.integers(48, 64))
    agent_ids = rng.choice(np.arange(1, 1000), size=n_crowd + 1, replace=False)

    def add(oid, typ, t, x, y, h):
        frames.extend(t)
        ids.extend([oid] * len(t))
        types.extend([typ] * len(t))
        xs.extend(x)
        ys.extend(y)
        hs.extend(h)

    t = np.arange(SYNTH_FRAMES)
    add(agent_ids[0], 1, t, *_synth_track(rng, 1, SYNTH_FRAMES, (10.0, 170.0)))
    kinds = np.concatenate([np.arange(1, 6), rng.choice(np.arange(1, 6), n_crowd - 5,
                                                        p=SYNTH_TYPE_P)])
    for k in range(n_crowd):
        if rng.random() < 0.7:  # standing crowd: from the start, leaves in frames 8..13
            birth, death = int(rng.integers(0, 3)), int(rng.integers(8, 14))
        else:  # arrivals: frames 3..10, stay 2..8 frames
            birth = int(rng.integers(3, 11))
            death = min(birth + int(rng.integers(1, 8)), 13)
        t = np.arange(birth, death + 1)
        x, y, h = _synth_track(rng, int(kinds[k]), len(t), rng.uniform((70, 50), (130, 110)))
        if len(t) >= 5 and rng.random() < 0.15:  # a missed detection inside the track
            keep = np.arange(len(t)) != rng.integers(1, len(t) - 1)
            t, x, y, h = t[keep], x[keep], y[keep], h[keep]
        add(agent_ids[k + 1], int(kinds[k]), t, x, y, h)
    return _synth_rows(frames, ids, types, xs, ys, hs, file)


def _synth_submit(rng):
    """The official-test-input analogue: sequences of 6 consecutive frames, 1-20 agents
    each, some arriving or leaving inside the sequence. Returns (raw rows, start frames)."""
    frames, ids, types, xs, ys, hs = [], [], [], [], [], []
    starts = np.arange(SYNTH_SUBMIT_SEQUENCES, dtype=np.int64) * 10
    for s in starts:
        n = int(rng.integers(1, 21))
        for oid in range(1, n + 1):
            typ = int(rng.choice(np.arange(1, 6), p=SYNTH_TYPE_P))
            birth = int(rng.integers(0, 3)) if oid > 1 else 0
            death = int(rng.integers(birth + 1, 6)) if oid > 1 and rng.random() < 0.3 else 5
            t = np.arange(birth, death + 1)
            x, y, h = _synth_track(rng, typ, len(t), rng.uniform((70, 50), (130, 110)))
            frames.extend(s + t)
            ids.extend([oid] * len(t))
            types.extend([typ] * len(t))
            xs.extend(x)
            ys.extend(y)
            hs.extend(h)
    return _synth_rows(frames, ids, types, xs, ys, hs, 0), starts


def build_synthetic_apollo(out: Path, seed: int = SYNTH_SEED) -> Path:
    """Prepare the synthetic recordings into ``out/apolloscape`` (train/val/test/submit +
    manifest.json) the way ``apolloscape.prepare`` does, minus reading text; returns it."""
    from dataclasses import asdict

    import polars as pl

    from grip_lightning.prep import apolloscape as ap
    from grip_lightning.prep import output
    from grip_lightning.prep.scenes import segment

    opts = ap.Options()  # by-file split, val 0.1, test 0.15, seed 0
    rng = np.random.default_rng(seed)
    names = [f"synthetic_{r}_frame.txt" for r in range(SYNTH_RECORDINGS)]
    raw = pl.concat([_synth_recording(rng, i) for i in range(len(names))])
    rows = ap.long_table(raw, names)
    win = ap.recording_windows(raw, names, opts.stride).with_row_index("scene_id")
    win = win.with_columns(
        pl.col("scene_id").cast(pl.Int64),
        pl.col("source").replace_strict(ap.assign_splits(names, opts)).alias("split"),
    )
    steps = ap.HISTORY + ap.FUTURE
    splits = {
        s: segment(rows, win.filter(pl.col("split") == s).select("source", "start_frame",
                                                                  "scene_id"),
                   steps, ap.HISTORY)
        for s in ("train", "val", "test")
    }
    sub_raw, sub_starts = _synth_submit(rng)
    sub_win = pl.DataFrame({"source": [SYNTH_SUBMIT] * len(sub_starts),
                            "start_frame": sub_starts,
                            "scene_id": np.arange(len(sub_starts), dtype=np.int64)})
    splits["submit"] = segment(ap.long_table(sub_raw, [SYNTH_SUBMIT]), sub_win, steps,
                               ap.HISTORY, filled=ap.HISTORY)
    sources = [{"name": n, "synthetic_seed": seed} for n in [*names, SYNTH_SUBMIT]]
    manifest = {
        "dataset": ap.DATASET,
        "synthetic": True,
        "options": asdict(opts),
        "sources": sources,
        "dt_seconds": ap.DT_SECONDS,
        "history": ap.HISTORY,
        "future": ap.FUTURE,
        "object_types": {"1": "small vehicle", "2": "big vehicle", "3": "pedestrian",
                         "4": "bicycle", "5": "others"},
        "recordings": {
            s: sorted(win.filter(pl.col("split") == s)["source"].unique().to_list())
            for s in ("train", "val", "test")
        },
    }
    folder = Path(out) / ap.DATASET
    fp = output.fingerprint(ap.DATASET, asdict(opts), sources)
    output.write_dataset(folder, splits, manifest, fp)
    return folder


@pytest.fixture(scope="session")
def synthetic_scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small prepared ApolloScape-like folder (train 60 / val 15 / test 15 scenes, submit
    8), built once per session from a fixed seed. Read only. Each split has one-agent scenes,
    > 40-agent scenes, agents seen only in the future, and agents that appear, vanish or
    miss a frame inside a window; every type 1..5 occurs."""
    return build_synthetic_apollo(tmp_path_factory.mktemp("synthetic"))


@pytest.fixture(scope="session")
def make_synthetic_scenes():
    """Factory: ``make_synthetic_scenes(out, seed=SYNTH_SEED)`` builds a fresh copy."""
    return build_synthetic_apollo


# ================================================================ end synthetic data ==


# =====================================================================================
# The `real_data` marker: tests that need ../shared/data (registered in pyproject.toml).
# They still run by default (CI); `pytest -m "not real_data"` runs the unit tests alone.
# =====================================================================================

#: Fixtures (from this file) that read ../shared/data.
REAL_DATA_FIXTURES = frozenset({"apollo_raw", "prepared_apollo", "apollo_raw_copy",
                                "ngsim_raw_file"})
#: Module-local fixtures that read ../shared/data, by test file (those files are not marked
#: explicitly; an explicit ``pytest.mark.real_data`` there works as well).
REAL_DATA_MODULE_FIXTURES = {
    "test_prepare_table.py": frozenset({"eth_files"}),
    "test_prepare_ngsim.py": frozenset({"subset"}),
    "test_highway_training.py": frozenset({"ngsim_dir"}),
}
#: Tests that read a ../shared/data path in their body, as "file::function".
REAL_DATA_TESTS = frozenset({"test_prepare_table.py::test_us101_csv_through_the_generic_reader"})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        used = set(getattr(item, "fixturenames", ()))  # the whole closure, indirect ones too
        module = item.path.name
        name = getattr(item, "originalname", item.name)
        if (
            used & REAL_DATA_FIXTURES
            or used & REAL_DATA_MODULE_FIXTURES.get(module, frozenset())
            or f"{module}::{name}" in REAL_DATA_TESTS
        ):
            item.add_marker(pytest.mark.real_data)


# ================================================================== end real_data marker ==


# =====================================================================================
# A tiny `grip fit` config on the synthetic dataset (entry-point tests of fit, seeds, submit)
# =====================================================================================


def tiny_fit_config(data_dir: Path, runs_dir: Path, **trainer: object) -> dict:
    """A seconds-long GRIP++ fit on ``data_dir``: 8 channels, one block, one Seq2Seq."""
    return {
        "run": {"name": "tiny", "dir": str(runs_dir), "loggers": ["csv"]},
        "trainer": {"accelerator": "cpu", "max_epochs": 1, "enable_progress_bar": False,
                    "enable_model_summary": False, "log_every_n_steps": 1, **trainer},
        "model": {"net": {"class_path": "grip_lightning.models.GripPP",
                          "init_args": {"hidden_channels": 8, "r": 2, "num_seq2seq": 1,
                                        "num_blocks": 1}},
                  "plot_scenes": 0},
        "data": {"data_dir": str(data_dir), "batch_size": 16, "eval_batch_size": 16},
    }


# =====================================================================================
# The parser `grip fit` builds, for tests of config files (ablation rows, study overlays)
# =====================================================================================


class _ParserBuilt(Exception):
    pass


@pytest.fixture(scope="session")
def fit_parser():
    """The parser ``grip fit`` builds (GripCLI, as run_lightning_cli sets it up), stopped
    before it parses anything: built once, it resolves a config in well under a second."""
    from grip_lightning.train import cli as train_cli

    class ParserOnly(train_cli.GripCLI):
        def parse_arguments(self, parser, args):  # noqa: ANN001, ANN202
            raise _ParserBuilt(parser)

    with pytest.raises(_ParserBuilt) as built:
        train_cli.run_lightning_cli(["fit"], cli_class=ParserOnly)
    return built.value.args[0]


def parsed_fit_config(parser, *configs: Path) -> dict:  # noqa: ANN001
    """``grip fit --config A --config B ...`` as ``fit_parser`` resolves it, flattened to
    ``"a.b.c" -> value`` (what an overlay composes to)."""
    from grip_lightning.experiments.compare import flatten

    args = ["fit"] + [a for c in configs for a in ("--config", str(c))]
    return flatten(parser.parse_args(args).fit.as_dict())


# =====================================================================================
# `grip VERB ...` in this process: entry-point tests that are not about the process
# boundary (each `grip` subprocess pays seconds of torch/lightning import). Tests of what
# only a process shows (SIGKILL, DDP's launcher, several workers, wandb's own service)
# keep their subprocess.
# =====================================================================================


def grip_in_process(argv: list, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``grip ARGV`` through ``grip_lightning.cli.main.main``, as the console script runs it:
    (exit status, stdout, stderr). What a fit leaves in the process is put back afterwards:
    ``os.environ`` (seed_everything's PL_GLOBAL_SEED, wandb's variables), torch's thread
    count (set to what a ``grip`` subprocess of this test process would get), an open wandb
    run. Output printed before the call is dropped from what is returned."""
    import sys

    import torch

    from grip_lightning.cli.main import main

    capsys.readouterr()
    environ, threads = dict(os.environ), torch.get_num_threads()
    omp = os.environ.get("OMP_NUM_THREADS", "")
    torch.set_num_threads(int(omp) if omp.isdigit() and int(omp) > 0 else threads)
    try:
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as e:  # argparse, LightningCLI and grip's one-line errors
            if e.code is not None and not isinstance(e.code, int):
                print(e.code, file=sys.stderr)  # what the interpreter prints on exit
            rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        wandb = sys.modules.get("wandb")
        if wandb is not None and getattr(wandb, "run", None) is not None:
            wandb.finish()
        os.environ.clear()
        os.environ.update(environ)
        torch.set_num_threads(threads)
    out = capsys.readouterr()
    return int(rc or 0), out.out, out.err


# ============================================================ end grip in this process ==
