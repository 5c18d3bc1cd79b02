"""``make submit``'s pieces: the submit overlay trains on every labelled split plus the test
input's histories, keeps only last.ckpt, and predict writes a submission that checks."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from conftest import tiny_fit_config

from grip_lightning.data import ScenesDataModule
from grip_lightning.data.contract import load_split

REPO = Path(__file__).resolve().parents[2]


def test_joined_train_split_and_test_input_histories(synthetic_scenes: Path) -> None:
    sub = yaml.safe_load((REPO / "configs" / "submit.yaml").read_text())["data"]
    dm = ScenesDataModule(data_dir=str(synthetic_scenes), **sub)
    got = dm.arrays(dm.hparams.train_split)
    parts = {s: load_split(synthetic_scenes, s) for s in ("train", "val", "test", "submit")}
    labelled = sum(parts[s].num_scenes for s in ("train", "val", "test"))
    assert got.num_scenes == labelled + 5 * parts["submit"].num_scenes
    # copy k of the test input (history k + 1): its observed frames fill steps
    # H-1-k .. 2H-2-k, so history ends at H-1 and the other observed frames are future
    big_h, n_sub = got.history, parts["submit"].num_scenes
    for k in range(5):
        first, last = labelled + k * n_sub, labelled + (k + 1) * n_sub
        rows = got.valid[got.offsets[first]:got.offsets[last]]
        steps = rows.any(axis=0).nonzero()[0]
        assert (steps.min(), steps.max()) == (big_h - 1 - k, 2 * big_h - 2 - k)
    with pytest.raises(ValueError, match="history length"):
        ScenesDataModule(data_dir=str(synthetic_scenes), transductive=True,
                         transductive_history=[]).arrays("train")


@pytest.mark.slow
def test_submit_overlay_trains_without_selection_and_predict_checks(
        tmp_path: Path, synthetic_scenes: Path) -> None:
    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", max_epochs=2,
                          limit_train_batches=2)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    env = {**os.environ, "WANDB_MODE": "offline"}
    grip = [sys.executable, "-m", "grip_lightning.cli"]
    r = subprocess.run([*grip, "fit", "--config", str(path), "--config",
                        str(REPO / "configs" / "submit.yaml"), "--run.dir", str(tmp_path / "runs")],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    run = tmp_path / "runs" / "apolloscape_grip_pp_submit"
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["last.ckpt"]
    assert "test (official rule)" not in r.stdout  # the test split was trained on
    out = tmp_path / "submission.txt"
    r = subprocess.run([*grip, "predict", "--ckpt", str(run), "--data", str(synthetic_scenes),
                        "--split", "submit", "--out", str(out)],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    n = load_split(synthetic_scenes, "submit").num_scenes
    assert f"{n} sequences" in r.stdout and "format check passed" in r.stdout
