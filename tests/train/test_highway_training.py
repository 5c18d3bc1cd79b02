"""NGSIM through the training stack: 15 + 25 steps end to end, centre-only scoring, RMSE at
whole seconds (nothing in the model or metrics assumes 6 + 6 steps)."""

from __future__ import annotations

import csv
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import grip_in_process

from grip_lightning.data.contract import ContractError, score_centers
from grip_lightning.data.datamodule import ScenesDataModule
from grip_lightning.prep import ngsim
from grip_lightning.train.module import rmse_at_seconds

ROOT = Path(__file__).resolve().parents[2]
SUBSET = ROOT.parent / "shared" / "data" / "ngsim_us101_subset" / "us101_subset.csv.gz"


@pytest.fixture(scope="module")
def ngsim_dir(tmp_path_factory) -> Path:
    if not SUBSET.is_file():
        if os.environ.get("CI"):
            pytest.fail(f"CI: NGSIM subset missing at {SUBSET}")
        pytest.skip(f"NGSIM subset not found at {SUBSET}")
    out = tmp_path_factory.mktemp("ngsim")
    ngsim.prepare([SUBSET], out, progress=False)
    return out / "ngsim"


def test_rmse_at_seconds():
    steps = [float(i) for i in range(1, 26)]
    assert rmse_at_seconds(steps, 0.2) == {1: 5.0, 2: 10.0, 3: 15.0, 4: 20.0, 5: 25.0}
    assert rmse_at_seconds([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 0.5) == {1: 2.0, 2: 4.0, 3: 6.0}
    assert rmse_at_seconds([1.0] * 12, 0.4) == {2: 1.0, 4: 1.0}
    assert rmse_at_seconds([1.0], None) == {}


def test_centre_scoring_counts_one_agent_per_scene(ngsim_dir):
    dm = ScenesDataModule(str(ngsim_dir), score_on="center", max_agents=32)
    test = dm.arrays("test")
    per_scene = np.add.reduceat(test.scored.astype(int), test.offsets[:-1])
    assert (per_scene == 1).all()
    assert test.scored[test.offsets[:-1]].all()  # the centre sits in slot 0
    train = dm.arrays("train")  # training keeps every scored agent
    assert train.scored.sum() > train.num_scenes
    with pytest.raises(ContractError, match="no centre agents"):
        score_centers(replace(test, center=None))


def test_ngsim_fit_and_test_print_rmse_by_second(ngsim_dir, tmp_path, capsys):
    """``grip fit`` then ``grip test`` on NGSIM, in this process (the console script's entry
    point; tests/train/test_train_cli.py runs these verbs as subprocesses)."""
    cfg = yaml.safe_load((ROOT / "configs" / "ngsim_grip_pp.yaml").read_text())
    cfg["data"]["data_dir"] = str(ngsim_dir)
    cfg["run"].update(dir=str(tmp_path / "runs"), loggers=["csv"])
    cfg["trainer"].update(max_epochs=1, limit_train_batches=3, limit_val_batches=1,
                          accelerator="cpu", enable_progress_bar=False)
    cfg["model"]["net"]["init_args"].update(hidden_channels=8, num_seq2seq=1)
    path = tmp_path / "ngsim.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rc, out, err = grip_in_process(["fit", "--config", path, "--run.test_after_fit", "true"],
                                   capsys)
    assert rc == 0, err[-3000:]
    assert "test RMSE (m) at 1 s=" in out and "5 s=" in out
    ckpt = tmp_path / "runs" / "ngsim_grip_pp" / "checkpoints" / "last.ckpt"
    rc, out, err = grip_in_process(["test", "--config", path, "--ckpt_path", ckpt,
                                    "--data.score_on", "center"], capsys)
    assert rc == 0, err[-3000:]
    with open(tmp_path / "runs" / "ngsim_grip_pp" / "metrics.csv", newline="") as f:
        rows = [row for row in csv.DictReader(f) if row.get("test/rmse_5s")]
    assert len(rows) == 2  # all agents, then centres only
    assert rows[0]["test/rmse_t25"] and rows[0]["test/rmse_5s"] == rows[0]["test/rmse_t25"]
