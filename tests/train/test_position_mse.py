"""``loss: position_mse``, the authors' loss of their commit of 2019-05-15: against a direct
computation over the masked future points."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from grip_lightning.data import SceneCollator, load_split
from grip_lightning.models import ConstantVelocity
from grip_lightning.train.module import GripModule, masked_position_mse


@pytest.fixture(scope="module")
def batch(synthetic_scenes):
    """The 15 synthetic val scenes (agents leaving before the future ends, agents seen only
    in the future: points the mask drops)."""
    arrays = load_split(synthetic_scenes, "val")
    return SceneCollator(arrays)(list(range(arrays.num_scenes)))


def test_position_mse_matches_a_loop_over_the_points(batch):
    rng = np.random.default_rng(2)
    pred = batch.fut_pos + torch.from_numpy(rng.normal(0, 3, size=batch.fut_pos.shape)).float()
    mask = batch.fut_valid & batch.scored[:, :, None]
    p, t, m = pred.double().numpy(), batch.fut_pos.double().numpy(), mask.numpy()
    terms = [((p[b, n, s] / 150.0 - t[b, n, s] / 150.0) ** 2).sum()
             for b, n, s in zip(*np.nonzero(m), strict=True)]
    assert len(terms) == int(mask.sum()) > 0
    want = sum(terms) / len(terms)
    assert float(masked_position_mse(pred, batch.fut_pos, mask)) == pytest.approx(want, rel=1e-5)
    module = GripModule(ConstantVelocity(), loss="position_mse")
    assert float(module.compute_loss(pred, batch)) == pytest.approx(want, rel=1e-5)
    # no masked point: 0, not a division by zero
    none = torch.zeros_like(mask)
    assert float(masked_position_mse(pred, batch.fut_pos, none)) == 0.0


def test_unknown_loss_names_position_mse():
    with pytest.raises(ValueError, match="position_mse"):
        GripModule(ConstantVelocity(), loss="mse")
