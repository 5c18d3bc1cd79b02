"""K-fold validation over recordings (``data.folds`` / ``data.fold``)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from grip_lightning.data.contract import load_split
from grip_lightning.data.datamodule import ScenesDataModule
from grip_lightning.data.folds import assign_folds, fold_mask


def test_assign_folds_balances_windows_and_keeps_recordings_whole() -> None:
    sources = ["a"] * 10 + ["b"] * 7 + ["c"] * 5 + ["d"] * 4 + ["e"] * 2
    of = assign_folds(sources, 2)
    assert set(of) == set("abcde")
    load = Counter()
    for s in sources:
        load[of[s]] += 1
    assert sorted(load.values()) == [14, 14]  # greedy by size: a+d / b+c+e
    assert of == assign_folds(list(reversed(sources)), 2)  # depends on the set, not order
    three = assign_folds(sources, 3)
    assert set(three.values()) == {0, 1, 2}


def test_fold_masks_partition_the_scenes() -> None:
    sources = [f"r{i % 7}" for i in range(50)]
    masks = np.stack([fold_mask(sources, 4, f) for f in range(4)])
    assert (masks.sum(axis=0) == 1).all()  # every scene in exactly one fold
    for m in masks:  # a recording is never on both sides
        inside = {s for s, k in zip(sources, m, strict=True) if k}
        assert not inside & {s for s, k in zip(sources, m, strict=True) if not k}


@pytest.mark.parametrize("folds, fold, match", [(1, 0, ">= 2"), (3, 3, "0..2"), (9, 0, "only")])
def test_fold_errors(folds: int, fold: int, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        fold_mask([f"r{i}" for i in range(5)], folds, fold)


def test_select_scenes_keeps_whole_scenes(synthetic_scenes: Path) -> None:
    a = load_split(synthetic_scenes, "train")
    keep = np.arange(a.num_scenes) % 3 == 0
    b = a.select_scenes(keep)
    assert b.num_scenes == keep.sum()
    assert list(b.scene_id) == list(a.scene_id[keep])
    assert b.source == [s for s, k in zip(a.source, keep, strict=True) if k]
    for j, i in enumerate(np.nonzero(keep)[0]):
        np.testing.assert_array_equal(b.pos[b.offsets[j]:b.offsets[j + 1]],
                                      a.pos[a.offsets[i]:a.offsets[i + 1]])
        np.testing.assert_array_equal(b.heading[b.offsets[j]:b.offsets[j + 1]],
                                      a.heading[a.offsets[i]:a.offsets[i + 1]])
    with pytest.raises(ValueError, match="shape"):
        a.select_scenes(keep[:-1])


def test_datamodule_folds_pool_train_and_val_and_leave_test(synthetic_scenes: Path) -> None:
    plain = ScenesDataModule(str(synthetic_scenes))
    pool = Counter(plain.arrays("train").source) + Counter(plain.arrays("val").source)
    test = plain.arrays("test")
    seen_val: Counter[str] = Counter()
    for f in range(2):
        dm = ScenesDataModule(str(synthetic_scenes), folds=2, fold=f)
        tr, va = Counter(dm.arrays("train").source), Counter(dm.arrays("val").source)
        assert not set(tr) & set(va)  # whole recordings
        assert tr + va == pool  # the pool, every window once
        assert dm.arrays("test").source == test.source  # test untouched
        np.testing.assert_array_equal(dm.arrays("test").pos, test.pos)
        seen_val += va
    assert seen_val == pool  # each window validates in exactly one fold
    assert set(ScenesDataModule(str(synthetic_scenes), folds=2, fold=0).arrays("val").source) \
        != set(plain.arrays("val").source)


@pytest.mark.parametrize("kwargs, match", [
    ({"folds": 1}, "folds >= 2"), ({"folds": 3, "fold": 3}, "fold in"),
    ({"fold": 1}, "needs folds"),
    ({"folds": 2, "train_split": "train+val"}, "share"),
    ({"folds": 6}, "only 5 recordings"),
    ({"folds": 2, "test_split": "val"}, "stay out"),
])
def test_datamodule_fold_settings_are_checked(synthetic_scenes: Path, kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        ScenesDataModule(str(synthetic_scenes), **kwargs)


def test_too_many_folds_is_one_error_line_of_grip_fit(
        tmp_path: Path, synthetic_scenes: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import yaml
    from conftest import grip_in_process, tiny_fit_config

    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(tiny_fit_config(synthetic_scenes, tmp_path / "runs")))
    rc, out, err = grip_in_process(["fit", "--config", path, "--data.folds", "9"], capsys)
    assert rc == 2 and err.strip().splitlines()[-1].startswith("grip: error: folds 9: ")
    assert "Traceback" not in err and not (tmp_path / "runs" / "tiny" / "checkpoints").exists()


def test_mirror_on_lane_data_is_refused_at_start_up(tmp_path: Path, make_synthetic_scenes
                                                   ) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    folder = make_synthetic_scenes(tmp_path)
    train = folder / "train.parquet"
    table = pq.read_table(train)
    steps = len(table.column("valid")[0])
    lane = pa.array([[1] * steps] * table.num_rows, pa.list_(pa.int8(), steps))
    pq.write_table(table.append_column("lane", lane), train)
    with pytest.raises(ValueError, match="lane labels"):
        ScenesDataModule(str(folder), mirror_p=0.5)
    ScenesDataModule(str(folder))  # without the mirror: fine
