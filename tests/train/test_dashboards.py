"""Dashboards line runs up: two tiny fits that differ in one trainer key and one model key,
logged to wandb (offline) and TensorBoard, read back from their files. The difference shows
in both configs, and both summaries equal what ``grip compare`` reads from metrics.csv."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml
from conftest import grip_in_process, tiny_fit_config
from wandb_offline import read_offline_run

from grip_lightning.experiments.compare import read_run

RUNS = {"a": {"trainer.max_epochs": 1, "model.lr": 0.001},
        "b": {"trainer.max_epochs": 2, "model.lr": 0.003}}


@pytest.fixture(scope="module")
def two_runs(synthetic_scenes: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("dash")
    cfg = tiny_fit_config(synthetic_scenes, root / "runs", limit_train_batches=2,
                          limit_val_batches=1)
    cfg["run"]["loggers"] = ["csv", "wandb", "tensorboard"]
    cfg["run"]["test_after_fit"] = True
    path = root / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return root


def _fit(root: Path, name: str, capsys) -> Path:  # noqa: ANN001
    flags = [x for k, v in RUNS[name].items() for x in (f"--{k}", str(v))]
    rc, out, err = grip_in_process(["fit", "--config", root / "tiny.yaml", "--run.name", name,
                                    *flags], capsys)
    assert rc == 0, out + err
    return root / "runs" / name


def _tensorboard(run: Path) -> tuple[dict, dict]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    ea = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0})
    ea.Reload()
    content = ea.PluginTagToContent("hparams")
    start = plugin_data_pb2.HParamsPluginData.FromString(
        content["_hparams_/session_start_info"]).session_start_info
    hparams = {k: getattr(v, v.WhichOneof("kind")) for k, v in start.hparams.items()}
    exp = plugin_data_pb2.HParamsPluginData.FromString(
        content["_hparams_/experiment"]).experiment
    metrics = {}
    for info in exp.metric_infos:
        tag = info.name.tag
        if tag in ea.Tags()["scalars"]:
            metrics[tag] = max(ea.Scalars(tag), key=lambda e: e.step).value
    return hparams, metrics


def test_both_dashboards_show_the_config_and_the_best_epoch(two_runs: Path, capsys) -> None:
    runs = {name: _fit(two_runs, name, capsys) for name in RUNS}
    for name, run in runs.items():
        compare = read_run(run)
        config, summary = read_offline_run(run)
        # the full resolved config: trainer, run and seed sections included
        assert config["trainer"]["max_epochs"] == RUNS[name]["trainer.max_epochs"]
        assert math.isclose(config["model"]["lr"], RUNS[name]["model.lr"])
        assert config["seed_everything"] == 0 and config["run"]["name"] == name
        # the summary: the best epoch's validation metrics and the test metrics, as compare
        assert summary["best/epoch"] == compare.best_epoch
        for k, v in compare.best_val.items():
            assert math.isclose(summary[f"best/{k}"], v, rel_tol=1e-6), k
            assert math.isclose(summary[k], v, rel_tol=1e-6), k  # runs table: best, not last
        for k, v in compare.test.items():
            assert math.isclose(summary[k], v, rel_tol=1e-6), k
        hparams, metrics = _tensorboard(run)
        assert hparams["trainer.max_epochs"] == RUNS[name]["trainer.max_epochs"]
        assert math.isclose(hparams["model.lr"], RUNS[name]["model.lr"])
        assert hparams["run.name"] == name
        assert math.isclose(metrics["best/val/wsade"], compare.best_val["val/wsade"],
                            rel_tol=1e-6)
        assert math.isclose(metrics["test/wsade"], compare.test["test/wsade"], rel_tol=1e-6)
        assert metrics["best/epoch"] == compare.best_epoch
    # the two runs differ where they were set apart
    assert read_offline_run(runs["a"])[0]["trainer"] != read_offline_run(runs["b"])[0]["trainer"]


@pytest.mark.parametrize("flag", ["--data.seed", "--model.seed"])
def test_each_seed_knob_works_alone(flag: str, synthetic_scenes: Path, tmp_path: Path,
                                    capsys) -> None:
    """``--data.seed 7`` alone used to stop with Lightning's "keys ['seed'] are present in
    both the LightningModule's and LightningDataModule's hparams"."""
    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", limit_train_batches=1,
                          limit_val_batches=1)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rc, out, err = grip_in_process(["fit", "--config", path, flag, "7", "--data.hops", "2",
                                    "--data.max_agents", "50"], capsys)
    assert rc == 0, out + err
    saved = yaml.safe_load((tmp_path / "runs" / "tiny" / "config.yaml").read_text())
    section, key = flag[2:].split(".")
    assert saved[section][key] == 7
