"""``--json FILE`` on every verb that prints a result: the same figures as a JSON object,
written whole (``util.atomic``); a path that cannot be one is ``grip: error``, exit 2,
before any work. Cheap inputs: the synthetic scenes, a tiny net, hand-written run folders.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch
import yaml
from conftest import grip_in_process

from grip_lightning.models import GripPP
from grip_lightning.train.module import GripModule

CV = ["--model", "constant_velocity"]


def _json(path: Path) -> dict:
    data = json.loads(path.read_text())
    assert isinstance(data, dict)
    return data


def _ok(argv: list, capsys) -> str:
    rc, out, err = grip_in_process(argv, capsys)
    assert rc == 0, err
    assert "warning" not in err  # the verbs' own spellings are the new ones
    return out


def _refused(argv: list, capsys, says: str) -> None:
    rc, out, err = grip_in_process(argv, capsys)
    assert rc == 2 and err.startswith("grip: error: ") and err.count("\n") == 1, err
    assert says in err, err


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    module = GripModule(GripPP(hidden_channels=8, r=2, num_seq2seq=1, num_blocks=1).eval())
    path = tmp_path_factory.mktemp("ckpt") / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": {"d_close": 12.0}}, path)
    return path


def _run(folder: Path, wsade: list[float], test: float, seed: int, lr: float = 0.001) -> Path:
    """A run folder as grip fit leaves it: metrics.csv (val per epoch, one test row) and
    config.yaml."""
    folder.mkdir(parents=True)
    header = ["epoch", "step", "val/wsade", "val/wsfde", "train/loss_epoch", "test/wsade",
              "test/wsfde"]
    with open(folder / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=header, restval="")
        w.writeheader()
        for e, v in enumerate(wsade):
            w.writerow({"epoch": e, "step": 10 * e + 9, "val/wsade": v, "val/wsfde": 2 * v})
            w.writerow({"epoch": e, "step": 10 * e + 9, "train/loss_epoch": v / 2})
        w.writerow({"epoch": len(wsade), "step": 10 * len(wsade), "test/wsade": test,
                    "test/wsfde": 2 * test})
    config = {"seed_everything": seed, "model": {"lr": lr}, "data": {"seed": seed},
              "run": {"name": folder.name, "dir": str(folder.parent)}}
    (folder / "config.yaml").write_text(yaml.safe_dump(config))
    return folder


# -- each verb ---------------------------------------------------------------------------------
def test_prepare_table(tmp_path, capsys) -> None:
    rows = "".join(f"{f},{a},{f + a}.0,{a}.0\n" for f in range(12) for a in (1, 2))
    (tmp_path / "walk.csv").write_text("frame,agent,x,y\n" + rows)
    argv = ["prepare", "table", "--quiet", "--raw", tmp_path / "walk.csv", "--out",
            tmp_path / "out", "--name", "walk", "--frame", "frame", "--agent", "agent",
            "--x", "x", "--y", "y", "--units", "m", "--dt", "0.1", "--history", "2",
            "--future", "2", "--val_frac", "0", "--test_frac", "0"]
    out = _ok([*argv, "--json", tmp_path / "p.json"], capsys)
    got = _json(tmp_path / "p.json")
    assert got["folder"] == str(tmp_path / "out" / "walk") and got["skipped"] is False
    assert got["splits"]["train"]["scenes"] > 0 and got["splits"]["train"]["bytes"] > 0
    assert f"{got['splits']['train']['scenes']} scenes" in " ".join(out.split())
    _ok([*argv, "--json", tmp_path / "again.json"], capsys)
    assert _json(tmp_path / "again.json")["skipped"] is True
    assert _json(tmp_path / "again.json")["seconds"] is None
    # never inside the folder grip prepare replaces whole, never over a raw file
    _refused([*argv, "--json", tmp_path / "out" / "walk" / "p.json"], capsys,
             "is inside the prepared dataset folder")
    fresh = [*argv[:5], "--out", tmp_path / "new", *argv[7:]]  # that folder, before it is
    _refused([*fresh, "--json", tmp_path / "new" / "walk" / "p.json"], capsys,
             "the folder grip prepare writes")
    assert not (tmp_path / "new").exists()
    _refused([*argv, "--json", tmp_path / "walk.csv"], capsys, "is an input of this command")


def test_check_submission(synthetic_scenes, tmp_path, capsys) -> None:
    sub = tmp_path / "sub.txt"
    _ok(["predict", *CV, "--data", synthetic_scenes, "--split", "submit", "--out", sub], capsys)
    _ok(["check-submission", sub, "--data", synthetic_scenes, "--json", tmp_path / "c.json"],
        capsys)
    got = _json(tmp_path / "c.json")
    assert got["passed"] is True and got["sequences"] > 0 and got["lines"] > 0
    _refused(["check-submission", sub, "--data", synthetic_scenes, "--json", sub], capsys,
             "is an input of this command")
    assert sub.read_text().strip()  # untouched


def test_plot_errors(synthetic_scenes, tmp_path, capsys) -> None:
    _ok(["plot", "errors", *CV, "--data", synthetic_scenes, "--out", tmp_path / "e.png",
         "--json", tmp_path / "e.json"], capsys)
    got = _json(tmp_path / "e.json")
    per = got["ade_per_step"]["constant_velocity"]
    assert got["split"] == "test" and per and all(len(v) == 6 for v in per.values())


def test_export(ckpt, synthetic_scenes, tmp_path, capsys) -> None:
    _ok(["export", "--ckpt", ckpt, "--format", "weights", "--out", tmp_path / "w.ckpt",
         "--data", synthetic_scenes, "--json", tmp_path / "x.json"], capsys)
    got = _json(tmp_path / "x.json")
    assert got["format"] == "weights" and got["bytes"] == (tmp_path / "w.ckpt").stat().st_size
    assert got["max_abs_diff_m"] >= 0
    _refused(["export", "--ckpt", ckpt, "--format", "weights", "--out", tmp_path / "w2.ckpt",
              "--data", synthetic_scenes, "--json", ckpt], capsys, "is an input")


def test_evaluate_and_a_folder_or_a_prepared_folder_refused(synthetic_scenes, tmp_path,
                                                            capsys) -> None:
    base = ["evaluate", *CV, "--data", synthetic_scenes]
    _ok([*base, "--json", tmp_path / "e.json"], capsys)
    assert "wsade" in _json(tmp_path / "e.json")["metrics"]
    _refused([*base, "--json", tmp_path], capsys, "is a folder")
    _refused([*base, "--json", synthetic_scenes / "e.json"], capsys,
             "is inside the prepared dataset folder")


def test_compare(tmp_path, capsys) -> None:
    a = _run(tmp_path / "runs" / "x_seed0", [2.0, 1.5, 1.7], 1.4, seed=0)
    b = _run(tmp_path / "runs" / "x_seed1", [2.1, 1.6, 1.8], 1.6, seed=1)
    c = _run(tmp_path / "runs" / "lr", [2.2, 1.9], float("nan"), seed=0, lr=0.01)
    _ok(["compare", a, b, c, "--json", tmp_path / "c.json"], capsys)
    got = _json(tmp_path / "c.json")
    runs = {r["run"]: r for r in got["runs"]}
    assert runs["x_seed0"]["best_val"]["val/wsade"] == 1.5 and runs["x_seed0"]["best_epoch"] == 1
    assert runs["lr"]["test"]["test/wsade"] is None  # nan: null, as the table's "-"
    assert "model.lr" in got["differing_keys"] and runs["lr"]["config"]["model.lr"] == 0.01
    [group] = got["groups"]
    assert group["runs"] == ["x_seed0", "x_seed1"]
    assert group["test"]["test/wsade"]["mean"] == pytest.approx(1.5)
    assert group["test"]["test/wsade"]["std"] == pytest.approx(0.1414, abs=1e-4)
    _refused(["compare", a, "--json", a / "metrics.csv"], capsys, "is an input")


def test_fit_over_seeds(tmp_path, capsys, monkeypatch) -> None:
    from grip_lightning.experiments import seeds

    runs = tmp_path / "runs"

    def fake(rest, s, jobs, folds):  # noqa: ANN001, ANN202 (the runs, without training)
        for seed in s:
            _run(runs / f"x_seed{seed}", [2.0 + seed, 1.5 + seed / 10], 1.4 + seed / 10, seed)
        return 0

    monkeypatch.setattr(seeds, "fit_over_seeds", fake)
    argv = ["fit", "--run.name", "x", "--run.dir", runs, "--seeds", "0,1"]
    _ok([*argv, "--json", tmp_path / "s.json"], capsys)
    got = _json(tmp_path / "s.json")
    assert got["seeds"] == [0, 1] and [r["run"] for r in got["runs"]] == ["x_seed0", "x_seed1"]
    assert got["groups"][0]["best_val"]["val/wsade"]["mean"] == pytest.approx(1.55)
    _refused(["fit", "--run.name", "x", "--json", tmp_path / "s.json"], capsys,
             "--json needs --seeds or --folds")
    _refused([*argv, f"--json={runs / 'x_seed1' / 's.json'}"], capsys, "a run folder")


def test_sweep_report(tmp_path, synthetic_scenes, capsys) -> None:
    import optuna

    from grip_lightning.experiments import sweep as sw

    base = tmp_path / "base.yaml"
    base.write_text(yaml.safe_dump({"data": {"data_dir": str(synthetic_scenes)}}))
    spec_path = tmp_path / "s.yaml"
    spec_path.write_text(yaml.safe_dump({
        "study": "tiny", "base_config": str(base), "epochs": 1, "n_trials": 2,
        "sampler": {"name": "random", "seed": 0}, "pruner": {"name": "none"},
        "runs_dir": str(tmp_path / "runs"),
        "space": {"model.lr": {"type": "categorical", "choices": [0.001, 0.01]}}}))
    study = sw.open_study(sw.load_spec(spec_path))
    dist = {"model.lr": optuna.distributions.CategoricalDistribution([0.001, 0.01])}
    study.add_trial(optuna.trial.create_trial(params={"model.lr": 0.01}, distributions=dist,
                                              value=1.7, user_attrs={"run_dir": "runs/t0"}))
    study.add_trial(optuna.trial.create_trial(params={"model.lr": 0.001}, distributions=dist,
                                              state=optuna.trial.TrialState.PRUNED,
                                              intermediate_values={0: 2.5}))
    _ok(["sweep", spec_path, "--report", "--json", tmp_path / "w.json"], capsys)
    got = _json(tmp_path / "w.json")
    assert got["best"] == {"number": 0, "value": 1.7, "params": {"model.lr": 0.01},
                           "run_dir": "runs/t0"}
    assert got["trials"]["complete"] == 1 and got["trials"]["pruned"] == 1
    assert got["all_trials"][1] == {"number": 1, "state": "pruned", "value": 2.5,
                                    "params": {"model.lr": 0.001}}
    _refused(["sweep", spec_path, "--report", "--json", spec_path], capsys, "is an input")


def test_ablation(tmp_path, capsys, monkeypatch) -> None:
    """The table's figures from the rows' run folders (the training itself left out)."""
    from grip_lightning.experiments import ablation as ab

    configs = Path(__file__).resolve().parents[2] / "configs" / "ablation"
    rows = [r for r in ab.discover(configs) if r.key in ("b01", "b02")]
    runs = tmp_path / "runs"

    def fake(*args, **kw):  # noqa: ANN002, ANN003, ANN202
        for r in rows:
            for s in (0, 1):
                _run(runs / ab.run_name(r, "short", s), [3.0 + s, 2.5 + s], 2.0 + s, s)
        return tmp_path / "ablation" / "ablation.md"

    monkeypatch.setattr(ab, "run", fake)
    _ok(["ablation", "--configs", configs, "--rows", "b01,b02", "--seeds", "0,1", "--runs",
         runs, "--out", tmp_path / "ablation", "--json", tmp_path / "a.json"], capsys)
    got = _json(tmp_path / "a.json")
    assert got["schedule"] == "short" and [r["row"] for r in got["rows"]] == ["b01", "b02"]
    wsade = got["rows"][0]["figures"]["test/wsade"]
    assert wsade["mean"] == pytest.approx(2.5) and wsade["std"] == pytest.approx(0.7071, 1e-3)
    assert got["rows"][0]["figures"]["val/wsade"]["mean"] == pytest.approx(3.0)
    assert got["rows"][0]["paper_wsade"] == ab.PAPER_WSADE["b01"]


def test_jobs_alone_is_still_refused_as_before(capsys) -> None:
    _refused(["fit", "--jobs", "2"], capsys, "--jobs needs --seeds or --folds")
