"""Seeds as an experiment dimension: ``grip fit --seeds``, and compare's mean ± std groups."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from conftest import grip_in_process, tiny_fit_config

from grip_lightning.experiments.compare import RunSummary, compare_table, seed_groups
from grip_lightning.train.seeds import SeedsError, run_section, split_seed_args


def test_split_seed_args() -> None:
    seeds, jobs, rest = split_seed_args(["--config", "a.yaml", "--seeds", "0,1,2", "--jobs=2",
                                         "--model.lr", "0.01"])
    assert (seeds, jobs, rest) == ([0, 1, 2], 2, ["--config", "a.yaml", "--model.lr", "0.01"])
    assert split_seed_args(["--seeds=3"])[:2] == ([3], 1)
    for bad, match in ((["--seeds", "a,b"], "integers"), (["--seeds", "1,1"], "distinct"),
                       (["--seeds", "0", "--jobs", "0"], "jobs"), (["--jobs", "2"], "needs"),
                       (["--jobs", "1"], "needs"),
                       (["--seeds", "0", "--model.seed", "3"], "model.seed"),
                       (["--seeds"], "expected a value")):
        with pytest.raises(SeedsError, match=match):
            split_seed_args(bad)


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
    assert "seed 0: done" in stdout and "seed 1: done" in stdout
    assert "over seeds" in stdout and "±" in stdout
