"""The batch path's batches: scenes of similar size together (``batches_by_size``), and
``predict_split``'s rows back in scene order whatever the batches held."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from grip_lightning.data.contract import load_split
from grip_lightning.data.graph import GraphConfig
from grip_lightning.deploy.predictor import Predictor, batches_by_size
from grip_lightning.models import GripPP


def _padded_pairs(agents: np.ndarray, batches: list[np.ndarray]) -> int:
    return sum(len(b) * int(agents[b].max()) ** 2 for b in batches)


@pytest.mark.parametrize("batch_size", [1, 2, 5, 128])
def test_batches_by_size_take_every_scene_once_by_size(batch_size):
    agents = np.random.default_rng(0).integers(1, 45, size=37)
    batches = list(batches_by_size(agents, batch_size))
    flat = np.concatenate(batches)
    assert sorted(flat.tolist()) == list(range(37))  # each scene once
    assert [len(b) for b in batches] == [min(batch_size, 37 - lo)
                                         for lo in range(0, 37, batch_size)]
    for b in batches:
        assert (np.diff(b) > 0).all()  # ascending within a batch
    if batch_size == 1:
        assert flat.tolist() == list(range(37))  # one scene at a time: in order
    else:  # by size: no batch holds a scene smaller than one of the batch before
        for a, b in zip(batches[:-1], batches[1:], strict=True):
            assert agents[a].max() <= agents[b].min()
        file_order = [np.arange(lo, min(lo + batch_size, 37)) for lo in range(0, 37, batch_size)]
        assert _padded_pairs(agents, batches) <= _padded_pairs(agents, file_order)
    # ties keep their order (stable), so the batches are the same every run
    assert [b.tolist() for b in batches_by_size(np.ones(5, int), 2)] == [[0, 1], [2, 3], [4]]


def test_predict_split_rows_are_in_scene_order_whatever_the_batches(synthetic_scenes):
    """Batches of 3 by size mix scenes from all over the split; the rows come back as at
    batch 1 (scene, then step, then slot), the same forecasts to float32 rounding."""
    test = load_split(synthetic_scenes, "test")
    torch.manual_seed(0)
    p = Predictor(GripPP(hidden_channels=8, r=2, num_seq2seq=1, num_blocks=1).eval(),
                  GraphConfig())
    p.lean = lambda: None  # type: ignore[method-assign]  # the batch path at batch 1 too
    batches = [s.indices for s in p.iter_split(test, 3)]
    assert any((np.diff(b) > 1).any() for b in batches)  # not neighbours: the reorder runs
    one, three = p.predict_split(test, batch_size=1), p.predict_split(test, batch_size=3)
    assert one.drop("x", "y").equals(three.drop("x", "y"))
    for c in ("x", "y"):
        np.testing.assert_allclose(three[c].to_numpy(), one[c].to_numpy(), rtol=0, atol=1e-4)
    where = {int(sid): i for i, sid in enumerate(test.scene_id)}
    assert len(where) == test.num_scenes
    assert (np.diff([where[int(s)] for s in one["scene_id"].to_numpy()]) >= 0).all()
