"""Agent sizes (ApolloScape's object_length / object_width): the contract reads the optional
length and width columns, splits and folds carry them, the collator puts them in slots (0 in
padding), and the on-line history takes each agent's latest row."""

from __future__ import annotations

import shutil

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
import torch
from conftest import SYNTH_SIZE

from grip_lightning.data import SceneCollator
from grip_lightning.data.contract import ContractError, concat_arrays, load_split
from grip_lightning.data.errors import HistoryError
from grip_lightning.data.online import scene_arrays


def test_sizes_load_and_ride_along_selection_stacking_and_slots(synthetic_scenes) -> None:
    arrays = load_split(synthetic_scenes, "train")
    size = arrays.agent_size
    assert size is not None and size.shape == (len(arrays.agent_id), 2)
    assert size.dtype == np.float32
    # the synthetic sizes: each type's, a few per cent apart by id
    base = np.array([SYNTH_SIZE[int(t)] for t in arrays.agent_type], dtype=np.float32)
    ratio = size / base
    assert np.allclose(ratio[:, 0], ratio[:, 1]) and ((ratio > 0.84) & (ratio < 1.16)).all()
    keep = np.arange(arrays.num_scenes) % 3 == 0
    part = arrays.select_scenes(keep)
    np.testing.assert_array_equal(part.agent_size, size[np.repeat(keep, arrays.sizes)])
    both = concat_arrays([arrays, load_split(synthetic_scenes, "val")])
    assert both.agent_size.shape[0] == len(both.agent_id)
    batch = SceneCollator(arrays)(list(range(5)))
    assert batch.agent_size.shape == (*batch.agent_mask.shape, 2)
    assert not batch.agent_size[~batch.agent_mask].any()
    for b in range(5):  # slot k of scene b is the scene's k-th agent on disk
        lo, hi = arrays.offsets[b], arrays.offsets[b + 1]
        torch.testing.assert_close(batch.agent_size[b, : hi - lo], torch.from_numpy(size[lo:hi]))
    assert batch.net_inputs(("agent_size",))["agent_size"] is batch.agent_size


def _rewrite(folder, split: str, edit) -> None:
    path = folder / f"{split}.parquet"
    pq.write_table(edit(pq.read_table(path)), path)


@pytest.mark.parametrize(("edit", "pattern"), [
    (lambda t: t.drop_columns(["width"]), "has length but not width"),
    (lambda t: t.set_column(t.schema.get_field_index("length"), "length",
                            pl.from_arrow(t).select(pl.col("length") * -1).to_arrow()["length"]),
     "negative or infinite sizes"),
    (lambda t: t.set_column(t.schema.get_field_index("width"), "width",
                            pl.from_arrow(t).select(pl.col("width").cast(pl.Utf8))
                            .to_arrow()["width"]), "column width has type"),
])
def test_bad_size_columns_are_contract_errors(synthetic_scenes, tmp_path, edit, pattern) -> None:
    folder = tmp_path / "d"
    shutil.copytree(synthetic_scenes, folder)
    _rewrite(folder, "train", edit)
    with pytest.raises(ContractError, match=pattern):
        load_split(folder, "train")


def test_no_size_columns_no_sizes_and_a_size_net_says_what_is_missing(synthetic_scenes,
                                                                      tmp_path) -> None:
    folder = tmp_path / "d"
    shutil.copytree(synthetic_scenes, folder)
    _rewrite(folder, "train", lambda t: t.drop_columns(["length", "width"]))
    arrays = load_split(folder, "train")
    assert arrays.agent_size is None
    batch = SceneCollator(arrays)([0, 1])
    assert batch.agent_size is None
    with pytest.raises(ValueError, match="a size input the `length` and `width` columns"):
        batch.net_inputs(("agent_size",))


@pytest.mark.parametrize("null_frame", [False, True])  # the numpy reader, the Polars one
def test_online_history_takes_each_agents_latest_size(null_frame) -> None:
    rows = {"agent_id": [7, 7, 7, 3, 3], "frame": [10, 11, 12, 11, 12],
            "x": [0.0, 1.0, 2.0, 5.0, 5.5], "y": [0.0] * 5,
            "length": [4.0, 4.2, 4.4, 0.5, 0.6], "width": [1.8, 1.8, 1.9, 0.5, 0.4]}
    if null_frame:  # a row without a frame is dropped, by the Polars reader
        rows = {**rows, "frame": [10, 11, 12, None, 12], "length": [4.0, 4.2, 4.4, 9.0, 0.6]}
    a = scene_arrays(pl.DataFrame(rows), 12, 6)
    got = dict(zip(a.agent_id.tolist(), a.agent_size.tolist(), strict=True))
    assert got[7] == pytest.approx([4.4, 1.9]) and got[3] == pytest.approx([0.6, 0.4])


def test_online_history_sizes_checked() -> None:
    rows = {"agent_id": [1, 1], "frame": [1, 2], "x": [0.0, 1.0], "y": [0.0, 0.0]}
    with pytest.raises(HistoryError, match="has length but not width"):
        scene_arrays({**rows, "length": [4.0, 4.0]}, 12, 6)
    with pytest.raises(HistoryError, match="negative sizes"):
        scene_arrays({**rows, "length": [4.0, -1.0], "width": [1.0, 1.0]}, 12, 6)
    with pytest.raises(HistoryError, match="column width has type"):
        scene_arrays({**rows, "length": [4.0, 4.0], "width": ["a", "b"]}, 12, 6)
    assert scene_arrays(rows, 12, 6).agent_size is None


def test_a_size_input_net_trains_evaluates_and_predicts_online(synthetic_scenes, tmp_path,
                                                               capsys) -> None:
    import yaml
    from conftest import grip_in_process, tiny_fit_config

    from grip_lightning.deploy.predictor import Predictor

    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", limit_train_batches=2)
    cfg["model"]["net"]["init_args"]["size_input"] = True
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rc, out, err = grip_in_process(["fit", "--config", path], capsys)
    assert rc == 0, out + err
    run = tmp_path / "runs" / "tiny"
    rc, out, err = grip_in_process(["evaluate", "--ckpt", run, "--data", synthetic_scenes,
                                    "--split", "val"], capsys)
    assert rc == 0 and "WSADE=" in out, out + err
    p = Predictor.from_checkpoint(next((run / "checkpoints").glob("best-*.ckpt")))
    rows = {"agent_id": [1] * 6 + [2] * 6, "frame": list(range(6)) * 2,
            "x": [float(t) for t in range(6)] + [3.0] * 6, "y": [0.0] * 6 + [4.0] * 6,
            "length": [4.0] * 6 + [0.5] * 6, "width": [1.8] * 6 + [0.5] * 6}
    a = p.predict(rows)
    b = p.predict({**rows, "length": [9.0] * 6 + [0.5] * 6})
    assert a.height == b.height == 2 * 6
    assert not np.allclose(a["x"].to_numpy(), b["x"].to_numpy())
    with pytest.raises(ValueError, match="agent_size"):
        p.predict({k: v for k, v in rows.items() if k not in ("length", "width")})
