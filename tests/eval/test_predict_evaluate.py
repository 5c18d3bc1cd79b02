"""predict / export-gt / evaluate / check-submission / plot on real ApolloScape data.

The file-based score is checked against a plain-Python reading of the text files (written
here, independent of the package), and against the torchmetrics on the same predictions.
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from conftest import grip_in_process

from grip_lightning.data.contract import load_split
from grip_lightning.data.graph import GraphConfig
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.eval.evaluate import evaluate_files, evaluate_predictor
from grip_lightning.eval.metrics import ClassErrorPerStep, apollo_stats, combine
from grip_lightning.eval.submission import (
    check_submission,
    export_ground_truth,
    write_submission,
)
from grip_lightning.models import GripPP
from grip_lightning.prep import PrepareError
from grip_lightning.train.module import GripModule

WEIGHTS = {"vehicle": 0.20, "pedestrian": 0.58, "bicycle": 0.22}
CLASS_OF = {1: "vehicle", 2: "vehicle", 3: "pedestrian", 4: "bicycle"}
F = 6


def grip(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "grip_lightning.cli", *args],
                          capture_output=True, text=True, cwd=cwd)


def reference_file_score(pred: Path, gt: Path, objects: Path, future: int = F) -> dict:
    """The official rule read straight off the text files, in plain Python."""
    def frames(path: Path) -> list[tuple[int, dict[int, tuple[int, float, float]]]]:
        out: list = []
        for line in path.read_text().splitlines():
            f = line.split()
            frame, obj, typ = int(f[0]), int(f[1]), int(f[2])
            if not out or out[-1][0] != frame:
                out.append((frame, {}))
            out[-1][1][obj] = (typ, float(f[3]), float(f[4]))
        return out

    g, p = frames(gt), frames(pred)
    scored = [set(map(int, line.split())) for line in objects.read_text().splitlines()]
    sums, counts = defaultdict(float), defaultdict(int)
    fsum, fcount = defaultdict(float), defaultdict(int)
    missing = 0
    for k, (_, objs) in enumerate(g):
        pred_objs = p[k][1] if k < len(p) else {}
        for obj, (typ, x, y) in objs.items():
            if obj not in scored[k // future] or typ not in CLASS_OF:
                continue
            if obj in pred_objs:
                e = math.hypot(pred_objs[obj][1] - x, pred_objs[obj][2] - y)
            else:
                e, missing = 100.0, missing + 1
            c = CLASS_OF[typ]
            sums[c] += e
            counts[c] += 1
            if k % future == future - 1:
                fsum[c] += e
                fcount[c] += 1
    ade = {c: sums[c] / counts[c] for c in WEIGHTS if counts[c]}
    fde = {c: fsum[c] / fcount[c] for c in WEIGHTS if fcount[c]}
    return {
        "wsade": sum(WEIGHTS[c] * v for c, v in ade.items()),
        "wsfde": sum(WEIGHTS[c] * v for c, v in fde.items()),
        **{f"ade_{c}": v for c, v in ade.items()},
        "missing_frames": missing,
    }


@pytest.fixture(scope="module")
def test_split(prepared_apollo):
    return load_split(prepared_apollo, "test")


@pytest.fixture(scope="module")
def grip_ckpt(tmp_path_factory, prepared_apollo) -> Path:
    """An (untrained, perturbed) small GRIP++ saved the way grip fit saves checkpoints."""
    torch.manual_seed(0)
    module = GripModule(GripPP(hidden_channels=8, r=2, num_seq2seq=2, num_blocks=1, hops=2))
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.ckpt"
    dm = {"d_close": 7.5, "hops": 2, "graph_norm": "paper", "alpha": 0.001, "max_agents": 120,
          "history_only": True, "data_dir": str(prepared_apollo)}
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": dm}, path)
    return path


@pytest.fixture(scope="module")
def exported(tmp_path_factory, test_split):
    out = tmp_path_factory.mktemp("gt")
    return export_ground_truth(test_split, out, "test")


def test_checkpoint_carries_graph_options(grip_ckpt):
    p = Predictor.from_checkpoint(grip_ckpt)
    assert p.graph == GraphConfig(d_close=7.5, hops=2, max_agents=120)
    assert not p.net.training


@pytest.mark.parametrize("which", ["cv", "grip"])
def test_file_roundtrip_equals_torchmetrics(which, tmp_path, test_split, exported, grip_ckpt):
    predictor = (Predictor.from_model("constant_velocity", 6, F) if which == "cv"
                 else Predictor.from_checkpoint(grip_ckpt))
    direct = evaluate_predictor(predictor, test_split, batch_size=64)
    pred_file = write_submission(predictor.predict_split(test_split), tmp_path / "pred.txt")
    gt, objects = exported
    ev = evaluate_files(pred_file, gt, objects)
    ref = reference_file_score(pred_file, gt, objects)
    for k in ("wsade", "wsfde", "ade_vehicle", "ade_pedestrian", "ade_bicycle"):
        assert ev.metrics[k] == pytest.approx(ref[k], abs=1e-9)  # same files, same rule
        assert ev.metrics[k] == pytest.approx(direct.metrics[k], abs=1e-4)  # 0.1 mm rounding
    assert ev.counts["missing_objects"] == 0 and ref["missing_frames"] == 0
    assert ev.counts["scored_objects"] == direct.counts["scored_objects"]
    assert ev.counts["sequences"] == test_split.num_scenes
    for c, vals in ev.ade_per_step.items():
        np.testing.assert_allclose(vals, direct.ade_per_step[c], atol=1e-4)


def test_parquet_predictions_score_like_text(tmp_path, test_split, exported):
    predictor = Predictor.from_model("constant_velocity", 6, F)
    rows = predictor.predict_split(test_split)
    rows.write_parquet(tmp_path / "p.parquet")
    text = write_submission(rows, tmp_path / "p.txt")
    a = evaluate_files(tmp_path / "p.parquet", *exported).metrics
    b = evaluate_files(text, *exported).metrics
    assert a["wsade"] == pytest.approx(b["wsade"], abs=1e-4)


def test_constant_velocity_world_predictions(test_split):
    """Step k = last + k * (last - previous), from the raw world positions (not the batch)."""
    rows = Predictor.from_model("constant_velocity", 6, F).predict_split(test_split)
    a = test_split
    scored = int(a.scored.sum())
    assert rows.height == scored * F
    both = a.valid[:, 5] & a.valid[:, 4] & a.scored
    agent = int(np.flatnonzero(both)[3])
    scene = int(np.searchsorted(a.offsets, agent, side="right") - 1)
    vel = a.pos[agent, 5].astype(np.float64) - a.pos[agent, 4]
    mine = rows.filter((pl.col("scene_id") == a.scene_id[scene])
                       & (pl.col("agent_id") == a.agent_id[agent])).sort("step")
    want = a.pos[agent, 5] + np.arange(1, F + 1)[:, None] * vel
    np.testing.assert_allclose(mine.select("x", "y").to_numpy(), want, atol=1e-3)
    assert mine["frame_id"].to_list() == [a.start_frame[scene] + 6 + k for k in range(F)]


def test_missing_and_unscored_predictions(tmp_path, test_split, exported):
    gt, objects = exported
    rows = Predictor.from_model("constant_velocity", 6, F).predict_split(test_split)
    victim = rows.filter(pl.col("agent_type").is_between(1, 4)).row(0, named=True)
    rows = rows.filter(~((pl.col("scene_id") == victim["scene_id"])
                         & (pl.col("agent_id") == victim["agent_id"])))
    # an unscored object (id never used) in the first frame: ignored and counted
    extra = rows.head(1).with_columns(pl.lit(987654, dtype=pl.Int64).alias("agent_id"))
    rows = pl.concat([extra, rows])
    path = write_submission(rows, tmp_path / "pred.txt")
    ev = evaluate_files(path, gt, objects)
    ref = reference_file_score(path, gt, objects)
    assert ev.counts["missing_objects"] == 1
    assert ev.counts["missing_object_frames"] == ref["missing_frames"] > 0
    assert ev.counts["ignored_prediction_lines"] >= 1
    assert ev.metrics["wsade"] == pytest.approx(ref["wsade"], abs=1e-9)
    # a submission that stops early: everything after it is missing
    lines = path.read_text().splitlines()
    short = tmp_path / "short.txt"
    short.write_text("\n".join(lines[: len(lines) // 2]) + "\n")
    ev_short = evaluate_files(short, gt, objects)
    assert ev_short.metrics["wsade"] == pytest.approx(
        reference_file_score(short, gt, objects)["wsade"], abs=1e-9)
    assert ev_short.counts["missing_objects"] > test_split.num_scenes // 3


def _bad(tmp_path: Path, lines: list[str]) -> Path:
    p = tmp_path / "bad.txt"
    p.write_text("\n".join(lines) + "\n")
    return p


@pytest.mark.parametrize("case, pattern", [
    ("columns", r"bad\.txt:3: expected 5 whitespace-separated fields"),
    ("number", r"bad\.txt:3: column x is not a number"),
    ("duplicate", r"bad\.txt:3: object \d+ listed twice in frame"),
    ("wrong_frame", r"bad\.txt:\d+: frame 999999 belongs to no sequence here"),
    ("extra_frame", r"bad\.txt:\d+: frame \d+ belongs to no sequence: the ground truth has"),
])
def test_bad_prediction_files(case, pattern, tmp_path, test_split, exported):
    gt, objects = exported
    lines = Path(gt).read_text().splitlines()
    if case == "columns":
        lines[2] = lines[2] + " 1.0"
    elif case == "number":
        f = lines[2].split()
        f[3] = "abc"
        lines[2] = " ".join(f)
    elif case == "duplicate":
        lines[2] = lines[1]
    elif case == "wrong_frame":  # the whole first frame renumbered
        first = lines[0].split()[0]
        lines = [("999999" + ln[len(first):]) if ln.split()[0] == first else ln
                 for ln in lines]
    else:
        lines = lines + [lines[-1].replace(lines[-1].split()[0], "999999", 1)]
    with pytest.raises(PrepareError, match=pattern):
        evaluate_files(_bad(tmp_path, lines), gt, objects)


def test_evaluate_cli_errors_are_one_line(tmp_path, exported, capsys):
    """The first error through a real ``grip`` process (nothing else reaches its stderr);
    the others through the same entry point in this process."""
    gt, objects = exported
    bad = _bad(tmp_path, ["1 2 3"])
    r = grip("evaluate", "--pred", str(bad), "--gt", str(gt), "--objects", str(objects))
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "bad.txt:1: expected 5" in r.stderr
    rc, _, err = grip_in_process(["evaluate", "--pred", bad, "--gt", gt], capsys)
    assert rc == 2 and "needs --pred, --gt and --objects" in err
    rc, _, err = grip_in_process(["evaluate", "--pred", tmp_path / "nope.txt", "--gt", gt,
                                  "--objects", objects], capsys)
    assert rc == 2 and "nope.txt: file not found" in err
    assert err.strip().count("\n") == 0


@pytest.mark.parametrize("extra, named", [
    (["--device", "cuda"], "--device"),
    (["--precision", "bf16-mixed", "--batch_size", "8"], "--batch_size, --precision"),
    (["--eval_rotations", "2"], "--eval_rotations"),
    (["--split", "val"], "--split"),
])
def test_evaluate_files_refuses_model_only_options(extra, named, tmp_path, test_split,
                                                   exported, capsys):
    """A forecast file is scored as it is: a model option beside --pred would change
    nothing, so it is a mistake named in one line, not silently ignored."""
    gt, objects = exported
    args = ["evaluate", "--pred", gt, "--gt", gt, "--objects", objects]
    rc, _, err = grip_in_process([*args, *extra], capsys)
    assert rc == 2 and f"{named}: for scoring a model" in err and err.strip().count("\n") == 0
    rc, out, _ = grip_in_process(args, capsys)  # the defaults are no mistake
    assert rc == 0 and "WSADE" in out


def test_gt_count_must_match_objects(tmp_path, exported):
    gt, objects = exported
    short = tmp_path / "objects.txt"
    short.write_text("\n".join(Path(objects).read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(PrepareError, match=r"test_gt\.txt: \d+ frames, expected 6 per sequence"):
        evaluate_files(gt, gt, short)


def test_submission_for_official_test_input(tmp_path, prepared_apollo, apollo_raw):
    """Every scored agent of all 415 sequences, 6 frames each, checked against the raw file."""
    submit = load_split(prepared_apollo, "submit")
    path = write_submission(Predictor.from_model("constant_velocity", 6, F)
                            .predict_split(submit), tmp_path / "submit.txt")
    c = check_submission(path, submit)
    assert c["sequences"] == 415
    raw = pl.read_csv(apollo_raw / "prediction_test/prediction_test.txt", separator=" ",
                      has_header=False, new_columns=[f"c{i}" for i in range(10)])
    frames = raw["c0"].unique(maintain_order=True).to_numpy().reshape(-1, 6)
    sub = pl.read_csv(path, separator=" ", has_header=False,
                      new_columns=["frame", "obj", "type", "x", "y"])
    for s in (0, 137, 414):
        last = int(frames[s, -1])
        want = set(raw.filter(pl.col("c0") == last)["c1"].to_list())
        for k in range(1, 7):
            got = sub.filter(pl.col("frame") == last + k)
            assert set(got["obj"].to_list()) == want
    # the check catches a missing line, an unscored object and a wrong type
    lines = path.read_text().splitlines()
    for broken, pattern in (
        (lines[1:], r"lines missing|frames, expected"),
        ([lines[0].replace(lines[0].split()[1], "424242", 1)] + lines[1:], "not scored"),
    ):
        p = _bad(tmp_path, broken)
        with pytest.raises(PrepareError, match=pattern):
            check_submission(p, submit)
    f = lines[0].split()
    f[2] = "5" if f[2] != "5" else "1"
    with pytest.raises(PrepareError, match="has type"):
        check_submission(_bad(tmp_path, [" ".join(f)] + lines[1:]), submit)


def test_class_error_per_step_matches_numpy():
    g = torch.Generator().manual_seed(3)
    b, n, t = 3, 7, 4
    pred, target = torch.randn(b, n, t, 2, generator=g), torch.randn(b, n, t, 2, generator=g)
    valid = torch.rand(b, n, t, generator=g) > 0.3
    scored = torch.rand(b, n, generator=g) > 0.2
    types = torch.randint(0, 6, (b, n), generator=g)
    m = ClassErrorPerStep(t)
    m.update(pred, target, valid, scored, types)
    got = m.compute().numpy()
    err = np.linalg.norm(pred.double().numpy() - target.double().numpy(), axis=-1)
    cls = np.vectorize(lambda v: {1: 0, 2: 0, 3: 1, 4: 2}.get(int(v), -1))(types.numpy())
    for step in range(t):
        for c in range(3):
            sel = valid[:, :, step].numpy() & scored.numpy() & (cls == c)
            want = err[:, :, step][sel].mean() if sel.any() else np.nan
            np.testing.assert_allclose(got[step, c], want, rtol=1e-12)
    # the last step is FDE per class
    st = combine(apollo_stats(pred, target, valid, scored, types))
    np.testing.assert_allclose(got[-1, 1], float(st["fde_pedestrian"]), rtol=1e-12)


def test_cli_predict_export_evaluate_plot(tmp_path, prepared_apollo, grip_ckpt, capsys):
    """``grip predict`` through a real process (the one end-to-end subprocess of these verbs);
    export-gt, evaluate and plot through the same entry point in this process."""
    data = ["--data", str(prepared_apollo), "--split", "test"]
    rc, _, err = grip_in_process(["export-gt", *data, "--out", tmp_path], capsys)
    assert rc == 0, err
    r = grip("predict", "--ckpt", str(grip_ckpt), *data, "--out", str(tmp_path / "p.txt"))
    assert r.returncode == 0 and "format check passed" in r.stdout, r.stderr
    rc, out, err = grip_in_process(["evaluate", "--pred", tmp_path / "p.txt", "--gt",
                                    tmp_path / "test_gt.txt", "--objects",
                                    tmp_path / "test_objects.txt", "--json",
                                    tmp_path / "e.json"], capsys)
    assert rc == 0, err
    rc2, out2, err2 = grip_in_process(["evaluate", "--ckpt", grip_ckpt, *data], capsys)
    assert rc2 == 0, err2
    wsade_files = float(out.split("WSADE=")[1].split()[0])
    wsade_model = float(out2.split("WSADE=")[1].split()[0])
    assert wsade_files == pytest.approx(wsade_model, abs=1.5e-4)
    assert (tmp_path / "e.json").stat().st_size > 0
    rc, out, err = grip_in_process(["plot", "scenes", "--model", "constant_velocity", *data,
                                    "--n", "4", "--out", tmp_path / "figs"], capsys)
    assert rc == 0, err
    assert (tmp_path / "figs" / "scenes_constant_velocity_test.png").stat().st_size > 10_000
    rc, out, err = grip_in_process(["plot", "errors", "--ckpt", grip_ckpt, "--model",
                                    "constant_velocity", *data, "--out",
                                    tmp_path / "figs" / "err.png"], capsys)
    assert rc == 0, err
    assert (tmp_path / "figs" / "err.png").stat().st_size > 10_000
    assert "constant_velocity:" in out and "tiny:" in out


def test_parquet_predictions_are_checked(tmp_path, test_split, exported):
    rows = Predictor.from_model("constant_velocity", 6, F).predict_split(test_split)
    as32 = rows.with_columns(pl.col("x").cast(pl.Float32), pl.col("y").cast(pl.Float32))
    as32.write_parquet(tmp_path / "p32.parquet")
    assert evaluate_files(tmp_path / "p32.parquet", *exported).metrics["wsade"] > 0
    pl.concat([rows.head(1), rows]).write_parquet(tmp_path / "dup.parquet")
    with pytest.raises(PrepareError, match=r"dup\.parquet:2: object \d+ listed twice"):
        evaluate_files(tmp_path / "dup.parquet", *exported)
    rows.with_columns(pl.lit(float("nan")).alias("x")).write_parquet(tmp_path / "nan.parquet")
    with pytest.raises(PrepareError, match="finite"):
        evaluate_files(tmp_path / "nan.parquet", *exported)


def test_outputs_honour_the_umask_and_zero_scored_scenes_are_refused(tmp_path, test_split):
    import os
    from dataclasses import replace

    from grip_lightning.data.contract import ContractError

    path = write_submission(Predictor.from_model("constant_velocity", 6, F)
                            .predict_split(test_split), tmp_path / "s.txt")
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    lo, hi = test_split.offsets[0], test_split.offsets[1]
    scored = test_split.scored.copy()
    scored[lo:hi] = False
    with pytest.raises(ContractError, match="has no scored agent"):
        check_submission(path, replace(test_split, scored=scored))


def test_evaluate_on_a_fold_scores_what_the_fold_run_validates_on(prepared_apollo, grip_ckpt,
                                                                  tmp_path, capsys):
    """``--folds K --fold F`` scores the recordings ``grip fit --folds K`` run F validates
    on (the DataModule's own cut), not a prepared split; wrong combinations are refused."""
    import json

    from grip_lightning.data.datamodule import ScenesDataModule
    from grip_lightning.deploy.predictor import Predictor
    from grip_lightning.eval.evaluate import evaluate_predictor

    dm = ScenesDataModule(data_dir=str(prepared_apollo), folds=3, fold=1, d_close=7.5, hops=2)
    dm.setup("validate")
    fold = dm.arrays("val")
    ckpt = torch.load(grip_ckpt, weights_only=True)  # the same model, as fold run 1 of 3
    ckpt["datamodule_hyper_parameters"].update(folds=3, fold=1)
    fold_ckpt = tmp_path / "fold1.ckpt"
    torch.save(ckpt, fold_ckpt)
    want = evaluate_predictor(Predictor.from_checkpoint(fold_ckpt), fold, 64).as_dict()
    out = tmp_path / "fold.json"
    rc, _, err = grip_in_process(["evaluate", "--ckpt", fold_ckpt, "--data", prepared_apollo,
                                  "--folds", "3", "--fold", "1", "--json", out], capsys)
    assert rc == 0, err
    got = json.loads(out.read_text())
    assert got["counts"] == want["counts"]
    assert got["metrics"]["wsade"] == pytest.approx(want["metrics"]["wsade"], rel=1e-6)
    prepared_val = load_split(prepared_apollo, "val")
    assert fold.num_scenes != prepared_val.num_scenes  # a fold, not the prepared val split
    for ck, extra, named in (
            (fold_ckpt, ["--folds", "3", "--fold", "3"], "--fold 3: expected 0..2"),
            (fold_ckpt, ["--folds", "3", "--fold", "1", "--split", "test"], "drop --split test"),
            (fold_ckpt, ["--fold", "1"], "--fold needs --folds K"),
            # a run of another fold, or of the prepared split, trained on this fold's windows
            (fold_ckpt, ["--folds", "3", "--fold", "0"], "validated on fold 1 of 3"),
            (grip_ckpt, ["--folds", "3", "--fold", "1"], "trained on the prepared train split")):
        rc, _, err = grip_in_process(["evaluate", "--ckpt", ck, "--data", prepared_apollo,
                                      *extra], capsys)
        assert rc == 2 and named in err and err.count("\n") == 1, err
    rc, _, err = grip_in_process(["evaluate", "--model", "constant_velocity", "--data",
                                  prepared_apollo, "--folds", "3", "--fold", "1"], capsys)
    assert rc == 0, err  # a baseline trains on nothing
