"""GraphConfig: the one home of the graph settings, and every consumer reading it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from grip_lightning.data.collate import SceneCollator
from grip_lightning.data.contract import SceneArrays
from grip_lightning.data.graph import GraphConfig, fixed_adjacency


def line_scene(n: int, gap: float = 4.0, history: int = 6, future: int = 6) -> SceneArrays:
    """One scene of n agents on a line, ``gap`` metres apart, all observed throughout."""
    steps = history + future
    x = np.arange(n, dtype=np.float32)[:, None] * gap + np.arange(steps, dtype=np.float32)
    pos = np.stack([x, np.zeros_like(x)], axis=-1)
    return SceneArrays(
        pos=pos, valid=np.ones((n, steps), bool), agent_type=np.ones(n, np.int64),
        agent_id=np.arange(n, dtype=np.int64), scored=np.ones(n, bool),
        offsets=np.array([0, n], np.int64), scene_id=np.zeros(1, np.int64),
        start_frame=np.zeros(1, np.int64), source=["synthetic"], history=history,
        dt_seconds=0.5,
    )


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"d_close": -5.0}, "d_close"), ({"d_close": float("nan")}, "d_close"),
    ({"hops": -1}, "hops"), ({"hops": 1.5}, "hops"), ({"graph_norm": "row"}, "graph_norm"),
    ({"alpha": 0.0}, "alpha"), ({"max_agents": 0}, "max_agents"),
])
def test_bad_settings_are_refused_with_the_key_named(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        GraphConfig(**kwargs)


def test_from_hparams_picks_its_keys_and_round_trips() -> None:
    g = GraphConfig(d_close=7.5, hops=2, graph_norm="column", max_agents=None)
    assert GraphConfig.from_hparams({**g.as_dict(), "batch_size": 64}) == g
    assert GraphConfig.from_hparams(None) == GraphConfig()
    assert g.k == 3


def test_adjacency_is_fixed_adjacency_with_these_settings() -> None:
    pos = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]]])
    present = torch.ones(1, 3, dtype=torch.bool)
    g = GraphConfig(d_close=6.0, hops=2, graph_norm="column")
    torch.testing.assert_close(g.adjacency(pos, present),
                               fixed_adjacency(pos, present, 6.0, 2, "column", 0.001))


def test_collator_builds_the_graph_and_slots_from_its_config() -> None:
    """d_close decides the edges, hops the number of matrices, max_agents the slots; the
    batch carries the config it was built with."""
    arrays = line_scene(5, gap=4.0)
    near = SceneCollator(arrays, GraphConfig(d_close=5.0))([0])
    far = SceneCollator(arrays, GraphConfig(d_close=9.0, hops=2))([0])
    capped = SceneCollator(arrays, GraphConfig(max_agents=3))([0])
    assert near.adjacency.shape == (1, 2, 5, 5) and far.adjacency.shape == (1, 3, 5, 5)
    edges = (near.adjacency[0, 1] > 0).sum().item()
    assert edges == 8  # 4 neighbouring pairs, both directions
    assert (far.adjacency[0, 1] > 0).sum().item() == 14  # 4 at 4 m + 3 at 8 m, both ways
    assert capped.pos.shape[1] == 3
    assert near.graph == GraphConfig(d_close=5.0)
    with pytest.raises(ValueError, match="rotate_p"):
        SceneCollator(arrays, rotate_p=1.5)


def test_train_all_splits_rebuilds_each_view_with_the_batch_graph() -> None:
    """The re-split views use the batch's own graph settings (not a default)."""
    from grip_lightning.models import ConstantVelocity
    from grip_lightning.train.module import GripModule

    arrays = line_scene(4, gap=4.0)
    module = GripModule(ConstantVelocity(), train_all_splits=True)
    for d_close, edges in ((5.0, 6), (0.0, 0)):
        batch = SceneCollator(arrays, GraphConfig(d_close=d_close, hops=1))([0])
        views = module.split_views(batch)
        assert len(views) == 10
        assert all(int((v.adjacency[0, 1] > 0).sum()) == edges for v in views)


def test_datamodule_validates_its_graph_settings_at_construction(tmp_path) -> None:
    from grip_lightning.data.datamodule import ScenesDataModule

    for kwargs, match in (({"d_close": -5.0}, "d_close"), ({"batch_size": 0}, "batch"),
                          ({"rotate_p": 2.0}, "rotate_p"), ({"hops": -1}, "hops")):
        with pytest.raises(ValueError, match=match):
            ScenesDataModule(str(tmp_path), **kwargs)
    dm = ScenesDataModule(str(tmp_path), d_close=7.0, hops=2, max_agents=50)
    assert dm.graph == GraphConfig(d_close=7.0, hops=2, max_agents=50)
