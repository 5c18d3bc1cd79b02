"""`grip fit/test` end to end on real prepared data with a tiny model: run folder contents,
resume after SIGKILL replays exactly, DDP (gloo, 2 CPU processes) equals one process.

What is about the process goes through a ``grip`` subprocess: the fit that is SIGKILLed
(a user's ``grip fit``), DDP's launcher (a user's ``grip test``), ``grip compare``; the other
commands call the same entry point in this process (``grip_in_process``), sparing a torch
import each."""

from __future__ import annotations

import csv
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import grip_in_process, tiny_fit_config

TINY = {
    "seed_everything": 0,
    "run": {"name": "tiny", "loggers": ["csv"]},
    "trainer": {
        "accelerator": "cpu", "devices": 1, "max_epochs": 2, "limit_train_batches": 6,
        "limit_val_batches": 2, "limit_test_batches": 3, "log_every_n_steps": 2,
        "enable_model_summary": False, "enable_progress_bar": False,
    },
    "model": {
        "net": {
            "class_path": "grip_lightning.models.GripPP",
            "init_args": {"hidden_channels": 8, "r": 2, "num_seq2seq": 1, "num_blocks": 1},
        },
        "lr": 0.003, "plot_scenes": 2,
    },
    "data": {"batch_size": 16, "eval_batch_size": 32, "rotate_p": 0.5},
}


def _config(tmp_path: Path, data_dir: Path, **trainer) -> Path:
    cfg = yaml.safe_load(yaml.safe_dump(TINY))
    cfg["run"]["dir"] = str(tmp_path / "runs")
    cfg["data"]["data_dir"] = str(data_dir)
    cfg["trainer"].update(trainer)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _grip(*args: str, check: bool = True, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "WANDB_MODE": "offline"}
    proc = subprocess.run(
        [sys.executable, "-m", "grip_lightning.cli", *args], capture_output=True, text=True,
        env=env, timeout=600, **kw,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"grip {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


def _grip_here(capsys: pytest.CaptureFixture[str], *args: str,
               check: bool = True) -> tuple[int, str, str]:
    """``grip ARGS`` in this process: (exit status, stdout, stderr)."""
    rc, out, err = grip_in_process(list(args), capsys)
    if check and rc != 0:
        raise AssertionError(f"grip {' '.join(args)} failed:\n{out}\n{err}")
    return rc, out, err


def _last_row_with(path: Path, key: str) -> dict[str, str]:
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get(key)]
    assert rows, f"no {key} in {path}"
    return rows[-1]


def test_fit_writes_run_folder_and_tests_best(tmp_path, prepared_apollo, capsys):
    cfg = _config(tmp_path, prepared_apollo)
    _, stdout, _ = _grip_here(capsys, "fit", "--config", str(cfg), "--run.test_after_fit", "true")
    run = tmp_path / "runs" / "tiny"
    assert (run / "checkpoints" / "last.ckpt").is_file()
    assert list((run / "checkpoints").glob("best-epoch*.ckpt"))
    assert (run / "config.yaml").is_file() and (run / "versions.json").is_file()
    assert list((run / "figures").glob("val_scenes_epoch*.png"))
    row = _last_row_with(run / "metrics.csv", "test/wsade")
    assert float(row["test/wsade"]) > 0
    assert "test (official rule): WSADE=" in stdout
    assert (run / "figures" / "test_ade_per_step.png").is_file()
    # testing the run again adds a test row: its training curves and config stay
    fit_config = (run / "config.yaml").read_text()
    _grip_here(capsys, "test", "--config", str(cfg), "--ckpt_path",
               str(run / "checkpoints" / "last.ckpt"))
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert sum(bool(r.get("val/wsade")) for r in rows) == 2  # both epochs still there
    assert sum(bool(r.get("test/wsade")) for r in rows) == 2
    assert (run / "config.yaml").read_text() == fit_config
    assert (run / "config_test.yaml").is_file()
    table = _grip("compare", str(run)).stdout
    assert "tiny" in table and "val/wsade" in table
    # a fresh fit into the same run folder is refused (no earlier run is lost silently)
    rc, out, err = _grip_here(capsys, "fit", "--config", str(cfg), check=False)
    assert rc != 0 and "already holds a run" in (err + out)


def test_last_ckpt_is_the_last_epoch_not_the_best(tmp_path, synthetic_scenes, capsys,
                                                  monkeypatch):
    """last.ckpt holds the final epoch's weights even when an earlier epoch was the best
    (Lightning 2.6's save_last alone rewrites it only with a new best)."""
    import itertools

    import torch

    from grip_lightning.eval.metrics import ApolloMetrics

    # every evaluation scores worse than the one before, so the first epoch is the best
    # whatever the training does (a large step made that depend on the thread count)
    real, calls = ApolloMetrics.compute, itertools.count()
    monkeypatch.setattr(ApolloMetrics, "compute",
                        lambda self: {**real(self), "wsade": real(self)["wsade"] + next(calls)})
    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", max_epochs=5,
                          limit_train_batches=2)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    _grip_here(capsys, "fit", "--config", str(path))
    ckpts = tmp_path / "runs" / "tiny" / "checkpoints"
    (best,) = ckpts.glob("best-epoch*.ckpt")
    best_epoch = torch.load(best, weights_only=True)["epoch"]
    assert best_epoch == 0, "the first epoch is not the best: the test shows nothing"
    last = torch.load(ckpts / "last.ckpt", weights_only=True)
    assert last["epoch"] == 4
    assert last["loops"]["fit_loop"]["epoch_progress"]["current"]["completed"] == 4


def test_without_the_progress_bar_each_epoch_prints_a_line(tmp_path, synthetic_scenes, capsys):
    """A fit logging to a file (the bar off) says where it is, an epoch a line."""
    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", max_epochs=2,
                          limit_train_batches=2)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    _, out, _ = _grip_here(capsys, "fit", "--config", str(path))
    lines = [line for line in out.splitlines() if line.startswith("epoch ")]
    assert [line.split(":")[0] for line in lines] == ["epoch 1/2", "epoch 2/2"]
    assert all(re.fullmatch(r"epoch \d/2: train/loss \d+\.\d{4}  val/wsade \d+\.\d{4}  val/wsfde "
                         r"\d+\.\d{4}  \d+\.\d s", line) for line in lines), lines
    _, out, _ = _grip_here(capsys, "fit", "--config", str(path), "--run.name", "bar",
                           "--trainer.enable_progress_bar", "true")
    assert not [line for line in out.splitlines() if line.startswith("epoch 1/2:")]


def test_resume_after_sigkill_ends_like_uninterrupted(tmp_path, prepared_apollo, capsys):
    kw = {"max_epochs": 3, "limit_train_batches": 12}
    cfg = _config(tmp_path, prepared_apollo, **kw)
    _grip_here(capsys, "fit", "--config", str(cfg), "--run.name", "straight",
               "--run.test_after_fit", "true")

    env = {**os.environ, "WANDB_MODE": "offline"}
    args = [sys.executable, "-m", "grip_lightning.cli", "fit", "--config", str(cfg),
            "--run.name", "killed"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    last = tmp_path / "runs" / "killed" / "checkpoints" / "last.ckpt"
    deadline = time.time() + 300
    while not last.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert last.exists(), "no epoch checkpoint appeared"
    time.sleep(0.3)  # into the next epoch
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    _grip_here(capsys, "fit", "--config", str(cfg), "--run.name", "killed", "--ckpt_path",
               "last", "--run.test_after_fit", "true")

    a = _last_row_with(tmp_path / "runs" / "straight" / "metrics.csv", "test/wsade")
    b = _last_row_with(tmp_path / "runs" / "killed" / "metrics.csv", "test/wsade")
    for key in ("test/wsade", "test/wsfde", "test/ade_vehicle", "test/ade_pedestrian"):
        assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-6, abs=1e-7), key
    # the resumed curve continues the same file: one val row per epoch, no duplicates
    with open(tmp_path / "runs" / "killed" / "metrics.csv", newline="") as f:
        epochs = [r["epoch"] for r in csv.DictReader(f) if r.get("val/wsade")]
    assert epochs == ["0", "1", "2"]


def test_ddp_two_cpu_processes_equal_single_process(tmp_path, prepared_apollo, capsys):
    cfg = _config(tmp_path, prepared_apollo, max_epochs=1, limit_test_batches=1.0)
    _grip_here(capsys, "fit", "--config", str(cfg), "--run.name", "base")
    ckpt = tmp_path / "runs" / "base" / "checkpoints" / "last.ckpt"
    _grip_here(capsys, "test", "--config", str(cfg), "--run.name", "single", "--ckpt_path",
               str(ckpt))
    _grip("test", "--config", str(cfg), "--run.name", "ddp", "--ckpt_path", str(ckpt),
          "--trainer.strategy", "ddp", "--trainer.devices", "2")
    a = _last_row_with(tmp_path / "runs" / "single" / "metrics.csv", "test/wsade")
    b = _last_row_with(tmp_path / "runs" / "ddp" / "metrics.csv", "test/wsade")
    for key in ("test/wsade", "test/wsfde", "test/ade_vehicle", "test/fde_bicycle"):
        assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-6), key


# ---------------------------------------------------------------- shared keys: one home


def test_the_net_takes_hops_max_agents_and_horizons_from_the_data(tmp_path, prepared_apollo):
    """data.hops / data.max_agents and the manifest's history / future reach the net (and
    its saved hyper-parameters, which rebuild it from a checkpoint): they cannot disagree."""
    import json

    from grip_lightning.data.datamodule import ScenesDataModule
    from grip_lightning.models import build_net
    from grip_lightning.train.cli import GripCLI
    from grip_lightning.train.module import GripModule

    cli = GripCLI(GripModule, ScenesDataModule, run=False,
                  args=["--config", str(_config(tmp_path, prepared_apollo)),
                        "--data.hops", "2", "--data.max_agents", "77"],
                  trainer_defaults={"use_distributed_sampler": False})
    net = cli.model.net
    manifest = json.loads((prepared_apollo / "manifest.json").read_text())
    assert (net.k, net.max_agents) == (3, 77)
    assert (net.history, net.future) == (manifest["history"], manifest["future"])
    rebuilt = build_net(cli.model.hparams["net"])
    assert (rebuilt.k, rebuilt.max_agents, rebuilt.history) == (3, 77, manifest["history"])


@pytest.mark.parametrize("where", ["flag", "config"])
def test_a_linked_key_in_the_model_section_is_refused(tmp_path, prepared_apollo, where,
                                                      capsys):
    """Setting model.net.init_args.hops would be silently replaced by the link: an error
    that names the key and its home instead."""
    path = _config(tmp_path, prepared_apollo)
    if where == "config":
        cfg = yaml.safe_load(path.read_text())
        cfg["model"]["net"]["init_args"]["hops"] = 2
        path.write_text(yaml.safe_dump(cfg))
        extra: list[str] = []
    else:
        extra = ["--model.net.init_args.hops=2"]
    rc, _, err = _grip_here(capsys, "fit", "--config", str(path), *extra, check=False)
    assert rc == 2, err  # in this process a traceback would have raised out of the call
    assert err.strip().splitlines()[-1].startswith("grip: error:")
    assert "data.hops" in err and "Traceback" not in err


def test_linked_key_refusal_forms(tmp_path):
    """Every way of setting a linked key in the model section is refused; configs without
    one (no model section, a net without init_args, a model given as a file name) pass."""
    from grip_lightning.train.cli import _refuse_linked_keys

    def cfg(name: str, data) -> str:
        path = tmp_path / name
        path.write_text(yaml.safe_dump(data))
        return str(path)

    for args in (["--model.net.init_args.hops=2"], ["--model.net.hops=2"],
                 ["-c", cfg("a.yaml", {"model": {"net": {"init_args": {"max_agents": 9}}}})],
                 ["--config=" + cfg("b.yaml",
                                    {"fit": {"model": {"net": {"init_args": {"future": 3}}}}})]):
        with pytest.raises(SystemExit) as e:
            _refuse_linked_keys(args)
        assert e.value.code == 2, args
    for data in ({"model": None}, {"model": {"net": {"class_path": "GripPP"}}},
                 {"model": {"net": {"class_path": "grip_lightning.models.VLSTM"}}},
                 {"model": "m.yaml"}, {"model": {"net": {"init_args": None}}}):
        _refuse_linked_keys(["--config", cfg("ok.yaml", data)])
    _refuse_linked_keys(["--model.net.init_args.r=4", "--data.hops=2"])
    # a net that is not grip's is refused before jsonargparse imports its module; a config
    # that is not a mapping before LightningCLI reads it
    for args in (["--config", cfg("x.yaml", {"model": {"net": {"class_path": "x"}}})],
                 ["--model.net.class_path", "torch.nn.Identity"], ["--model.net=os.system"],
                 ["--config", cfg("list.yaml", [1, 2])]):
        with pytest.raises(SystemExit) as e:
            _refuse_linked_keys(args)
        assert e.value.code == 2, args
