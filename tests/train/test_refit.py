"""The refit overlay (configs/refit.yaml, docs/accuracy.md): the config trained on train +
val with no split to select on, its last weights tested on the held-out split."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml
from conftest import grip_in_process, parsed_fit_config, tiny_fit_config

from grip_lightning.data import ScenesDataModule
from grip_lightning.data.contract import load_split

REPO = Path(__file__).resolve().parents[2]
REFIT = REPO / "configs" / "refit.yaml"


def test_refit_overlay_is_the_default_on_train_and_val_without_validation(fit_parser) -> None:
    base = parsed_fit_config(fit_parser, REPO / "configs" / "apolloscape_grip_pp.yaml")
    got = parsed_fit_config(fit_parser, REPO / "configs" / "apolloscape_grip_pp.yaml", REFIT)
    changed = {k for k in got if got[k] != base.get(k)} - {"config"}
    assert changed == {"run.name", "trainer.limit_val_batches", "trainer.num_sanity_val_steps",
                       "data.train_split"}
    assert got["data.train_split"] == "train+val" and got["data.test_split"] == "test"
    assert got["trainer.limit_val_batches"] == 0


def test_refit_trains_on_train_and_val(synthetic_scenes: Path) -> None:
    data = yaml.safe_load(REFIT.read_text())["data"]
    dm = ScenesDataModule(data_dir=str(synthetic_scenes), **data)
    want = sum(load_split(synthetic_scenes, s).num_scenes for s in ("train", "val"))
    assert dm.arrays(dm.hparams.train_split).num_scenes == want


@pytest.mark.slow
def test_refit_tests_its_last_weights(tmp_path: Path, synthetic_scenes: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    """No validation runs, only last.ckpt is kept, and the test figure printed after fit is
    last.ckpt's, scored again by ``grip evaluate``."""
    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", max_epochs=2,
                          limit_train_batches=2)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rc, out, err = grip_in_process(["fit", "--config", path, "--config", REFIT,
                                    "--run.dir", tmp_path / "runs",
                                    "--run.test_after_fit", "true"], capsys)
    assert rc == 0, out + err
    run = tmp_path / "runs" / "apolloscape_grip_pp_refit"
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["last.ckpt"]
    metrics = (run / "metrics.csv").read_text()
    assert "val/wsade" not in metrics.splitlines()[0]
    after_fit = re.search(r"test \(official rule\): WSADE=(\S+)", out)
    assert after_fit, out
    rc, out, err = grip_in_process(["evaluate", "--ckpt", run / "checkpoints" / "last.ckpt",
                                    "--data", synthetic_scenes, "--split", "test"], capsys)
    assert rc == 0, out + err
    assert f"WSADE={after_fit.group(1)}" in out
