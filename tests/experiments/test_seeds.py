"""Seeds as an experiment dimension: ``grip fit --seeds``, and compare's mean ± std groups."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from conftest import grip_in_process, tiny_fit_config

from grip_lightning.experiments.compare import RunSummary, compare_table, seed_groups
from grip_lightning.experiments.seeds import SeedsError, run_section, split_seed_args, variants


def test_split_seed_args() -> None:
    seeds, folds, jobs, rest = split_seed_args(["--config", "a.yaml", "--seeds", "0,1,2",
                                                "--jobs=2", "--model.lr", "0.01"])
    assert (seeds, folds, jobs, rest) == ([0, 1, 2], 0, 2,
                                          ["--config", "a.yaml", "--model.lr", "0.01"])
    assert split_seed_args(["--seeds=3"])[:3] == ([3], 0, 1)
    assert split_seed_args(["--folds", "3", "--jobs", "2"])[:3] == (None, 3, 2)
    # without --seeds the config's seed stays, and may be given
    assert split_seed_args(["--folds=3", "--seed_everything=4"])[3] == ["--seed_everything=4"]
    for bad, match in ((["--seeds", "a,b"], "integers"), (["--seeds", "1,1"], "distinct"),
                       (["--seeds", "0", "--jobs", "0"], "jobs"), (["--jobs", "2"], "needs"),
                       (["--jobs", "1"], "needs"),
                       (["--seeds", "0", "--model.seed", "3"], "model.seed"),
                       (["--seeds"], "expected a value"),
                       (["--folds", "1"], "folds"), (["--folds", "x"], "folds"),
                       (["--folds", "3", "--data.fold=1"], "set by --folds"),
                       (["--folds", "3", "--run.name_suffix", "_x"], "name_suffix")):
        with pytest.raises(SeedsError, match=match):
            split_seed_args(bad)


def test_variants_cross_folds_with_seeds() -> None:
    assert [v[0] for v in variants([0, 1], 0)] == ["_seed0", "_seed1"]
    assert variants(None, 2) == [("_fold0", ["--data.folds=2", "--data.fold=0"]),
                                 ("_fold1", ["--data.folds=2", "--data.fold=1"])]
    both = variants([5], 2)
    assert [v[0] for v in both] == ["_fold0_seed5", "_fold1_seed5"]
    assert "--seed_everything=5" in both[1][1] and "--data.fold=1" in both[1][1]


def test_run_section_reads_configs_in_order_then_flags(tmp_path: Path) -> None:
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text(yaml.safe_dump({"run": {"name": "first", "dir": "x"}}))
    b.write_text(yaml.safe_dump({"run": {"name": "second"}}))
    run = run_section(["--config", str(a), "--config", str(b)])
    assert (run["name"], run["dir"]) == ("second", "x")
    assert run_section(["--config", str(a), "--run.name=third"])["name"] == "third"
    assert run_section(["-c", str(b)])["name"] == "second"  # LightningCLI's alias
    assert run_section(["--run.name", "007"])["name"] == "007"  # a name stays a string
    assert run_section([])["name"] == "grip_pp"  # RunOptions' default


def _summary(name: str, seed: int, lr: float, wsade: float) -> RunSummary:
    cfg = {"seed_everything": seed, "model.seed": seed, "data.seed": seed, "model.lr": lr,
           "run.name": name, "run.name_suffix": f"_seed{seed}"}
    return RunSummary(name=f"{name}_seed{seed}", path=Path(f"/r/{name}_seed{seed}"),
                      best_val={"val/wsade": wsade}, test={"test/wsade": wsade - 0.5},
                      config=cfg)


def test_compare_groups_runs_that_differ_only_in_the_seed() -> None:
    runs = [_summary("a", 0, 1e-3, 1.0), _summary("a", 1, 1e-3, 1.2),
            _summary("b", 0, 1e-2, 2.0), _summary("a", 2, 1e-3, 1.4)]
    assert seed_groups(runs) == [[0, 1, 3], [2]]
    table = compare_table(runs)
    assert "over seeds" in table
    row = next(line for line in table.splitlines() if line.startswith("a "))
    assert "0,1,2" in row and "1.2000 ± 0.2000" in row and "0.7000 ± 0.2000" in row
    assert not any(line.startswith("b ") for line in table.splitlines()[:5])
    assert "seed_everything" not in table  # the seeds are the group's dimension, not a diff
    assert "over seeds" not in compare_table(runs[2:3])


def test_compare_groups_the_folds_of_one_config() -> None:
    def fold_run(fold: int, folds: int, wsade: float) -> RunSummary:
        s = _summary("a", 0, 1e-3, wsade)
        cfg = {**s.config, "data.folds": folds, "data.fold": fold,
               "run.name_suffix": f"_fold{fold}"}
        return RunSummary(name=f"a_fold{fold}", path=Path(f"/r/a_fold{fold}"),
                          best_val=s.best_val, test=s.test, config=cfg)

    runs = [fold_run(0, 3, 1.0), fold_run(1, 3, 1.2), fold_run(2, 3, 1.4),
            _summary("a", 0, 1e-3, 5.0)]
    assert seed_groups(runs) == [[0, 1, 2], [3]]  # the folds one group; no-fold run apart
    row = next(line for line in compare_table(runs).splitlines()
               if line.startswith("a ") and "±" in line)
    assert "f0s0,f1s0,f2s0" in row and "1.2000 ± 0.2000" in row


@pytest.mark.slow
def test_fit_over_two_seeds_side_by_side(tmp_path: Path, synthetic_scenes: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    """Two ordinary runs NAME_seed0 / NAME_seed1 with their seeds in their configs, trained
    two at a time, and the mean ± std table at the end. Each seed's fit is its own ``grip
    fit`` process; the ``grip fit --seeds`` that starts them runs in this process."""
    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", limit_train_batches=2,
                          limit_val_batches=1)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rc, stdout, stderr = grip_in_process(["fit", "--config", path, "--seeds", "0,1", "--jobs",
                                          "2"], capsys)
    assert rc == 0, stdout + stderr
    for s in (0, 1):
        saved = yaml.safe_load((tmp_path / "runs" / f"tiny_seed{s}" / "config.yaml").read_text())
        assert saved["seed_everything"] == saved["model"]["seed"] == saved["data"]["seed"] == s
        assert (tmp_path / "runs" / f"tiny_seed{s}.log").is_file()
    assert "seed0: done" in stdout and "seed1: done" in stdout
    assert "over seeds" in stdout and "±" in stdout


@pytest.mark.slow
def test_fit_over_two_folds(tmp_path: Path, synthetic_scenes: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    """``--folds 2``: runs NAME_fold0 / NAME_fold1, each validating on its own recordings,
    one group in the table at the end."""
    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", limit_train_batches=1,
                          limit_val_batches=1)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rc, stdout, stderr = grip_in_process(["fit", "--config", path, "--folds", "2"], capsys)
    assert rc == 0, stdout + stderr
    for f in (0, 1):
        saved = yaml.safe_load((tmp_path / "runs" / f"tiny_fold{f}" / "config.yaml").read_text())
        assert (saved["data"]["folds"], saved["data"]["fold"]) == (2, f)
    assert "fold0: done" in stdout and "fold1: done" in stdout
    assert "f0s" in stdout and "±" in stdout


def test_runs_side_by_side_report_each_new_validation_epoch(tmp_path: Path, capsys) -> None:
    """``--jobs 2`` writes each run to its log: the parent prints a line per new epoch."""
    import subprocess
    import sys

    from grip_lightning.experiments.seeds import _Batch, _Running

    run = tmp_path / "tiny_seed1"
    run.mkdir()
    (run / "metrics.csv").write_text("epoch,step,val/wsade\n0,10,2.5\n")
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    batch = _Batch([], [], 2, {}, tmp_path, "tiny", [])
    batch.running.append(_Running("_seed1", proc, None, 0.0))
    batch.report()
    batch.report()  # nothing new: no second line
    (run / "metrics.csv").write_text("epoch,step,val/wsade\n0,10,2.5\n1,20,2.25\n")
    batch.report()
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    assert [ln.split("(")[0].strip() for ln in lines] == [
        "seed1: epoch 1, val/wsade 2.5000", "seed1: epoch 2, val/wsade 2.2500"]
