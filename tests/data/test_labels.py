"""NGSIM's lane and maneuver labels from the contract to the batch: the rule, the loader,
padding, re-splits, subsets, rotation, and their absence everywhere else (None)."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from grip_lightning.data import SceneCollator
from grip_lightning.data.batch import maneuver_labels_t
from grip_lightning.data.contract import (
    ContractError,
    SceneArrays,
    concat_arrays,
    load_split,
    maneuver_labels,
    observed_as_windows,
    score_centers,
)
from grip_lightning.data.graph import GraphConfig
from grip_lightning.prep.scenes import with_labels

H, T, DT = 15, 40, 0.2  # NGSIM: 15 + 25 steps of 0.2 s


def track(speed_hist: float = 10.0, speed_fut: float = 10.0, lanes=(3,) * T) -> tuple:
    """One agent's (lane, y, valid) over the window, observed everywhere."""
    v = np.where(np.arange(T) < H, speed_hist, speed_fut) * DT
    y = np.concatenate([[0.0], np.cumsum(v[1:])])
    return np.array(lanes, dtype=np.int16), y, np.ones(T, dtype=bool)


def labels_of(*tracks) -> tuple[list[int], list[int]]:
    lane, y, valid = (np.stack(a) for a in zip(*tracks, strict=True))
    lat, lon = maneuver_labels(lane, y, valid, H, DT)
    assert lat.dtype == np.int8 and lon.dtype == np.int8
    return lat.tolist(), lon.tolist()


# ------------------------------------------------------------------ the rule
def test_lateral_lane_change_4_s_either_side():
    keep = track()
    left_later = track(lanes=[3] * 30 + [2] * 10)  # t0 = 14, lane 2 at step 30 <= 34
    right_later = track(lanes=[3] * 30 + [4] * 10)
    too_late = track(lanes=[3] * 35 + [2] * 5)  # first seen at step 35 > t0 + 20
    right_earlier = track(lanes=[2] * 3 + [3] * 37)  # lower earlier: moved right
    left_earlier = track(lanes=[4] * 3 + [3] * 37)
    back_and_forth = track(lanes=[3] * 20 + [4] * 5 + [3] * 15)  # same lane at t0 + 20
    right_first = track(lanes=[2] * 3 + [3] * 20 + [2] * 17)  # right earlier wins over left
    lat, _ = labels_of(keep, left_later, right_later, too_late, right_earlier, left_earlier,
                       back_and_forth, right_first)
    assert lat == [0, 1, 2, 0, 2, 1, 0, 2]


def test_lateral_ends_of_a_track_and_unknowns():
    gone = track(lanes=[3] * 20 + [2] * 20)
    gone[2][21:] = False  # leaves the window at step 20: its last valid step (lane 2) counts
    late = track(lanes=[2] * 10 + [3] * 30)
    late[2][:8] = False  # first valid step 8 (lane 2): within t0 - 4 s
    unknown_now = track(lanes=[3] * 14 + [-1] + [3] * 25)  # lane unknown at t0
    alone = track()
    alone[2][:] = False
    alone[2][H - 1] = True  # only the t0 step: nothing to compare
    unseen = track()
    unseen[2][:H] = False  # not observed: no t0
    lat, lon = labels_of(gone, late, unknown_now, alone, unseen)
    assert lat == [1, 2, -1, -1, -1]
    assert lon[3:] == [-1, -1]


def test_longitudinal_braking_below_0_8_of_the_history_speed():
    steady = track(10, 10)
    braking = track(10, 7.9)
    mild = track(10, 8.1)
    faster = track(10, 15)
    stopped = track(0, 5)  # history speed 0: unknown
    backwards = track(-2, -2)
    no_future = track(10, 5)
    no_future[2][H:] = False
    no_history = track(10, 5)
    no_history[2][: H - 1] = False  # only t0 observed
    _, lon = labels_of(steady, braking, mild, faster, stopped, backwards, no_future, no_history)
    assert lon == [0, 1, 0, 0, -1, -1, -1, -1]


def test_longitudinal_uses_the_window_ends_and_3_s_back_5_s_ahead():
    # t0 = 14: the history mean runs from step 0 (t0 - 3 s is before the window), the
    # future one to step 39 = t0 + 5 s
    a = track(10, 10)
    a[1][30:] = a[1][29]  # stops at step 29: future mean = 15/25 of the history's < 0.8
    b = track(10, 10)
    b[1][H + 20 :] = b[1][H + 19]  # stops at t0 + 20: 20/25 = 0.8 exactly, not below
    _, lon = labels_of(a, b)
    assert lon == [1, 0]


def test_numpy_and_torch_rules_agree():
    rng = np.random.default_rng(3)
    n = 400
    lane = np.cumsum(rng.random((n, T)) < 0.05, axis=1) * rng.choice([-1, 1], (n, 1)) + 4
    lane[rng.random((n, T)) < 0.03] = -1
    valid = rng.random((n, T)) > 0.15
    valid[rng.random(n) < 0.2, : H // 2] = False
    speed = rng.uniform(-1, 12, (n, 1)) + rng.normal(0, 3, (n, T)).cumsum(1) * 0.2
    y = np.cumsum(speed * DT, axis=1)
    for h in (1, 2, 7, H, 30, T - 1):
        want = maneuver_labels(lane, y, valid, h, DT)
        got = maneuver_labels_t(torch.from_numpy(lane), torch.from_numpy(y),
                                torch.from_numpy(valid), h, DT)
        assert np.array_equal(got[0].numpy(), want[0]) and np.array_equal(got[1].numpy(),
                                                                         want[1]), h
    assert set(want[0].tolist()) == {-1, 0, 1, 2} and set(want[1].tolist()) == {-1, 0, 1}


# ------------------------------------------------------------------ arrays and batches
def ngsim_like(seed: int = 0, sizes=(1, 4, 7, 3)) -> SceneArrays:
    """Scenes of cars along y with lane changes, gaps and a late entry; labels by the rule."""
    rng = np.random.default_rng(seed)
    n = sum(sizes)
    y = 100 + rng.uniform(0, 50, (n, 1)) + np.cumsum(rng.uniform(5, 15, (n, T)) * DT, axis=1)
    x = 1.8 + 3.66 * rng.integers(0, 5, (n, 1)) + np.cumsum(rng.normal(0, 0.3, (n, T)), axis=1)
    valid = np.ones((n, T), dtype=bool)
    valid[1, 30:] = False
    valid[2, :20] = False  # enters in the future: unobserved
    valid[3, 5:8] = False
    lane = np.where(valid, np.clip(np.floor(x / 3.66) + 1, 1, 6), -1).astype(np.int16)
    pos = np.stack([x, y], -1).astype(np.float32)
    pos[~valid] = 0
    lat, lon = maneuver_labels(lane, pos[..., 1], valid, H, DT)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    s = len(sizes)
    return SceneArrays(
        pos=pos, valid=valid, agent_type=np.ones(n, np.int64), agent_id=np.arange(n) + 100,
        scored=valid[:, H - 1].copy(), offsets=offsets, scene_id=np.arange(s, dtype=np.int64),
        start_frame=np.zeros(s, np.int64), source=["ngsim"] * s, history=H, dt_seconds=DT,
        center=np.isin(np.arange(n), offsets[:-1]), lane=lane, lat_maneuver=lat,
        lon_maneuver=lon,
    )


def slots(a: SceneArrays, b, scenes) -> list[tuple[int, int, int]]:
    """(batch row, slot, agent row in a) for every real slot."""
    out = []
    for r, s in enumerate(scenes):
        for k in range(int(b.agent_mask[r].sum())):
            out.append((r, k, int(a.offsets[s]) + k))
    return out


def test_batch_carries_labels_with_minus_one_padding():
    a = ngsim_like()
    assert a.lat_maneuver is not None and {0, 1, 2} <= set(a.lat_maneuver.tolist())
    scenes = [3, 0, 2]
    b = SceneCollator(a)(scenes)
    assert b.lane.shape == b.valid.shape and b.lane.dtype == torch.int64
    assert b.lat_maneuver.shape == b.agent_mask.shape and b.lat_maneuver.dtype == torch.int64
    assert b.lon_maneuver.dtype == torch.int64
    assert (b.lane[~b.valid] == -1).all()
    assert (b.lat_maneuver[~b.agent_mask] == -1).all()
    assert (b.lon_maneuver[~b.agent_mask] == -1).all()
    for r, k, i in slots(a, b, scenes):
        assert b.lane[r, k].tolist() == a.lane[i].tolist()
        assert (b.lat_maneuver[r, k], b.lon_maneuver[r, k]) == (a.lat_maneuver[i],
                                                                  a.lon_maneuver[i])
    capped = SceneCollator(a, GraphConfig(max_agents=2))(scenes)
    assert capped.lane.shape[1] == 2
    assert torch.equal(capped.lat_maneuver, b.lat_maneuver[:, :2])
    assert b.to("cpu").lane is not None


def test_rotation_keeps_the_labels():
    a = ngsim_like(1)
    plain = SceneCollator(a)([0, 1, 2, 3])
    turned = SceneCollator(a, rotate_p=1.0)([0, 1, 2, 3], seed=5)
    assert (turned.rotation != 0).all()
    for f in ("lane", "lat_maneuver", "lon_maneuver"):
        assert torch.equal(getattr(turned, f), getattr(plain, f)), f
    # re-split views undo the rotation for the along-the-road speed
    for h in (3, 10, 20):
        p, q = plain.split_labels(h), turned.split_labels(h)
        assert all(torch.equal(p[k], q[k]) for k in p), h


def test_resplits_recompute_maneuvers_at_the_new_split_point():
    a = ngsim_like(2)
    scenes = [0, 1, 2, 3]
    collate = SceneCollator(a)
    base = collate(scenes)
    # at the prepared history the stored labels are what the rule gives
    same = base.split_labels(H)
    assert torch.equal(same["lat_maneuver"], base.lat_maneuver)
    assert torch.equal(same["lon_maneuver"], base.lon_maneuver)
    assert torch.equal(same["lane"], base.lane)
    changed = 0
    for h in (2, 8, 25, T - 1):
        b = collate(scenes, history=h)
        end = h + T - H
        pad = max(end - T, 0)
        assert b.lane.shape == b.valid.shape, h
        assert (b.lane[~b.valid] == -1).all(), h
        assert torch.equal(b.lane[:, :, : min(end, T)], base.lane[:, :, :end]), h
        if pad:
            assert (b.lane[:, :, T:] == -1).all()
        for r, k, i in slots(a, b, scenes):
            lane = np.full(end, -1, np.int16)
            lane[: min(end, T)] = a.lane[i, :end]
            valid = np.zeros(end, bool)
            valid[: min(end, T)] = a.valid[i, :end]
            y = np.zeros(end)
            y[: min(end, T)] = a.pos[i, :end, 1]
            lat, lon = maneuver_labels(lane[None], y[None], valid[None], h, DT)
            assert (b.lat_maneuver[r, k], b.lon_maneuver[r, k]) == (lat[0], lon[0]), (h, i)
        assert (b.lat_maneuver[~b.agent_mask] == -1).all()
        # the training views (split_labels) agree with the collator's re-split
        view = base.split_labels(h)
        for f in ("lane", "lat_maneuver", "lon_maneuver"):
            assert torch.equal(view[f], getattr(b, f)), (h, f)
        changed += int((b.lon_maneuver != base.lon_maneuver).any())
    assert changed, "no split point changed a label: the test data are too tame"


def test_subsets_and_concatenation_keep_labels_aligned():
    a = ngsim_like(3)
    kept = a.with_history_only()
    assert len(kept.agent_id) < len(a.agent_id)
    for j, aid in enumerate(kept.agent_id):
        i = int(np.flatnonzero(a.agent_id == aid)[0])
        assert kept.lane[j].tolist() == a.lane[i].tolist()
        assert (kept.lat_maneuver[j], kept.lon_maneuver[j]) == (a.lat_maneuver[i],
                                                                a.lon_maneuver[i])
    c = score_centers(a)
    assert c.lane is a.lane and c.lat_maneuver is a.lat_maneuver
    both = concat_arrays([a, kept])
    assert np.array_equal(both.lane, np.concatenate([a.lane, kept.lane]))
    assert np.array_equal(both.lon_maneuver, np.concatenate([a.lon_maneuver,
                                                             kept.lon_maneuver]))
    b = SceneCollator(both)([a.num_scenes + 1])
    j0 = int(kept.offsets[1])
    n = int(b.agent_mask.sum())
    assert b.lat_maneuver[0, :n].tolist() == kept.lat_maneuver[j0 : j0 + n].tolist()
    no_labels = dataclasses.replace(a, lane=None, lat_maneuver=None, lon_maneuver=None)
    mixed = concat_arrays([a, no_labels])
    assert mixed.lane is None and mixed.lat_maneuver is None and mixed.lon_maneuver is None


def test_observed_as_windows_shifts_lanes_and_relabels():
    a = ngsim_like(4)
    w = observed_as_windows(a, 5)
    shift = H - 5
    assert (w.lane[:, :shift] == -1).all() and (w.lane[:, shift + H :] == -1).all()
    assert np.array_equal(w.lane[:, shift : shift + H], a.lane[:, :H])
    lat, lon = maneuver_labels(w.lane, w.pos[..., 1], w.valid, H, DT)
    assert np.array_equal(w.lat_maneuver, lat) and np.array_equal(w.lon_maneuver, lon)


# ------------------------------------------------------------------ contract files
def test_apolloscape_has_no_labels(synthetic_scenes):
    a = load_split(synthetic_scenes, "train")
    assert a.lane is None and a.lat_maneuver is None and a.lon_maneuver is None
    b = SceneCollator(a)([0, 1])
    assert b.lane is None and b.lat_maneuver is None and b.lon_maneuver is None
    assert all(v is None for v in b.split_labels(3).values())
    r = SceneCollator(a)([0, 1], history=3)
    assert r.lane is None and r.lat_maneuver is None
    with pytest.raises(ValueError, match="lane and maneuver inputs need NGSIM"):
        b.net_inputs(["lane"])


def _with_labels_folder(src, dest, lane_fn=None, lat_fn=None):
    """A copy of the prepared folder ``src`` whose train split has label columns."""
    shutil.copytree(src, dest)
    table = pq.read_table(dest / "train.parquet")
    n = table.num_rows
    steps = table.column("x").type.list_size
    valid = table.column("valid").combine_chunks().flatten().to_numpy(
        zero_copy_only=False).reshape(n, steps)
    lane = np.where(valid, (np.arange(n) % 5 + 1)[:, None], -1).astype(np.int16)
    lat = (np.arange(n) % 4 - 1).astype(np.int8)
    lon = (np.arange(n) % 3 - 1).astype(np.int8)
    if lane_fn:
        lane = lane_fn(lane)
    if lat_fn:
        lat = lat_fn(lat)
    pq.write_table(with_labels(table, lane, lat, lon), dest / "train.parquet")
    return lane, lat, lon, valid


def test_loader_reads_label_columns_and_checks_them(synthetic_scenes, tmp_path):
    lane, lat, lon, valid = _with_labels_folder(synthetic_scenes, tmp_path / "ok")
    a = load_split(tmp_path / "ok", "train")
    assert a.lane.dtype == np.int16 and a.lat_maneuver.dtype == np.int8
    assert np.array_equal(a.lane, lane) and np.array_equal(a.lat_maneuver, lat)
    assert np.array_equal(a.lon_maneuver, lon)
    assert load_split(tmp_path / "ok", "val").lane is None
    _with_labels_folder(synthetic_scenes, tmp_path / "bad_lat",
                        lat_fn=lambda v: np.where(np.arange(len(v)) == 3, 5, v))
    with pytest.raises(ContractError, match="lat_maneuver holds values outside"):
        load_split(tmp_path / "bad_lat", "train")
    _with_labels_folder(synthetic_scenes, tmp_path / "bad_lane",
                        lane_fn=lambda v: np.where(v == 3, 0, v))
    with pytest.raises(ContractError, match="lane holds values below -1 or 0"):
        load_split(tmp_path / "bad_lane", "train")


def test_training_split_views_carry_their_labels():
    """GripModule's ``train_all_splits`` views: each view's lanes and maneuvers are the
    batch's re-split at that history (not the prepared split point's)."""
    from grip_lightning.models import ConstantVelocity
    from grip_lightning.train.module import GripModule

    base = SceneCollator(ngsim_like(2))([0, 1, 2, 3])
    views = GripModule(net=ConstantVelocity(history=H, future=T - H)).split_views(base)
    assert [v.history for v in views] == list(range(2, T))
    for v in views:
        want = base.split_labels(v.history)
        assert v.lane.shape == v.valid.shape
        for f in ("lane", "lat_maneuver", "lon_maneuver"):
            assert torch.equal(getattr(v, f), want[f]), (v.history, f)
