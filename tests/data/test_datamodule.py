"""ScenesDataModule and SceneCollator: padding, masks, origin, rotation, graph, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from grip_lightning.data import SceneArrays, SceneCollator, ScenesDataModule, fixed_adjacency
from grip_lightning.data.contract import ContractError, load_split


def _arrays(scenes: list[np.ndarray], valids: list[np.ndarray], history: int = 6) -> SceneArrays:
    """Synthetic split: scenes[s] is (n_s, T, 2) world positions."""
    pos = np.concatenate(scenes).astype(np.float32)
    valid = np.concatenate(valids)
    pos[~valid] = 0
    counts = [len(s) for s in scenes]
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    a = len(pos)
    scored = valid[:, history - 1].copy()
    return SceneArrays(
        pos=pos, valid=valid, agent_type=np.ones(a, np.int64), agent_id=np.arange(a),
        scored=scored, offsets=offsets, scene_id=np.arange(len(scenes), dtype=np.int64),
        start_frame=np.zeros(len(scenes), np.int64), source=["s"] * len(scenes),
        history=history, dt_seconds=0.5,
    )


def _scene(n: int, rng, t: int = 12, low: float = 300, high: float = 500):
    base = rng.uniform(low, high, size=(n, 1, 2))
    vel = rng.normal(0, 1, size=(n, 1, 2))
    pos = base + vel * np.arange(t)[None, :, None]
    return pos, np.ones((n, t), dtype=bool)


def test_padding_masks_and_world_roundtrip():
    rng = np.random.default_rng(0)
    s1, v1 = _scene(1, rng)
    s2, v2 = _scene(80, rng)
    s3, v3 = _scene(5, rng)
    # agents appearing and vanishing inside the window
    v3[0, :3] = False
    v3[1, 8:] = False
    v3[2, 5] = False  # absent at the last observed step: unscored, no neighbours
    arr = _arrays([s1, s2, s3], [v1, v2, v3])
    b = SceneCollator(arr, d_close=10.0)([0, 1, 2])
    assert b.pos.shape == (3, 80, 12, 2) and b.adjacency.shape == (3, 2, 80, 80)
    assert b.agent_mask.sum(1).tolist() == [1, 80, 5]
    assert not b.valid[0, 1:].any() and (b.agent_id[0, 1:] == -1).all()
    assert (b.pos[~b.valid] == 0).all()
    assert b.scored[2].tolist()[:5] == [True, True, False, True, True]
    world = b.to_world(b.pos)
    for k, (s, v) in enumerate([(s1, v1), (s2, v2), (s3, v3)]):
        got = world[k, : len(s)].numpy()
        np.testing.assert_allclose(got[v], s.astype(np.float32)[v], atol=1e-4)
    # the origin is the mean of agents seen at the last observed step
    np.testing.assert_allclose(
        b.origin[2].numpy(), s3.astype(np.float32)[v3[:, 5], 5].mean(0), atol=1e-6
    )
    # absent agent: self edge only
    assert b.adjacency[2, 1, 2].abs().sum() == 0 and b.adjacency[2, 0, 2, 2] > 0


def test_batch_graph_equals_per_scene_graph():
    rng = np.random.default_rng(1)
    scenes = [_scene(n, rng, low=0, high=25) for n in (3, 17, 9)]
    arr = _arrays([s for s, _ in scenes], [v for _, v in scenes])
    col = SceneCollator(arr, d_close=6.0, hops=2)
    b = col([0, 1, 2])
    for k, (s, _) in enumerate(scenes):
        n = len(s)
        alone = fixed_adjacency(
            torch.tensor(s[None, :, 5], dtype=torch.float32), torch.ones(1, n, dtype=torch.bool),
            6.0, 2,
        )[0]
        np.testing.assert_allclose(b.adjacency[k, :, :n, :n].numpy(), alone.numpy(), atol=1e-6)


def test_rotation_preserves_geometry_and_inverts():
    rng = np.random.default_rng(2)
    s, v = _scene(6, rng)
    arr = _arrays([s, s], [v, v])
    torch.manual_seed(0)
    b = SceneCollator(arr, rotate_p=1.0)([0, 1])
    assert (b.rotation != 0).all()
    plain = SceneCollator(arr)([0, 1])
    assert (plain.rotation == 0).all()
    d_rot = torch.cdist(b.pos[0, :, 5], b.pos[0, :, 5])
    d_plain = torch.cdist(plain.pos[0, :, 5], plain.pos[0, :, 5])
    torch.testing.assert_close(d_rot, d_plain, atol=1e-4, rtol=0)
    np.testing.assert_allclose(b.to_world(b.pos)[0].numpy(), s.astype(np.float32), atol=1e-4)


def test_max_agents_cap_keeps_scored_first():
    rng = np.random.default_rng(3)
    s, v = _scene(10, rng)
    v[7:, 5] = False  # three unscored agents stored last, as prepare orders them
    arr = _arrays([s], [v])
    b = SceneCollator(arr, max_agents=7)([0])
    assert b.pos.shape[1] == 7 and b.scored.all()


def test_history_only_drops_future_only_agents(prepared_apollo):
    full = load_split(prepared_apollo, "val")
    kept = full.with_history_only()
    has_hist = full.valid[:, : full.history].any(1)
    assert kept.pos.shape[0] == int(has_hist.sum()) < full.pos.shape[0]
    assert kept.num_scenes == full.num_scenes and kept.scored.sum() == full.scored.sum()
    for s in range(0, full.num_scenes, 37):
        a, b = full.offsets[s], full.offsets[s + 1]
        ids = full.agent_id[a:b][has_hist[a:b]]
        np.testing.assert_array_equal(kept.agent_id[kept.offsets[s] : kept.offsets[s + 1]], ids)


def test_real_split_loads_and_matches_parquet(prepared_apollo):
    dm = ScenesDataModule(str(prepared_apollo), eval_batch_size=64)
    arr = dm.arrays("val")
    b = next(iter(dm.val_dataloader()))
    assert b.pos.shape[0] == 64 and b.history == 6 and b.future == 6
    n0 = int(arr.offsets[1] - arr.offsets[0])
    world = b.to_world(b.pos)[0, :n0].numpy()
    v = arr.valid[:n0]
    np.testing.assert_allclose(world[v], arr.pos[:n0][v], atol=1e-4)
    # scored agents first in every scene
    for k in range(b.pos.shape[0]):
        sc = b.scored[k][b.agent_mask[k]].numpy()
        assert not np.any(np.diff(sc.astype(int)) > 0)
    total = sum(x.pos.shape[0] for x in dm.val_dataloader())
    assert total == arr.num_scenes


def test_size_buckets_cover_every_scene_once_and_cut_padding(prepared_apollo):
    from grip_lightning.data.datamodule import SceneBatchSampler

    sizes = load_split(prepared_apollo, "train").sizes
    plain = SceneBatchSampler(len(sizes), 64, shuffle=True, seed=0)
    bucketed = SceneBatchSampler(len(sizes), 64, shuffle=True, seed=0, sizes=sizes,
                                 bucket_batches=20)
    for s in (plain, bucketed):
        seen = sorted(i for _, b in s for i in b)
        assert seen == list(range(len(sizes)))
    padded = {name: sum(len(b) * sizes[b].max() for _, b in s)
              for name, s in (("plain", plain), ("bucketed", bucketed))}
    assert padded["bucketed"] < 0.7 * padded["plain"]
    bucketed.set_epoch(1)
    again = SceneBatchSampler(len(sizes), 64, shuffle=True, seed=0, sizes=sizes,
                              bucket_batches=20)
    again.set_epoch(1)
    assert list(bucketed) == list(again)


def test_train_order_is_seeded_and_workers_agree(prepared_apollo):
    def first_ids(seed, workers):
        dm = ScenesDataModule(str(prepared_apollo), batch_size=16, seed=seed, num_workers=workers)
        return next(iter(dm.train_dataloader())).scene_id.tolist()

    assert first_ids(0, 0) == first_ids(0, 0)
    assert first_ids(0, 0) != first_ids(1, 0)
    assert first_ids(0, 1) == first_ids(0, 0)


def test_missing_folder_and_split_errors(tmp_path, prepared_apollo):
    with pytest.raises(ContractError, match="grip prepare"):
        load_split(tmp_path, "train")
    with pytest.raises(ContractError, match="nope"):
        load_split(prepared_apollo, "nope")
