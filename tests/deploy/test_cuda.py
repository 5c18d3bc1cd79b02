"""The GPU path against the CPU, on a machine with a CUDA GPU (skipped elsewhere).

What runs on a GPU is the plain torch code of the model (the fused kernels are CPU-only),
so its forecasts and training loss must match the CPU's to float32 rounding, and a mixed
precision must score close to float32. Run on a GPU machine with
``pytest tests/deploy/test_cuda.py`` (docs/performance.md#gpu-and-mixed-precision).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from grip_lightning.data.contract import load_split
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.eval.evaluate import evaluate_predictor
from grip_lightning.models import GripPP

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU here")


def _net(**kw) -> GripPP:
    torch.manual_seed(0)
    return GripPP(hidden_channels=16, r=4, **kw).eval()


def test_forecasts_on_the_gpu_are_the_cpus(synthetic_scenes: Path) -> None:
    arrays = load_split(synthetic_scenes, "test")
    cpu = Predictor(_net(eval_rotations=2))
    gpu = Predictor(_net(eval_rotations=2), device="cuda")
    batch = cpu.collator(arrays)(np.arange(min(16, arrays.num_scenes)))
    a, b = cpu.predict_batch(batch), gpu.predict_batch(batch)
    assert b.device.type == "cpu"
    assert torch.allclose(a, b, atol=1e-3), (a - b).abs().max()
    ea, eb = evaluate_predictor(cpu, arrays), evaluate_predictor(gpu, arrays)
    assert ea.metrics["wsade"] == pytest.approx(eb.metrics["wsade"], abs=1e-4)


#: GRIP (positions in, no decoder residual: configs/ngsim_grip.yaml, ablation B1/B2) and
#: GRIP++: their forecasts are assembled differently (``GripPP._predict``)
NETS = {"grip_pp": {}, "grip_positions": {"input": "position", "decoder_residual": False}}


@pytest.mark.parametrize("kind", NETS)
@pytest.mark.parametrize("precision", ["bf16", "16"])
def test_mixed_precision_on_the_gpu_scores_close_to_float32(synthetic_scenes: Path,
                                                            precision: str, kind: str) -> None:
    arrays = load_split(synthetic_scenes, "test")
    full = Predictor(_net(**NETS[kind]), device="cuda")
    mixed = Predictor(_net(**NETS[kind]), device="cuda", precision=precision)
    d = evaluate_predictor(mixed, arrays).metrics["wsade"] - \
        evaluate_predictor(full, arrays).metrics["wsade"]
    assert abs(d) < 0.01


def test_a_training_step_on_the_gpu_matches_the_cpus(synthetic_scenes: Path) -> None:
    from grip_lightning.data import ScenesDataModule
    from grip_lightning.train.module import GripModule

    dm = ScenesDataModule(str(synthetic_scenes), batch_size=8, rotate_p=0.0)
    batch = next(iter(dm.train_dataloader()))
    losses, grads = [], []
    for device in ("cpu", "cuda"):
        module = GripModule(_net(dropout=0.0).train(), loss="wsade").to(device)
        loss = module.training_loss(batch.to(device))
        loss.backward()
        losses.append(float(loss.detach()))
        grads.append(module.net.lift.weight.grad.detach().cpu())
    assert losses[0] == pytest.approx(losses[1], rel=1e-4)
    assert torch.allclose(grads[0], grads[1], atol=1e-4)


def test_the_online_predict_answers_from_the_gpu(synthetic_scenes: Path) -> None:
    from grip_lightning.experiments.bench import _scene_of

    scene = _scene_of(load_split(synthetic_scenes, "test"), 6)
    cpu, gpu = Predictor(_net()), Predictor(_net(), device="cuda")
    a, b = cpu.predict(scene), gpu.predict(scene)
    assert a.select("agent_id", "step").equals(b.select("agent_id", "step"))
    assert np.abs(a["x"].to_numpy() - b["x"].to_numpy()).max() < 1e-3
