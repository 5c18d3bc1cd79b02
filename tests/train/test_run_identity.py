"""Run identity and logger choice of `grip fit`: a fresh run gets a fresh wandb id (stored in
its folder, reused only by a resume), `trainer.logger / default_root_dir / callbacks` from a
config are honoured, and settings the model or data refuse stop with one line.

The first fit of the wandb test runs ``grip fit`` as a user does, in its own process (with
its own wandb service); the other fits call the same entry point in this process
(``grip_in_process``), sparing a torch import each."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from conftest import grip_in_process, tiny_fit_config

from grip_lightning.train.cli import wandb_display_name


def _fit(cfg: dict, tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    """One ``grip fit`` as a user runs it: its own process and its own wandb service (a
    wandb service token inherited from this test process, left by an in-process wandb
    run of another test, would make the fits share one service)."""
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    env = {k: v for k, v in os.environ.items() if k != "WANDB_SERVICE"}
    return subprocess.run([sys.executable, "-m", "grip_lightning.cli", "fit", "--config",
                           str(path), *args], capture_output=True, text=True, timeout=600,
                          env={**env, "WANDB_MODE": "offline"})


def _fit_here(cfg: dict, tmp_path: Path, capsys, *args: str) -> tuple[int, str, str]:
    """The same ``grip fit`` in this process: (exit status, stdout, stderr)."""
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return grip_in_process(["fit", "--config", path, *args], capsys)


def _offline_runs(run: Path) -> list[str]:
    """The run id of each wandb offline folder, ``offline-run-<date>_<time>-<id>``; wandb
    appends ``-N`` to a folder whose name (to the second) is taken already, as a resume
    started in the same second as its run's last start is."""
    return sorted(p.name.split("-")[3] for p in (run / "wandb").glob("offline-run-*"))


@pytest.mark.slow
def test_fresh_fits_draw_new_wandb_ids_and_a_resume_keeps_its_own(tmp_path, synthetic_scenes,
                                                                   capsys):
    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", limit_train_batches=2,
                          limit_val_batches=1)
    cfg["run"]["loggers"] = ["csv", "wandb", "tensorboard"]
    run = tmp_path / "runs" / "tiny"
    r = _fit(cfg, tmp_path)
    assert r.returncode == 0, r.stderr
    first = (run / "wandb_id").read_text().strip()
    assert first != "tiny" and _offline_runs(run) == [first]
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    # the same name again, overwritten: a new run, so a new id (no merged dashboard curves)
    rc, out, err = _fit_here(cfg, tmp_path, capsys, "--run.overwrite", "true")
    assert rc == 0, out + err
    second = (run / "wandb_id").read_text().strip()
    assert second != first and _offline_runs(run) == [second]
    # a resume continues that run: same id, and its wandb run resumed, not a new one
    rc, out, err = _fit_here(cfg, tmp_path, capsys, "--ckpt_path", "last",
                             "--trainer.max_epochs", "2")
    assert rc == 0, out + err
    assert (run / "wandb_id").read_text().strip() == second
    assert set(_offline_runs(run)) == {second}


@pytest.mark.slow
def test_trainer_logger_root_dir_and_callbacks_from_a_config_are_used(tmp_path,
                                                                      synthetic_scenes,
                                                                      capsys):
    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", limit_train_batches=2,
                          limit_val_batches=1)
    elsewhere = tmp_path / "elsewhere"
    cfg["trainer"].update(
        default_root_dir=str(elsewhere),
        logger={"class_path": "lightning.pytorch.loggers.CSVLogger",
                "init_args": {"save_dir": str(tmp_path / "extra"), "name": "mine"}},
        callbacks=[{"class_path": "lightning.pytorch.callbacks.LearningRateMonitor"}],
    )
    rc, out, err = _fit_here(cfg, tmp_path, capsys)
    assert rc == 0, out + err
    assert (elsewhere / "checkpoints" / "last.ckpt").is_file()
    assert (elsewhere / "config.yaml").is_file() and not (tmp_path / "runs" / "tiny").exists()
    with open(elsewhere / "metrics.csv", newline="") as f:
        header = next(csv.reader(f))
    assert any(k.startswith("lr-") for k in header)  # the configured callback ran
    assert list((tmp_path / "extra" / "mine").glob("version_*/metrics.csv"))  # and logger


@pytest.mark.parametrize(("flag", "value", "says"), [
    ("--model.net.init_args.r", "-3", "r must be an integer >= 1, got -3"),
    ("--data.batch_size", "0", "got batch_size=0"),
    ("--data.d_close", "-5", "d_close must be a distance >= 0 in metres, got -5.0"),
    ("--data.data_dir", "/nonexistent", "/nonexistent/manifest.json: not found"),
    ("--run.loggers", "[wandb]", "keep csv"),
])
def test_refused_settings_stop_with_one_line_and_no_run_folder(tmp_path, synthetic_scenes,
                                                               flag, value, says, capsys):
    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs")
    rc, _, err = _fit_here(cfg, tmp_path, capsys, flag, value)
    assert rc == 2, err  # in this process a traceback would have raised out of the call
    assert err.strip().splitlines()[-1].startswith("grip: error:")
    assert says in err and "Traceback" not in err
    assert not (tmp_path / "runs" / "tiny" / "checkpoints").exists()


def test_wandb_display_name_carries_the_group_unless_the_name_does():
    assert wandb_display_name("trial_0003", "my_study") == "my_study/trial_0003"
    assert wandb_display_name("grip_seed1", "grip") == "grip_seed1"
    assert wandb_display_name("grip", None) == "grip"
