"""ScenesDataModule and SceneCollator: padding, masks, origin, rotation, graph, determinism.

Prepared data comes from the synthetic ``synthetic_scenes`` fixture (tests/conftest.py);
only the real ApolloScape facts use ``prepared_apollo`` (marked ``real_data``).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from grip_lightning.data import SceneArrays, SceneCollator, ScenesDataModule, fixed_adjacency
from grip_lightning.data.contract import ContractError, load_split
from grip_lightning.data.datamodule import SceneBatchSampler
from grip_lightning.data.graph import GraphConfig
from grip_lightning.prep.scenes import split_counts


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
    b = SceneCollator(arr, GraphConfig(d_close=10.0))([0, 1, 2])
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
    col = SceneCollator(arr, GraphConfig(d_close=6.0, hops=2))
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
    b = SceneCollator(arr, GraphConfig(max_agents=7))([0])
    assert b.pos.shape[1] == 7 and b.scored.all()


def _valid_runs(valid: np.ndarray) -> dict[str, np.ndarray]:
    """Per agent (rows of ``valid``): appears after step 0, vanishes before the last step,
    misses a step between its first and last one."""
    t = np.arange(valid.shape[1])
    first = np.where(valid, t, valid.shape[1]).min(1)
    last = np.where(valid, t, -1).max(1)
    span = last - first + 1
    return {"appears": first > 0, "vanishes": last < valid.shape[1] - 1,
            "gap": valid.sum(1) < span}


# ------------------------------------------------------------------ the synthetic data itself
def test_synthetic_splits_manifest_and_variety(synthetic_scenes):
    import pyarrow.parquet as pq

    manifest = json.loads((synthetic_scenes / "manifest.json").read_text())
    assert {s: c["scenes"] for s, c in manifest["splits"].items()} == {
        "train": 60, "val": 15, "test": 15, "submit": 8}
    recs = manifest["recordings"]
    assert len(recs["train"]) == 4 and len(recs["val"]) == len(recs["test"]) == 1
    assert len(set(recs["train"]) | set(recs["val"]) | set(recs["test"])) == 6  # disjoint
    for split in ("train", "val", "test", "submit"):
        assert split_counts(pq.read_table(synthetic_scenes / f"{split}.parquet")) == \
            manifest["splits"][split]
    for split in ("train", "val", "test"):
        full = load_split(synthetic_scenes, split)
        seen = full.with_history_only()
        assert set(np.unique(full.agent_type)) == {1, 2, 3, 4, 5}
        # a one-agent scene and a > 40-agent scene in every split, also once history-only
        assert seen.sizes.min() == 1 and seen.sizes.max() > 40
        # agents seen only in the future, and agents appearing, vanishing, missing a step
        assert seen.pos.shape[0] < full.pos.shape[0]
        runs = _valid_runs(seen.valid)
        assert all(r.any() for r in runs.values()), split
        # plausible speeds (m/s at 2 Hz): pedestrians walk, vehicles stay under 90 km/h
        both = full.valid[:, 1:] & full.valid[:, :-1]
        speed = np.linalg.norm(np.diff(full.pos, axis=1), axis=-1) / full.dt_seconds
        for typ, top in ((1, 25.0), (2, 25.0), (3, 3.0), (4, 8.0), (5, 2.0)):
            sel = both & (full.agent_type == typ)[:, None]
            assert 0 <= speed[sel].max() < top, typ


def test_synthetic_build_is_deterministic(synthetic_scenes, make_synthetic_scenes, tmp_path):
    again = make_synthetic_scenes(tmp_path)
    read = lambda d: json.loads((d / "manifest.json").read_text())  # noqa: E731
    assert read(again) == read(synthetic_scenes)  # same fingerprint and file hashes
    other = make_synthetic_scenes(tmp_path / "other", seed=1)
    assert read(other)["files"] != read(synthetic_scenes)["files"]


def test_one_agent_and_many_agent_scenes_pad_to_the_widest(synthetic_scenes):
    arr = ScenesDataModule(str(synthetic_scenes)).arrays("val")  # history-only, as trained
    sizes = arr.sizes
    h = arr.history
    one, many = int(np.argmin(sizes)), int(np.argmax(sizes))
    # a scene whose real agents include some absent at the last observed step
    absent = [s for s in range(arr.num_scenes)
              if not arr.valid[arr.offsets[s] : arr.offsets[s + 1], h - 1].all()]
    idx = [one, many, absent[0]]
    b = SceneCollator(arr, GraphConfig(d_close=10.0, hops=2))(idx)
    n = sizes[idx]
    width = int(n.max())
    assert sizes[one] == 1 and width > 40
    assert b.pos.shape == (3, width, 12, 2) and b.adjacency.shape == (3, 3, width, width)
    assert b.agent_mask.sum(1).tolist() == n.tolist()
    pad = ~b.agent_mask
    # padded slots: no steps, zero positions, unscored, type 0, id -1, no graph entries at all
    assert not b.valid[pad].any() and (b.pos[pad] == 0).all() and not b.scored[pad].any()
    assert (b.agent_type[pad] == 0).all() and (b.agent_id[pad] == -1).all()
    assert (b.adjacency.permute(0, 2, 1, 3)[pad] == 0).all()  # rows
    assert (b.adjacency.permute(0, 3, 1, 2)[pad] == 0).all()  # columns
    # real slots: the stored agents in order, scored = present at the last observed step,
    # scored first, self edge in A_0; the paper normalisation is symmetric
    for k, s in enumerate(idx):
        lo, hi = arr.offsets[s], arr.offsets[s + 1]
        np.testing.assert_array_equal(b.agent_id[k, : n[k]].numpy(), arr.agent_id[lo:hi])
        np.testing.assert_array_equal(b.agent_type[k, : n[k]].numpy(), arr.agent_type[lo:hi])
        sc = b.scored[k, : n[k]].numpy()
        np.testing.assert_array_equal(sc, arr.valid[lo:hi, h - 1])
        assert not np.any(np.diff(sc.astype(int)) > 0)
        assert (torch.diagonal(b.adjacency[k, 0])[: n[k]] > 0).all()
        world = b.to_world(b.pos)[k, : n[k]].numpy()
        v = arr.valid[lo:hi]
        np.testing.assert_allclose(world[v], arr.pos[lo:hi][v], atol=1e-4)
    torch.testing.assert_close(b.adjacency, b.adjacency.transpose(-1, -2))
    # real agents absent at the last observed step: their own A_0 edge, no neighbours
    gone = b.agent_mask & ~b.valid[:, :, h - 1]
    assert gone.any() and (b.adjacency[:, 0].diagonal(dim1=-2, dim2=-1)[gone] > 0).all()
    assert (b.adjacency[:, 1:].permute(0, 2, 1, 3)[gone] == 0).all()
    # the one-agent scene: self edge only, origin at its last observed position
    assert float(b.adjacency[0, 1:].abs().sum()) == 0
    assert float(b.adjacency[0, 0, 0, 0]) == pytest.approx(1 / 1.001)
    np.testing.assert_allclose(b.origin[0].numpy(), arr.pos[arr.offsets[one], h - 1], atol=1e-6)
    # the crowd has neighbours, and agents appearing / vanishing / missing a step
    assert b.adjacency[1, 1].count_nonzero() > 0 and b.adjacency[1, 2].count_nonzero() > 0
    runs = _valid_runs(b.valid[1, : n[1]].numpy())
    assert all(r.any() for r in runs.values())


def test_max_agents_cap_on_the_crowd_keeps_the_scored_agents(synthetic_scenes):
    arr = ScenesDataModule(str(synthetic_scenes)).arrays("val")
    many = int(np.argmax(arr.sizes))
    lo = arr.offsets[many]
    n_scored = int(arr.scored[lo : arr.offsets[many + 1]].sum())
    assert 1 < n_scored < arr.sizes[many]
    b = SceneCollator(arr, GraphConfig(max_agents=n_scored))([many])
    assert b.pos.shape[1] == n_scored and b.agent_mask.all() and b.scored.all()
    np.testing.assert_array_equal(b.agent_id[0].numpy(), arr.agent_id[lo : lo + n_scored])


def test_history_only_drops_future_only_agents(synthetic_scenes):
    full = load_split(synthetic_scenes, "val")
    kept = full.with_history_only()
    has_hist = full.valid[:, : full.history].any(1)
    assert kept.pos.shape[0] == int(has_hist.sum()) < full.pos.shape[0]
    assert kept.num_scenes == full.num_scenes and kept.scored.sum() == full.scored.sum()
    for s in range(full.num_scenes):
        a, b = full.offsets[s], full.offsets[s + 1]
        ids = full.agent_id[a:b][has_hist[a:b]]
        np.testing.assert_array_equal(kept.agent_id[kept.offsets[s] : kept.offsets[s + 1]], ids)


def test_split_loads_and_matches_parquet(synthetic_scenes):
    dm = ScenesDataModule(str(synthetic_scenes), eval_batch_size=4)
    arr = dm.arrays("val")
    b = next(iter(dm.val_dataloader()))
    assert b.pos.shape[0] == 4 and b.history == 6 and b.future == 6
    assert dm.dt_seconds == 0.5
    n0 = int(arr.offsets[1] - arr.offsets[0])
    world = b.to_world(b.pos)[0, :n0].numpy()
    v = arr.valid[:n0]
    np.testing.assert_allclose(world[v], arr.pos[:n0][v], atol=1e-4)
    # scored agents first in every scene
    for k in range(b.pos.shape[0]):
        sc = b.scored[k][b.agent_mask[k]].numpy()
        assert not np.any(np.diff(sc.astype(int)) > 0)
    sizes = [x.pos.shape[0] for x in dm.val_dataloader()]
    assert sizes == [4, 4, 4, 3] and sum(sizes) == arr.num_scenes


def test_transductive_adds_the_submit_scenes_to_train(synthetic_scenes):
    plain = ScenesDataModule(str(synthetic_scenes)).arrays("train")
    dm = ScenesDataModule(str(synthetic_scenes), transductive=True, transductive_history=3)
    both = dm.arrays("train")
    submit = load_split(synthetic_scenes, "submit")
    assert both.num_scenes == plain.num_scenes + submit.num_scenes
    extra = both.valid[plain.pos.shape[0] :]
    # 3 steps of history at the end of the history slots, 3 observed steps as future
    assert not extra[:, :3].any() and not extra[:, 9:].any() and extra[:, 3:9].any()
    assert dm.arrays("val").num_scenes == 15  # other splits untouched


def test_extra_train_joins_training_only_and_needs_the_same_time_grid(synthetic_scenes,
                                                                     tmp_path):
    plain = ScenesDataModule(str(synthetic_scenes))
    other = load_split(synthetic_scenes, "val")
    dm = ScenesDataModule(str(synthetic_scenes),
                          extra_train=[f"{synthetic_scenes}:val", str(synthetic_scenes)])
    train = dm.arrays("train")
    n = plain.arrays("train").num_scenes
    assert train.num_scenes == 2 * n + other.num_scenes  # FOLDER alone is its train split
    assert np.array_equal(train.pos[: plain.arrays("train").pos.shape[0]],
                          plain.arrays("train").pos)
    for split in ("val", "test"):
        assert dm.arrays(split).num_scenes == plain.arrays(split).num_scenes
    # the folds cut data_dir's recordings; the extra scenes only join the training part
    folds = ScenesDataModule(str(synthetic_scenes), folds=3, fold=0)
    with_extra = ScenesDataModule(str(synthetic_scenes), folds=3, fold=0,
                                  extra_train=[f"{synthetic_scenes}:val"])
    assert (with_extra.arrays("train").num_scenes
            == folds.arrays("train").num_scenes + other.num_scenes)
    assert with_extra.arrays("val").num_scenes == folds.arrays("val").num_scenes
    for key, value in (("dt_seconds", 0.4), ("history", 5)):
        bad = tmp_path / key
        shutil.copytree(synthetic_scenes, bad)
        m = json.loads((bad / "manifest.json").read_text())
        (bad / "manifest.json").write_text(json.dumps({**m, key: value}))
        with pytest.raises(ContractError, match=rf"{bad}/manifest.json: extra_train needs "
                           rf"{key} {m[key]} .* got {value}"):
            ScenesDataModule(str(synthetic_scenes), extra_train=[str(bad)])
    with pytest.raises(ContractError, match=r"nope.parquet: not found \(extra_train "):
        ScenesDataModule(str(synthetic_scenes), extra_train=[f"{synthetic_scenes}:train+nope"])
    with pytest.raises(ContractError, match="grip prepare"):
        ScenesDataModule(str(synthetic_scenes), extra_train=[str(tmp_path / "absent")])


def test_size_buckets_cover_every_scene_once_and_replay(synthetic_scenes):
    sizes = load_split(synthetic_scenes, "train").sizes
    plain = SceneBatchSampler(len(sizes), 4, shuffle=True, seed=0)
    bucketed = SceneBatchSampler(len(sizes), 4, shuffle=True, seed=0, sizes=sizes,
                                 bucket_batches=5)
    for s in (plain, bucketed):
        seen = sorted(i for _, b, _h in s for i in b)
        assert seen == list(range(len(sizes)))
    padded = {name: sum(len(b) * sizes[b].max() for _, b, _h in s)
              for name, s in (("plain", plain), ("bucketed", bucketed))}
    assert padded["bucketed"] < padded["plain"]
    bucketed.set_epoch(1)
    again = SceneBatchSampler(len(sizes), 4, shuffle=True, seed=0, sizes=sizes,
                              bucket_batches=5)
    again.set_epoch(1)
    assert list(bucketed) == list(again)
    again.set_epoch(2)
    assert list(bucketed) != list(again)


def test_size_buckets_cut_the_real_padding(prepared_apollo):
    """The real ApolloScape size mix: buckets of 20 batches cut the padding by > 30%."""
    sizes = load_split(prepared_apollo, "train").sizes
    plain = SceneBatchSampler(len(sizes), 64, shuffle=True, seed=0)
    bucketed = SceneBatchSampler(len(sizes), 64, shuffle=True, seed=0, sizes=sizes,
                                 bucket_batches=20)
    padded = {name: sum(len(b) * sizes[b].max() for _, b, _h in s)
              for name, s in (("plain", plain), ("bucketed", bucketed))}
    assert padded["bucketed"] < 0.7 * padded["plain"]


def test_train_order_is_seeded_and_workers_agree(synthetic_scenes):
    def first_ids(seed, workers):
        dm = ScenesDataModule(str(synthetic_scenes), batch_size=16, seed=seed,
                              num_workers=workers)
        return next(iter(dm.train_dataloader())).scene_id.tolist()

    assert first_ids(0, 0) == first_ids(0, 0)
    assert first_ids(0, 0) != first_ids(1, 0)
    assert first_ids(0, 1) == first_ids(0, 0)


def test_missing_folder_and_split_errors(tmp_path, synthetic_scenes):
    with pytest.raises(ContractError, match="grip prepare"):
        load_split(tmp_path, "train")
    with pytest.raises(ContractError, match=r"'nope' not found .*'submit'"):
        load_split(synthetic_scenes, "nope")


def test_split_points_train_each_batch_at_every_history(synthetic_scenes):
    """split_points: each training batch comes once per history 1..T-1 in a row, same
    scenes and rotation, the graph and the scored set at the new last observed step;
    evaluation keeps the prepared split."""
    dm = ScenesDataModule(str(synthetic_scenes), batch_size=16, rotate_p=1.0,
                          split_points=True, split_min_history=2)
    plain = ScenesDataModule(str(synthetic_scenes), batch_size=16)
    loader = dm.train_dataloader()
    assert len(loader) == 10 * len(plain.train_dataloader())  # histories 2..11
    views = [b for _, b in zip(range(10), loader, strict=False)]
    assert [v.history for v in views] == list(range(2, 12))
    assert all(torch.equal(v.scene_id, views[0].scene_id) for v in views)
    assert all(torch.equal(v.rotation, views[0].rotation) for v in views)
    for v in views:
        assert v.pos.shape[2] == v.history + 6  # the same future length, padded at the end
        assert torch.equal(v.scored, v.valid[:, :, v.history - 1])
        late = v.history + 6 > 12
        assert not late or not v.valid[:, :, 12:].any()
    rebuilt = views[0].graph.adjacency(views[0].pos[:, :, 1], views[0].valid[:, :, 1],
                                       real=views[0].agent_mask)
    torch.testing.assert_close(views[0].adjacency, rebuilt)
    assert next(iter(dm.val_dataloader())).history == 6
    with pytest.raises(ValueError, match="split point"):
        dm.collator("train")([0], history=12)


def test_split_points_keep_agents_first_seen_after_the_prepared_history(synthetic_scenes):
    """history_only is against the prepared history: with split points it is not applied to
    the train split, so an agent first seen at steps 6..h-1 is there, and scored, in the
    views that observe it."""
    resplit = ScenesDataModule(str(synthetic_scenes), split_points=True)
    plain = ScenesDataModule(str(synthetic_scenes))
    full = load_split(synthetic_scenes, "train")
    kept = len(resplit.arrays("train").agent_id)
    assert kept == len(full.agent_id) > len(plain.arrays("train").agent_id)
    late = ~full.valid[:, :6].any(1) & full.valid[:, 6:11].any(1)
    assert late.any()
    i = int(np.flatnonzero(late)[0])
    t = 6 + int(np.flatnonzero(full.valid[i, 6:11])[0])  # first seen at step t >= 6
    scene = int(np.searchsorted(full.offsets, i, side="right") - 1)
    view = resplit.collator("train")([scene], history=t + 1)
    assert int(full.agent_id[i]) in view.agent_id[view.scored].tolist()
    lo, hi = plain.arrays("train").offsets[scene : scene + 2]
    assert int(full.agent_id[i]) not in plain.arrays("train").agent_id[lo:hi].tolist()
    assert len(resplit.arrays("val").agent_id) == len(plain.arrays("val").agent_id)


def test_heading_is_read_and_turns_with_the_rotation(synthetic_scenes) -> None:
    """The contract reader loads ``heading`` (0 where invalid); a rotated batch carries the
    world heading plus the scene's rotation at every valid step, and a re-split keeps it."""
    arrays = load_split(synthetic_scenes, "train")
    assert arrays.heading is not None and arrays.heading.shape == arrays.valid.shape
    assert not arrays.heading[~arrays.valid].any()
    idx = list(range(6))
    plain = SceneCollator(arrays)(idx)
    turned = SceneCollator(arrays, rotate_p=1.0)(idx, seed=4)
    assert turned.rotation.abs().min() > 0
    want = (plain.heading + turned.rotation[:, None, None]) * plain.valid
    torch.testing.assert_close(turned.heading, want)
    assert turned.hist_heading.shape == turned.hist_pos.shape[:3]
    short = SceneCollator(arrays)(idx, history=3)
    torch.testing.assert_close(short.heading[:, :, :3], plain.heading[:, :, :3])


def test_quarter_rotation_turns_by_multiples_of_90_degrees(synthetic_scenes) -> None:
    arrays = load_split(synthetic_scenes, "train")
    idx = list(range(20))
    plain = SceneCollator(arrays)(idx)
    quarter = SceneCollator(arrays, rotate_p=1.0, rotation="quarter")(idx, seed=1)
    turns = quarter.rotation / (torch.pi / 2)
    torch.testing.assert_close(turns, turns.round())
    assert set(turns.round().int().tolist()) <= {1, 2, 3} and len(set(turns.tolist())) > 1
    # positions turned by the drawn angle; distances, and so the graph, unchanged
    c, s = torch.cos(quarter.rotation)[:, None, None], torch.sin(quarter.rotation)[:, None, None]
    x, y = plain.pos[..., 0], plain.pos[..., 1]
    torch.testing.assert_close(quarter.pos, torch.stack([c * x - s * y, s * x + c * y], -1),
                               atol=1e-4, rtol=0)
    torch.testing.assert_close(quarter.adjacency, plain.adjacency, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="rotation must be"):
        SceneCollator(arrays, rotation="any")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="rotation must be"):
        ScenesDataModule(str(synthetic_scenes), rotation="half")  # type: ignore[arg-type]


def test_mirror_reflects_scenes_and_to_world_undoes_it(synthetic_scenes) -> None:
    """``mirror_p``: x -> -x after the turn for the drawn scenes, headings pi - theta, the
    graph unchanged; ``to_world`` gives the world positions back; the rotation draws are
    those of a run without mirrors; lane data is refused."""
    arrays = load_split(synthetic_scenes, "train")
    idx = list(range(24))
    turned = SceneCollator(arrays, rotate_p=1.0)(idx, seed=3)
    both = SceneCollator(arrays, rotate_p=1.0, mirror_p=0.5)(idx, seed=3)
    torch.testing.assert_close(both.rotation, turned.rotation)  # same draws
    flip = both.mirrored
    assert flip is not None and 0 < int(flip.sum()) < len(idx)
    f = flip[:, None, None]
    want = torch.stack([torch.where(f, -turned.pos[..., 0], turned.pos[..., 0]),
                        turned.pos[..., 1]], -1)
    torch.testing.assert_close(both.pos, want)
    torch.testing.assert_close(both.adjacency, turned.adjacency, atol=1e-5, rtol=0)
    torch.testing.assert_close(both.heading, torch.where(f, torch.pi - turned.heading,
                                                         turned.heading) * turned.valid)
    real = both.valid[..., None]
    torch.testing.assert_close(both.to_world(both.pos) * real, turned.to_world(turned.pos) * real)
    assert SceneCollator(arrays)(idx).mirrored is None
    dm = ScenesDataModule(str(synthetic_scenes), mirror_p=1.0)
    assert dm.collator("train", train=True).mirror_p == 1.0
    assert dm.collator("val").mirror_p == 0.0  # training only
    with pytest.raises(ValueError, match="mirror_p must be"):
        SceneCollator(arrays, mirror_p=1.5)
    laned = replace(arrays, lane=np.ones(arrays.valid.shape, np.int16))
    with pytest.raises(ValueError, match="lane labels"):
        SceneCollator(laned, mirror_p=0.5)
