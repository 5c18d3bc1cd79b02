"""Bad models, bad on-line histories and bad ``--out`` paths: one ``grip: error: FILE: ...``
line and exit status 2 (or a clear exception in the Python API), nothing half-written."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from torch import nn

from grip_lightning.cli.main import main
from grip_lightning.data.graph import GraphConfig
from grip_lightning.data.online import scene_arrays
from grip_lightning.deploy.errors import HistoryError, ModelError
from grip_lightning.deploy.export import ExportError, export
from grip_lightning.deploy.exported import ExportedNet, load_exported
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.models import GripPP
from grip_lightning.train.module import GripModule
from grip_lightning.util.errors import GripError


def grip(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """``grip ARGV`` in this process: (exit status, stderr)."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # _usage_error and argparse exit this way
        rc = int(e.code)
    return rc, capsys.readouterr().err


def save_ckpt(path: Path, net: nn.Module, graph: dict | None = None) -> Path:
    module = GripModule(net)
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": graph or {"d_close": 12.0}}, path)
    return path


@pytest.fixture(scope="module")
def good_ckpt(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    net = GripPP(hidden_channels=8, r=2, num_seq2seq=1, num_blocks=1)
    return save_ckpt(tmp_path_factory.mktemp("ckpt") / "good.ckpt", net)


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (Path.touch, (self.marker,))


def _corrupt(kind: str, good: Path, folder: Path) -> Path:
    path = folder / f"{kind}.ckpt"
    data = good.read_bytes()
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif kind == "random":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "tensor":
        torch.save(torch.zeros(3), path)
    elif kind == "foreign_class":  # weights-only data, but rebuilding would call os.system
        torch.save({"state_dict": {}, "hyper_parameters": {"net": {
            "class_path": "os.system", "init_args": {"command": f"touch {folder}/RAN"}}}}, path)
    elif kind == "wrong_shapes":
        net = GripPP(hidden_channels=8, r=2, num_seq2seq=1, num_blocks=1)
        ckpt = torch.load(good, weights_only=True)
        ckpt["state_dict"] = {k: torch.zeros(1) for k in GripModule(net).state_dict()}
        torch.save(ckpt, path)
    elif kind == "malicious":
        torch.save({"x": _Evil(folder / "RAN")}, path)
    return path


@pytest.mark.parametrize("kind, pattern", [
    ("empty", "empty file"),
    ("truncated", "not a readable checkpoint"),
    ("random", "not a checkpoint that loads weights-only"),
    ("tensor", "not a checkpoint of grip fit"),
    ("foreign_class", "is not one of grip's nets"),
    ("wrong_shapes", "does not rebuild its model"),
    ("malicious", "not a checkpoint that loads weights-only"),
])
def test_corrupt_checkpoint_is_a_model_error_and_runs_nothing(kind, pattern, good_ckpt,
                                                              tmp_path):
    path = _corrupt(kind, good_ckpt, tmp_path)
    with pytest.raises(ModelError, match=pattern) as info:
        Predictor.from_checkpoint(path)
    assert str(info.value).startswith(f"{path}: ")
    assert "\n" not in str(info.value) and "weights_only` set to `False" not in str(info.value)
    assert isinstance(info.value, GripError)  # what grip main prints as one line
    assert isinstance(info.value, ValueError)  # as the Predictor's checks always were
    assert not (tmp_path / "RAN").exists()


@pytest.mark.parametrize("verb", ["predict", "evaluate", "plot", "export"])
def test_cli_corrupt_checkpoint_one_line(verb, good_ckpt, synthetic_scenes, tmp_path, capsys):
    bad = _corrupt("truncated", good_ckpt, tmp_path)
    out = tmp_path / "out"
    argv = {
        "predict": ["predict", "--ckpt", bad, "--out", out / "p.parquet"],
        "evaluate": ["evaluate", "--ckpt", bad],
        "plot": ["plot", "scenes", "--ckpt", bad, "--out", out],
        "export": ["export", "--ckpt", bad, "--format", "onnx", "--out", out / "m.onnx"],
    }[verb]
    rc, err = grip([*argv, "--data", synthetic_scenes], capsys)
    assert rc == 2
    assert err.startswith(f"grip: error: {bad}: not a readable checkpoint") and err.count("\n") == 1
    assert not out.exists()


def _tiny_exports(folder: Path) -> dict[str, Path]:
    """Small but real files of each format (torch.jit / torch.export of a Linear, an ONNX
    graph made with onnx.helper), for truncating."""
    import onnx
    from onnx import TensorProto, helper

    lin = nn.Linear(2, 2).eval()
    x = torch.zeros(1, 2)
    torch.jit.save(torch.jit.trace(lin, x), folder / "full.ts")
    torch.export.save(torch.export.export(lin, (x,)), folder / "full.pt2")
    node = helper.make_node("Identity", ["a"], ["b"])
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("a", TensorProto.FLOAT,
                                                                           [1])],
                              [helper.make_tensor_value_info("b", TensorProto.FLOAT, [1])])
    onnx.save(helper.make_model(graph), folder / "full.onnx")
    return {s: folder / f"full{s}" for s in (".ts", ".pt2", ".onnx")}


@pytest.fixture(scope="module")
def tiny_exports(tmp_path_factory) -> dict[str, Path]:
    """``_tiny_exports`` made once for the module's tests (they read them, never write)."""
    return _tiny_exports(tmp_path_factory.mktemp("exports"))


@pytest.mark.parametrize("suffix", [".onnx", ".ts", ".pt2"])
@pytest.mark.parametrize("how", ["truncated", "empty", "random"])
def test_corrupt_exported_file_is_a_model_error(suffix, how, tiny_exports, tmp_path):
    full = tiny_exports[suffix]
    data = full.read_bytes()
    bad = tmp_path / f"bad{suffix}"
    bad.write_bytes({"truncated": data[: len(data) // 3], "empty": b"",
                     "random": np.random.default_rng(1).bytes(3000)}[how])
    with pytest.raises(ModelError) as info:
        Predictor.from_exported(bad)
    assert str(info.value).startswith(f"{bad}: ") and "\n" not in str(info.value)


@pytest.mark.parametrize("verb", ["predict", "evaluate"])
@pytest.mark.parametrize("suffix", [".onnx", ".ts", ".pt2"])
def test_cli_truncated_exported_file(verb, suffix, tiny_exports, synthetic_scenes, tmp_path,
                                    capsys):
    data = tiny_exports[suffix].read_bytes()
    bad = tmp_path / f"bad{suffix}"
    bad.write_bytes(data[: len(data) // 2])
    argv = ["predict", "--out", tmp_path / "p.parquet"] if verb == "predict" else ["evaluate"]
    rc, err = grip([*argv, "--ckpt", bad, "--data", synthetic_scenes], capsys)
    assert rc == 2 and err.startswith(f"grip: error: {bad}: not a loadable") and err.count(
        "\n") == 1
    assert not (tmp_path / "p.parquet").exists()


def test_pt2_agent_cap_is_a_model_error(tmp_path):
    net = ExportedNet(lambda *a: a[0], {"max_agent_slots": 2}, tmp_path / "m.pt2")
    net(torch.zeros(1, 2, 6, 2))
    with pytest.raises(ModelError, match="3 agent slots, but this file takes at most 2"):
        net(torch.zeros(1, 3, 6, 2))


def test_exported_metadata_not_json(tmp_path):
    lin = torch.jit.trace(nn.Linear(2, 2), torch.zeros(1, 2))
    path = tmp_path / "m.ts"
    torch.jit.save(lin, path, _extra_files={"grip_lightning.json": "{oops"})
    with pytest.raises(ModelError, match="metadata is not JSON"):
        load_exported(path)


@pytest.mark.parametrize("verb", ["predict", "evaluate", "plot"])
def test_ngsim_checkpoint_on_apolloscape_data(verb, synthetic_scenes, tmp_path, capsys):
    ckpt = save_ckpt(tmp_path / "ngsim.ckpt", GripPP(history=15, future=25, hidden_channels=8,
                                                     r=2, num_seq2seq=1, num_blocks=1),
                     {"d_close": 7.62, "max_agents": 32})
    argv = {"predict": ["predict", "--out", tmp_path / "p.parquet"], "evaluate": ["evaluate"],
            "plot": ["plot", "scenes", "--out", tmp_path / "fig"]}[verb]
    rc, err = grip([*argv, "--ckpt", ckpt, "--data", synthetic_scenes], capsys)
    assert rc == 2
    assert err == (f"grip: error: {ckpt}: the model observes 15 steps but the data has "
                   "history 6 (a model of another dataset?)\n")
    assert not (tmp_path / "p.parquet").exists() and not (tmp_path / "fig").exists()


def test_other_future_is_refused(synthetic_scenes):
    from grip_lightning.data.contract import load_split

    p = Predictor(GripPP(history=6, future=12, hidden_channels=8, r=2, num_seq2seq=1,
                         num_blocks=1), source="m.ckpt")
    with pytest.raises(ModelError, match="m.ckpt: the model predicts 12 steps but the data "
                       "has 6 future steps"):
        p.predict_split(load_split(synthetic_scenes, "test"))


# -- the on-line history ------------------------------------------------------------------

@pytest.fixture(scope="module")
def online() -> Predictor:
    torch.manual_seed(0)
    return Predictor(GripPP(hidden_channels=8, r=2, num_seq2seq=1, num_blocks=1).eval(),
                     GraphConfig(d_close=12.0))


def _car(frames: list[int], agent_type: int = 1) -> pl.DataFrame:
    return pl.DataFrame({"agent_id": [1] * len(frames), "frame": frames,
                         "agent_type": [agent_type] * len(frames),
                         "x": [4.0 * i for i in range(len(frames))], "y": [0.0] * len(frames)})


def test_online_frames_stepping_by_two_are_refused(online):
    history = _car([200, 202, 204, 206, 208, 210])
    with pytest.raises(HistoryError, match=r"history frames step by 2 \(frames 206, 208, 210\) "
                       "but frame_step is 1"):
        online.predict(history)
    out = online.predict(history, frame_step=2)  # what the message suggests, when it is so
    assert out["frame"].unique().sort().to_list() == list(range(212, 224, 2))


def test_online_gap_is_an_invalid_step(online):
    """A missed frame is what a prepared scene holds as an invalid step: accepted, and
    read as exactly that (not as another frame rate)."""
    history = _car([200, 201, 202, 204, 205])
    a = scene_arrays(history, 12, 6)
    assert a.valid[0, :6].tolist() == [True, True, True, False, True, True]
    out = online.predict(history)
    assert out.height == 6 and np.isfinite(out["x"].to_numpy()).all()


def test_online_unknown_agent_type_is_refused(online):
    bike = _car([4, 5], agent_type=9).with_columns(pl.lit(7, pl.Int64).alias("agent_id"))
    history = pl.concat([_car([0, 1, 2, 3, 4, 5]), bike])
    with pytest.raises(HistoryError, match=r"agent 7 at frame 4 has agent_type 9 \(expected "
                       r"one of \[1, 2, 3, 4, 5\]\)"):
        online.predict(history)
    assert isinstance(HistoryError("x"), ValueError)
    out = online.predict(history, agent_types=range(10))  # a dataset with other types
    assert sorted(out["agent_id"].unique().to_list()) == [1, 7]


# -- --out paths --------------------------------------------------------------------------

def _quiet_model(synthetic_scenes: Path) -> list:
    return ["--model", "constant_velocity", "--data", synthetic_scenes]


def test_predict_out_is_a_folder(synthetic_scenes, tmp_path, capsys):
    rc, err = grip(["predict", *_quiet_model(synthetic_scenes), "--out", tmp_path], capsys)
    assert rc == 2 and err == f"grip: error: {tmp_path}: is a folder (expected an output file " \
        "path)\n"
    assert list(tmp_path.iterdir()) == []


def test_predict_out_below_a_file(synthetic_scenes, tmp_path, capsys):
    (tmp_path / "f").write_text("keep")
    rc, err = grip(["predict", *_quiet_model(synthetic_scenes), "--out",
                    tmp_path / "f" / "sub" / "p.txt"], capsys)
    assert rc == 2 and err.startswith(f"grip: error: {tmp_path / 'f'}: is a file (expected a "
                                      "folder")
    assert (tmp_path / "f").read_text() == "keep" and len(list(tmp_path.iterdir())) == 1


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="root writes anywhere: the permission bits do not stop it")
def test_predict_out_not_writable(synthetic_scenes, tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        rc, err = grip(["predict", *_quiet_model(synthetic_scenes), "--out",
                        locked / "p.parquet"], capsys)
    finally:
        locked.chmod(0o700)
    assert rc == 2 and err.startswith(f"grip: error: {locked}: permission denied")
    assert list(locked.iterdir()) == []


def test_write_time_oserror_is_one_line(synthetic_scenes, tmp_path, capsys, monkeypatch):
    """What the up-front check cannot see (a full disk, a permission turned meanwhile)."""
    import grip_lightning.util.atomic as atomic

    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(atomic.tempfile, "mkstemp", refuse)
    out = tmp_path / "p.parquet"
    rc, err = grip(["predict", *_quiet_model(synthetic_scenes), "--out", out], capsys)
    assert rc == 2 and err == f"grip: error: {out}: cannot write (Permission denied)\n"
    assert not out.exists()


def test_plot_scenes_out_is_a_file(synthetic_scenes, tmp_path, capsys):
    (tmp_path / "figs").write_text("keep")
    rc, err = grip(["plot", "scenes", *_quiet_model(synthetic_scenes), "--out",
                    tmp_path / "figs"], capsys)
    assert rc == 2 and err == f"grip: error: {tmp_path / 'figs'}: is a file (expected an " \
        "output folder)\n"
    assert (tmp_path / "figs").read_text() == "keep"


def test_plot_errors_out_is_a_folder(synthetic_scenes, tmp_path, capsys):
    rc, err = grip(["plot", "errors", *_quiet_model(synthetic_scenes), "--out", tmp_path],
                   capsys)
    assert rc == 2 and err.startswith(f"grip: error: {tmp_path}: is a folder")
    assert list(tmp_path.iterdir()) == []


def test_plot_scenes_target_is_a_folder(synthetic_scenes, tmp_path, capsys):
    target = tmp_path / "scenes_constant_velocity_test.png"
    target.mkdir()
    rc, err = grip(["plot", "scenes", *_quiet_model(synthetic_scenes), "--out", tmp_path],
                   capsys)
    assert rc == 2 and err.startswith(f"grip: error: {target}: is a folder")
    assert [p.name for p in tmp_path.iterdir()] == [target.name]


@pytest.mark.parametrize("where", ["out_is_file", "target_is_folder"])
def test_compare_out_problems(where, tmp_path, capsys):
    out = tmp_path / "cmp"
    if where == "out_is_file":
        out.write_text("keep")
    else:
        (out / "compare.csv").mkdir(parents=True)
    rc, err = grip(["compare", tmp_path / "no_run", "--out", out], capsys)
    assert rc == 2 and err.startswith("grip: error: ")
    assert ("is a file" if where == "out_is_file" else "compare.csv: is a folder") in err
    if where == "target_is_folder":
        assert sorted(p.name for p in out.iterdir()) == ["compare.csv"]


@pytest.mark.parametrize("where", ["folder", "below_file", "suffix"])
def test_export_out_problems_before_any_work(where, good_ckpt, synthetic_scenes, tmp_path,
                                             capsys):
    (tmp_path / "f").write_text("keep")
    out = {"folder": tmp_path, "below_file": tmp_path / "f" / "m.pt2",
           "suffix": tmp_path / "m.onnx"}[where]
    rc, err = grip(["export", "--ckpt", good_ckpt, "--format", "pt2", "--out", out,
                    "--data", synthetic_scenes], capsys)
    assert rc == 2 and err.startswith("grip: error: ") and err.count("\n") == 1
    assert {"folder": "is a folder", "below_file": "is a file",
            "suffix": "name it *.pt2"}[where] in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]


def test_export_api_refuses_a_folder(online, synthetic_scenes, tmp_path):
    from grip_lightning.data.contract import load_split

    (tmp_path / "m.ts").mkdir()
    with pytest.raises(ExportError, match="m.ts: is a folder"):
        export(online, "torchscript", tmp_path / "m.ts", load_split(synthetic_scenes, "test"))
    assert [p.name for p in tmp_path.iterdir()] == ["m.ts"]


# -- checkpoints that load but are broken ------------------------------------------------------
def _edited_ckpt(good: Path, path: Path, edit) -> Path:  # noqa: ANN001
    ckpt = torch.load(good, weights_only=True)
    edit(ckpt["state_dict"])
    torch.save(ckpt, path)
    return path


@pytest.mark.parametrize("edit, pattern", [
    (lambda sd: sd.pop("net.lift.weight"), r"missing weights: net\.lift\.weight"),
    (lambda sd: sd.update({"net.extra.weight": torch.zeros(2)}),
     r"weights of no layer of this model: net\.extra\.weight"),
])
def test_checkpoint_with_missing_or_extra_weights_is_refused(edit, pattern, good_ckpt,
                                                             tmp_path):
    """A checkpoint must rebuild the whole model: a missing tensor would leave a freshly
    initialised layer forecasting, with exit status 0."""
    bad = _edited_ckpt(good_ckpt, tmp_path / "bad.ckpt", edit)
    with pytest.raises(ModelError,
                       match=rf"bad\.ckpt: the checkpoint does not rebuild .*{pattern}"):
        Predictor.from_checkpoint(bad)


def _nan_ckpt(good: Path, path: Path) -> Path:
    def poison(sd: dict) -> None:
        for v in sd.values():
            if v.is_floating_point():
                v.fill_(float("nan"))
    return _edited_ckpt(good, path, poison)


def test_nan_weights_are_a_model_error_not_a_forecast(good_ckpt, synthetic_scenes, tmp_path,
                                                      capsys):
    """NaN forecasts are refused before they reach a file or a metric, and a failed run
    leaves the earlier good output as it was."""
    from grip_lightning.data.contract import load_split

    bad = _nan_ckpt(good_ckpt, tmp_path / "nan.ckpt")
    p = Predictor.from_checkpoint(bad)
    with pytest.raises(ModelError, match=r"nan\.ckpt: the model's forecast is NaN or infinite"):
        p.predict_split(load_split(synthetic_scenes, "test"))
    with pytest.raises(ModelError, match="NaN or infinite"):  # the one-scene path too
        p.predict(_car(list(range(200, 206))))
    for out in ("keep.txt", "keep.parquet"):
        (tmp_path / out).write_text("earlier good output\n")
        rc, err = grip(["predict", "--ckpt", bad, "--data", synthetic_scenes, "--split", "test",
                        "--out", tmp_path / out], capsys)
        assert rc == 2 and "NaN or infinite" in err and err.count("\n") == 1
        assert (tmp_path / out).read_text() == "earlier good output\n"
    rc, err = grip(["evaluate", "--ckpt", bad, "--data", synthetic_scenes], capsys)
    assert rc == 2 and "nan.ckpt: the model's forecast is NaN" in err


@pytest.mark.parametrize("fmt, out", [("apolloscape", "p.parquet"), ("parquet", "p.txt")])
def test_predict_format_the_readers_cannot_read_back(fmt, out, synthetic_scenes, tmp_path,
                                                     capsys):
    (tmp_path / out).write_text("earlier good output\n")
    rc, err = grip(["predict", *_quiet_model(synthetic_scenes), "--format", fmt, "--out",
                    tmp_path / out], capsys)
    assert rc == 2 and f"--format {fmt} into a {Path(out).suffix} file" in err
    assert (tmp_path / out).read_text() == "earlier good output\n"


# -- bad flag values and paths: one line before any work ----------------------------------------
@pytest.mark.parametrize("argv, named", [
    (["predict", "--batch_size", "0", "--out", "p.parquet"],
     "--batch_size: expected an integer >= 1, got '0'"),
    (["predict", "--batch_size", "-3", "--out", "p.parquet"],
     "--batch_size: expected an integer >= 1, got '-3'"),
    (["evaluate", "--batch_size", "abc"], "--batch_size: expected an integer >= 1, got 'abc'"),
    (["predict", "--eval_rotations", "1000000", "--out", "p.parquet"],
     "--eval_rotations: expected an integer from 1 to 360"),
    (["plot", "scenes", "--cols", "0", "--out", "ps"], "--cols: expected an integer >= 1"),
    (["plot", "scenes", "--n", "-2", "--out", "ps"], "--n: expected an integer >= 1"),
    (["plot", "errors", "--batch_size", "0", "--out", "e.png"], "--batch_size: expected"),
])
def test_counts_below_one_are_refused_in_one_line(argv, named, synthetic_scenes, tmp_path,
                                                 capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, err = grip([*argv, *_quiet_model(synthetic_scenes)], capsys)
    assert rc == 2 and err.startswith(f"grip: error: {argv[0]}") and named in err
    assert not err.startswith("grip: error: grip")
    assert err.count("\n") == 1 and not list(tmp_path.iterdir())


def test_usage_errors_are_one_line(capsys):
    for argv in (["nosuchverb"], ["predict"], ["evaluate", "--precision", "64"]):
        rc, err = grip(argv, capsys)
        assert rc == 2 and err.startswith("grip: error: ") and err.count("\n") == 1, err
        assert not err.startswith("grip: error: grip"), err  # the tool's name once


def test_empty_split_is_an_error_in_every_verb(tmp_path, capsys):
    """A split grip prepare put no window into: no empty file, blank plot or metric."""
    from grip_lightning.prep import table

    rows = [f"{f},{a},{a * 3 + 0.5 * f},{a}" for a in range(1, 4) for f in range(30)]
    (tmp_path / "t.csv").write_text("frame,agent,x,y\n" + "\n".join(rows) + "\n")
    opts = table.Options(name="d", frame="frame", agent="agent", x="x", y="y", units="m",
                         dt=0.5, history=6, future=6, val_frac=0.0, test_frac=0.2)
    table.prepare([tmp_path / "t.csv"], tmp_path, opts, progress=False)
    data = ["--model", "constant_velocity", "--data", tmp_path / "d", "--split", "val"]
    for argv in (["predict", "--out", tmp_path / "o" / "e.parquet"],
                 ["export-gt", "--out", tmp_path / "o"],
                 ["plot", "scenes", "--out", tmp_path / "o"],
                 ["plot", "errors", "--out", tmp_path / "o" / "e.png"], ["evaluate"]):
        args = [a for a in data if argv[0] != "export-gt" or a not in (
            "--model", "constant_velocity")]
        rc, err = grip([*argv, *args], capsys)
        assert rc == 2 and "val.parquet: split 'val' has no scenes" in err, (argv, err)
        assert err.count("\n") == 1 and not (tmp_path / "o").exists()


def test_export_gt_paths_checked_before_writing(synthetic_scenes, tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    rc, err = grip(["export-gt", "--data", synthetic_scenes, "--split", "val", "--out",
                    tmp_path / "afile"], capsys)
    assert rc == 2 and "afile: is a file (expected an output folder)" in err
    (tmp_path / "g" / "val_objects.txt").mkdir(parents=True)  # the second file's place
    rc, err = grip(["export-gt", "--data", synthetic_scenes, "--split", "val", "--out",
                    tmp_path / "g"], capsys)
    assert rc == 2 and "val_objects.txt: is a folder" in err
    assert sorted(p.name for p in (tmp_path / "g").iterdir()) == ["val_objects.txt"]
    rc, err = grip(["export-gt", "--data", synthetic_scenes, "--split", "submit", "--out",
                    tmp_path / "s"], capsys)
    assert rc == 2 and "submit.parquet: scene" in err and "has no object at future step" in err


def test_evaluate_json_into_a_folder_is_refused_before_scoring(synthetic_scenes, tmp_path,
                                                               capsys):
    rc, err = grip(["evaluate", *_quiet_model(synthetic_scenes), "--json", tmp_path], capsys)
    assert rc == 2 and "is a folder (expected an output file path)" in err
    assert "WSADE" not in capsys.readouterr().out


def test_a_folder_where_a_file_belongs_is_named_a_folder(synthetic_scenes, tmp_path, capsys):
    rc, err = grip(["check-submission", tmp_path, "--data", synthetic_scenes, "--split", "val"],
                   capsys)
    assert rc == 2 and f"{tmp_path}: is a folder, not a file" in err


# -- on-line histories with columns of the wrong kind -------------------------------------------
@pytest.mark.parametrize("edit, pattern", [
    (lambda d: d.with_columns(pl.col("frame") + 0.5), r"column frame holds .*\.5 \(expected whole"),
    (lambda d: d.with_columns(pl.col("agent_type").cast(pl.Float64) + 0.7),
     r"column agent_type holds .* \(expected whole numbers\)"),
    (lambda d: d.with_columns(pl.col("x").cast(pl.String)), r"column x has type String"),
    (lambda d: d.with_columns(pl.lit(True).alias("y")), r"column y has type Boolean"),
    (lambda d: d.with_columns(pl.when(pl.int_range(pl.len()) == 0).then(None)
                              .otherwise(pl.col("agent_id")).alias("agent_id")),
     r"column agent_id is empty on 1 row"),
    (lambda d: d.with_columns(pl.when(pl.int_range(pl.len()) == 0).then(None)
                              .otherwise(pl.col("agent_type")).alias("agent_type")),
     r"column agent_type is empty on 1 row"),
])
def test_online_columns_of_the_wrong_kind(edit, pattern, online):
    rows = pl.DataFrame({"agent_id": [1, 1, 2, 2], "frame": [4, 5, 4, 5],
                         "agent_type": [1, 1, 3, 3], "x": [0.0, 1.0, 5.0, 5.5],
                         "y": [0.0, 0.0, 2.0, 2.0]})
    online.predict(rows)  # the unedited rows are fine
    with pytest.raises(HistoryError, match=pattern):
        online.predict(edit(rows))


def test_online_frame_step_must_be_an_integer(online):
    rows = pl.DataFrame({"agent_id": [1, 1], "frame": [4, 5], "x": [0.0, 1.0], "y": [0.0, 0.0]})
    with pytest.raises(HistoryError, match=r"frame_step=1\.5: expected an integer >= 1"):
        online.predict(rows, frame_step=1.5)
