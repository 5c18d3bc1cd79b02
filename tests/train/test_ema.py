"""``model.ema_decay``: validation, checkpoints and test use the weights' moving average."""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pytest
import torch
import yaml
from conftest import grip_in_process, tiny_fit_config

from grip_lightning.data.contract import load_split
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.eval.evaluate import evaluate_predictor
from grip_lightning.train.module import GripModule


def test_ema_decay_is_checked() -> None:
    from grip_lightning.models import ConstantVelocity

    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="ema_decay"):
            GripModule(ConstantVelocity(), ema_decay=bad)
    assert GripModule(ConstantVelocity()).configure_callbacks() == []
    (cb,) = GripModule(ConstantVelocity(), ema_decay=0.9).configure_callbacks()
    from lightning.pytorch.callbacks import EMAWeightAveraging

    assert isinstance(cb, EMAWeightAveraging)


@pytest.mark.slow
def test_ema_checkpoint_holds_the_average_that_validated(
        tmp_path: Path, synthetic_scenes: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The best checkpoint's weights are the average (not the raw weights it keeps for a
    resume), and scoring them on val gives the val/wsade logged for that epoch."""
    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", max_epochs=2,
                          limit_train_batches=3)
    cfg["model"]["ema_decay"] = 0.5
    cfg["data"]["rotate_p"] = 0.0
    cfg["run"]["test_after_fit"] = True
    path = tmp_path / "ema.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rc, out, err = grip_in_process(["fit", "--config", path], capsys)
    assert rc == 0, out + err
    assert "WeightAveraging" not in out + err  # no warning about a state it need not restore
    run = tmp_path / "runs" / "tiny"
    (best,) = (run / "checkpoints").glob("best-*.ckpt")
    ckpt = torch.load(best, weights_only=True)
    avg, raw = ckpt["state_dict"], ckpt["current_model_state"]
    assert avg.keys() == raw.keys()
    assert any(not torch.equal(avg[k], raw[k]) for k in avg if avg[k].is_floating_point())
    epoch = int(best.stem.split("epoch")[1])
    logged = pl.read_csv(run / "metrics.csv").filter(
        (pl.col("epoch") == epoch) & pl.col("val/wsade").is_not_null())["val/wsade"][0]
    arrays = load_split(synthetic_scenes, "val").with_history_only()
    p = Predictor.load(str(best), arrays.history, arrays.steps - arrays.history)
    assert evaluate_predictor(p, arrays).metrics["wsade"] == pytest.approx(logged, rel=1e-4)
    # test_after_fit scored the average too
    tested = pl.read_csv(run / "metrics.csv")["test/wsade"].drop_nulls()[-1]
    test = load_split(synthetic_scenes, "test").with_history_only()
    assert evaluate_predictor(p, test).metrics["wsade"] == pytest.approx(tested, rel=1e-4)
    p.net.load_state_dict({k[len("net."):]: v for k, v in raw.items() if k.startswith("net.")})
    assert evaluate_predictor(p, arrays).metrics["wsade"] != pytest.approx(logged, rel=1e-4)
