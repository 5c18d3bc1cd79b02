"""Damaged prepared data given to ``grip evaluate`` / ``grip predict`` / ``grip fit`` /
``grip export-gt``, and outputs aimed at what a command reads: one ``grip: error:`` line,
exit status 2, and every file that was there before byte-identical after.

Each row runs in-process (``grip_in_process``) against a fresh copy of the synthetic prepared
folder (``synthetic_scenes``, tests/conftest.py) plus files made from it: ground truth,
scored objects and a constant-velocity submission of its test split. A row's ``setup``
makes its one defect in the copy: a truncated, empty or foreign split file, a split whose
columns are not the contract's, a manifest.json that is not JSON, not an object or lacks
what the readers need; or an output path inside the prepared folder or on an input.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import lightning.pytorch  # noqa: F401 (imported before capsys: its log handler keeps the
import pyarrow as pa  # stderr it was made with, and a later test's would be closed)
import pyarrow.parquet as pq
import pytest
import yaml
from conftest import grip_in_process, tiny_fit_config
from reliability_harness import Case, assert_unchanged, check_error, snapshot

from grip_lightning.data.contract import load_split
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.eval.submission import export_ground_truth, write_submission


@pytest.fixture(scope="module")
def world(synthetic_scenes: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``data/`` (the prepared folder), ``files/`` (test_gt.txt, test_objects.txt, pred.txt
    of its test split) and ``fit.yaml`` (a seconds-long fit on ``data/``, never finished
    here: every row stops it before the first step)."""
    w = tmp_path_factory.mktemp("data_world")
    shutil.copytree(synthetic_scenes, w / "data")
    arrays = load_split(w / "data", "test")
    (w / "files").mkdir()
    export_ground_truth(arrays, w / "files", "test")
    rows = Predictor.from_model("constant_velocity", arrays.history,
                                arrays.steps - arrays.history).predict_split(arrays)
    write_submission(rows, w / "files" / "pred.txt")
    cfg = tiny_fit_config(Path("{w}") / "data", Path("{w}") / "runs")
    (w / "fit.yaml").write_text(yaml.safe_dump(cfg))
    return w


# ------------------------------------------------------------------ defects (setups)
def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def write(path: Path, text: str) -> None:
    path.write_text(text)


def manifest_edit(w: Path, **changes: object) -> None:
    p = w / "data" / "manifest.json"
    m = json.loads(p.read_text())
    for k, v in changes.items():
        if v is None:
            m.pop(k, None)
        else:
            m[k] = v
    p.write_text(json.dumps(m))


def replace_column(path: Path, name: str, column: Callable[[pa.Table], pa.Array]) -> None:
    """``path`` rewritten with column ``name`` replaced by ``column(table)``."""
    t = pq.read_table(path)
    pq.write_table(t.set_column(t.column_names.index(name), name, column(t)), path)


def as_plain_lists(t: pa.Table) -> pa.Array:
    """x as variable-length lists (not the contract's fixed-size ones)."""
    col = t.column("x").combine_chunks()
    return pa.array(col.to_pylist(), type=pa.list_(pa.float64()))


def ids_as_text(t: pa.Table) -> pa.Array:
    return pa.array([str(v) for v in t.column("agent_id").to_pylist()])


def fix_fit_config(w: Path) -> None:
    """fit.yaml's ``{w}`` filled in with this case's copy."""
    p = w / "fit.yaml"
    p.write_text(p.read_text().replace("{w}", str(w)))


def nothing(w: Path) -> None:
    pass


EVAL = ("evaluate", "--model", "constant_velocity", "--data", "{w}/data", "--split", "test")
PREDICT = ("predict", "--model", "constant_velocity", "--data", "{w}/data", "--split", "test",
           "--out", "{w}/pred.parquet")
FIT = ("fit", "--config", "{w}/fit.yaml")
FILES = ("--pred", "{w}/files/pred.txt", "--gt", "{w}/files/test_gt.txt", "--objects",
         "{w}/files/test_objects.txt")

PARQUET = r"not a readable Parquet file .*expected a Parquet file of the scene contract"
NOT_JSON = r"manifest\.json: not valid JSON .*expected the manifest\.json that grip prepare"
INSIDE = r"is inside the prepared dataset folder .*/data \(its files belong to grip prepare"
INPUT = r"is an input of this command \(.*\); writing there would destroy it"

#: (case, setup) rows; ``{w}`` is the case's copy of the world
CASES: list[tuple[Case, Callable[[Path], None]]] = [
    # 1. a split file that is not readable Parquet
    (Case("evaluate: test.parquet truncated", EVAL, 2, rf"data/test\.parquet: {PARQUET}"),
     lambda w: truncate(w / "data" / "test.parquet")),
    (Case("predict: test.parquet truncated", PREDICT, 2, rf"data/test\.parquet: {PARQUET}"),
     lambda w: truncate(w / "data" / "test.parquet")),
    (Case("predict: test.parquet cut to its first 10 bytes", PREDICT, 2,
          rf"data/test\.parquet: {PARQUET}"),
     lambda w: truncate(w / "data" / "test.parquet", 10 / (w / "data" / "test.parquet")
                        .stat().st_size)),
    (Case("evaluate: test.parquet empty", EVAL, 2, rf"data/test\.parquet: {PARQUET}"),
     lambda w: write(w / "data" / "test.parquet", "")),
    (Case("predict: test.parquet is text", PREDICT, 2, rf"data/test\.parquet: {PARQUET}"),
     lambda w: write(w / "data" / "test.parquet", "scene_id,x,y\n1,2,3\n")),
    (Case("export-gt: test.parquet truncated",
          ("export-gt", "--data", "{w}/data", "--split", "test", "--out", "{w}/gt"), 2,
          rf"data/test\.parquet: {PARQUET}"),
     lambda w: truncate(w / "data" / "test.parquet")),
    (Case("fit: train.parquet truncated", FIT, 2, rf"data/train\.parquet: {PARQUET}"),
     lambda w: (fix_fit_config(w), truncate(w / "data" / "train.parquet"))),
    # 2. readable Parquet that is not the contract
    (Case("evaluate: x as plain lists", EVAL, 2,
          r"data/test\.parquet: column x has type list<\w+: double> \(expected a fixed-size "
          r"list per agent\)"),
     lambda w: replace_column(w / "data" / "test.parquet", "x", as_plain_lists)),
    (Case("predict: agent_id as text", PREDICT, 2,
          r"data/test\.parquet: column agent_id has type string; expected a Parquet file"),
     lambda w: replace_column(w / "data" / "test.parquet", "agent_id", ids_as_text)),
    # 3. a manifest.json that is not grip's
    (Case("evaluate: manifest.json truncated", EVAL, 2, NOT_JSON),
     lambda w: truncate(w / "data" / "manifest.json")),
    (Case("predict: manifest.json empty", PREDICT, 2, NOT_JSON),
     lambda w: write(w / "data" / "manifest.json", "")),
    (Case("predict: manifest.json is binary", PREDICT, 2, NOT_JSON),
     lambda w: (w / "data" / "manifest.json").write_bytes(b"\xff\xfe\x00garbage")),
    (Case("evaluate: manifest.json is a list", EVAL, 2,
          r"manifest\.json: holds a JSON list, not an object; expected the manifest\.json"),
     lambda w: write(w / "data" / "manifest.json", "[1, 2]")),
    (Case("evaluate: manifest.json without history", EVAL, 2,
          r"manifest\.json: history is nothing \(expected an integer >= 1\)"),
     lambda w: manifest_edit(w, history=None)),
    (Case("predict: manifest.json with history as text", PREDICT, 2,
          r"manifest\.json: history is \"6\" \(expected an integer >= 1\)"),
     lambda w: manifest_edit(w, history="6")),
    (Case("evaluate: manifest.json with dt_seconds 0", EVAL, 2,
          r"manifest\.json: dt_seconds is 0 \(expected a number > 0\)"),
     lambda w: manifest_edit(w, dt_seconds=0)),
    (Case("fit: manifest.json truncated", FIT, 2, NOT_JSON),
     lambda w: (fix_fit_config(w), truncate(w / "data" / "manifest.json"))),
    (Case("fit: manifest.json without future", FIT, 2,
          r"manifest\.json: future is nothing \(expected an integer >= 0\)"),
     lambda w: (fix_fit_config(w), manifest_edit(w, future=None))),
    # 4. an output inside the prepared folder, or on an input
    (Case("predict: --out is the split it reads",
          (*PREDICT[:-1], "{w}/data/test.parquet"), 2, rf"data/test\.parquet: {INSIDE}"),
     nothing),
    (Case("predict: --out is another split of the folder",
          (*PREDICT[:-1], "{w}/data/train.parquet"), 2, rf"data/train\.parquet: {INSIDE}"),
     nothing),
    (Case("predict: --out is a new file in the folder",
          (*PREDICT[:-1], "{w}/data/forecast.txt"), 2, rf"data/forecast\.txt: {INSIDE}"),
     nothing),
    (Case("predict: --out is the manifest, spelled with ..",
          (*PREDICT[:-1], "{w}/files/../data/manifest.json"), 2, INSIDE),
     nothing),
    (Case("predict: --out in a folder below the prepared one",
          (*PREDICT[:-1], "{w}/data/sub/p.parquet"), 2, rf"sub/p\.parquet: {INSIDE}"),
     nothing),
    (Case("export-gt: --out is the prepared folder",
          ("export-gt", "--data", "{w}/data", "--split", "test", "--out", "{w}/data"), 2,
          rf"data: {INSIDE}"),
     nothing),
    (Case("export: --out is the checkpoint it exports",
          ("export", "--ckpt", "{w}/files/pred.txt", "--format", "onnx", "--out",
           "{w}/files/pred.txt"), 2, rf"files/pred\.txt: {INPUT}"),
     nothing),
    (Case("plot errors: --out in the prepared folder",
          ("plot", "errors", "--model", "constant_velocity", "--data", "{w}/data", "--split",
           "test", "--out", "{w}/data/errors.png"), 2, rf"data/errors\.png: {INSIDE}"),
     nothing),
    (Case("plot scenes: --out folder in the prepared folder",
          ("plot", "scenes", "--model", "constant_velocity", "--data", "{w}/data", "--split",
           "test", "--out", "{w}/data/figs"), 2, rf"data/figs: {INSIDE}"),
     nothing),
    (Case("evaluate: --json in the prepared folder", (*EVAL, "--json", "{w}/data/ev.json"),
          2, rf"data/ev\.json: {INSIDE}"),
     nothing),
    (Case("evaluate: --json is the --pred file", ("evaluate", *FILES, "--json",
                                                  "{w}/files/pred.txt"), 2,
          rf"files/pred\.txt: {INPUT}"),
     nothing),
    (Case("evaluate: --json is the ground truth, spelled with ..",
          ("evaluate", *FILES, "--json", "{w}/data/../files/test_gt.txt"), 2, INPUT),
     nothing),
    (Case("evaluate: --json is a link to the objects file",
          ("evaluate", *FILES, "--json", "{w}/objects-link.txt"), 2,
          rf"objects-link\.txt: {INPUT}"),
     lambda w: (w / "objects-link.txt").symlink_to(w / "files" / "test_objects.txt")),
]


def run_case(case: Case, w: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    argv = [a.replace("{w}", str(w)) for a in case.argv]
    return grip_in_process(argv, capsys)


@pytest.mark.parametrize(("case", "setup"), CASES, ids=[c.id for c, _ in CASES])
def test_damaged_data_and_misplaced_outputs_are_refused(case, setup, world, tmp_path, capsys):
    w = tmp_path / "w"
    shutil.copytree(world, w, symlinks=True)
    setup(w)
    before = snapshot(w)
    rc, _, err = run_case(case, w, capsys)
    check_error(rc, err, case)
    assert_unchanged(before, snapshot(w))
    for p in ("pred.parquet", "gt"):
        assert not (w / p).exists(), f"{case.id}: {p} written"


def test_the_same_commands_work_on_the_undamaged_copy(world, tmp_path, capsys):
    """The rows' commands are right: on the intact copy they run (fit is left out: the
    rows stop it before any step; its own tests run it)."""
    w = tmp_path / "w"
    shutil.copytree(world, w, symlinks=True)
    for argv in (EVAL, PREDICT, ("export-gt", "--data", "{w}/data", "--split", "test",
                                  "--out", "{w}/gt"),
                 ("evaluate", *FILES, "--json", "{w}/ev.json")):
        rc, _, err = run_case(Case("ok", argv, 0), w, capsys)
        assert rc == 0, (argv, err)
    assert (w / "pred.parquet").is_file() and (w / "gt" / "test_gt.txt").is_file()
    assert json.loads((w / "ev.json").read_text())["metrics"]
