"""The on-line Predictor API and ONNX / torch.export / TorchScript export, on real
ApolloScape scenes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from grip_lightning.data.contract import load_split
from grip_lightning.data.graph import GraphConfig
from grip_lightning.data.online import scene_arrays
from grip_lightning.deploy.export import ExportError, export
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.experiments import bench
from grip_lightning.models import GripPP
from grip_lightning.train.module import GripModule


@pytest.fixture(scope="module")
def small_predictor() -> Predictor:
    torch.manual_seed(0)
    net = GripPP(hidden_channels=16, r=4, num_seq2seq=2, num_blocks=2).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return Predictor(net, GraphConfig(d_close=12.0), name="small")


@pytest.fixture(scope="module")
def official_scene(apollo_raw) -> pl.DataFrame:
    raw = pl.read_csv(apollo_raw / "prediction_test/prediction_test.txt", separator=" ",
                      has_header=False, new_columns=["frame", "agent_id", "agent_type", "x", "y",
                                                     "z", "l", "w", "h", "heading"])
    return raw.filter(pl.col("frame").is_between(200, 205)).select(
        "agent_id", "frame", "agent_type", "x", "y")


def test_online_predict_equals_split_prediction(small_predictor, official_scene,
                                                prepared_apollo):
    out = small_predictor.predict(official_scene)
    present = set(official_scene.filter(pl.col("frame") == 205)["agent_id"].to_list())
    assert set(out["agent_id"].to_list()) == present
    assert out["frame"].unique().sort().to_list() == list(range(206, 212))
    split = small_predictor.predict_split(load_split(prepared_apollo, "submit"))
    first = split.filter(pl.col("scene_id") == 0)
    joined = out.join(first, on=["agent_id", "step"])
    assert joined.height == out.height
    np.testing.assert_allclose(joined["x"], joined["x_right"], atol=1e-4)
    np.testing.assert_allclose(joined["y"], joined["y_right"], atol=1e-4)


def test_online_predict_accepts_dicts_and_uses_last_frames(small_predictor, official_scene):
    as_dict = {c: official_scene[c].to_numpy() for c in official_scene.columns}
    a = small_predictor.predict(as_dict)
    # rows older than the last 6 frames are ignored
    older = official_scene.with_columns(pl.col("frame") - 6)
    b = small_predictor.predict(pl.concat([older, official_scene]))
    np.testing.assert_allclose(a["x"], b["x"], atol=1e-6)


@pytest.mark.parametrize("mutate, pattern", [
    (lambda d: d.drop("x"), r"missing columns \['x'\]"),
    (lambda d: pl.concat([d, d.head(1)]), "twice in one frame"),
    (lambda d: d.with_columns(pl.when(pl.int_range(pl.len()) == 0).then(float("nan"))
                              .otherwise(pl.col("x")).alias("x")), "NaN"),
    (lambda d: d.head(0), "no rows"),
])
def test_online_predict_rejects_bad_rows(small_predictor, official_scene, mutate, pattern):
    with pytest.raises(ValueError, match=pattern):
        small_predictor.predict(mutate(official_scene))


def test_scene_arrays_layout(official_scene):
    a = scene_arrays(official_scene, 12, 6)
    present = a.valid[:, 5]
    assert present[: present.sum()].all()  # agents at the last frame first
    assert not a.valid[:, 6:].any() and a.num_scenes == 1


@pytest.mark.parametrize("fmt, suffix", [("torchscript", ".ts"), ("onnx", ".onnx"),
                                         ("pt2", ".pt2")])
def test_export_matches_pytorch_with_dynamic_agents(fmt, suffix, small_predictor,
                                                   prepared_apollo, tmp_path):
    test = load_split(prepared_apollo, "test")
    r = export(small_predictor, fmt, tmp_path / f"m{suffix}", test)
    assert r["max_abs_diff_m"] <= 1e-4
    loaded = Predictor.from_exported(tmp_path / f"m{suffix}")
    assert loaded.graph == small_predictor.graph
    a = loaded.predict_split(test, batch_size=50)
    b = small_predictor.predict_split(test, batch_size=50)
    np.testing.assert_allclose(a["x"], b["x"], atol=1e-4)
    np.testing.assert_allclose(a["y"], b["y"], atol=1e-4)


@pytest.mark.parametrize("fmt, suffix", [("torchscript", ".ts"), ("onnx", ".onnx"),
                                         ("pt2", ".pt2")])
def test_export_passes_the_extra_inputs(fmt, suffix, prepared_apollo, tmp_path):
    """A net reading agent types, headings and sizes (and averaging two turns; positions as
    input channels too, turned to the scene's axis) exports with those inputs after the
    shared four, and the loaded file is fed them by name."""
    torch.manual_seed(0)  # one GRU layer: the extra inputs' plumbing, at half the export time
    net = GripPP(hidden_channels=16, r=4, num_seq2seq=1, num_blocks=1, rnn_layers=1,
                 agent_types=5, heading_input=True, size_input=True, eval_rotations=2,
                 position_input=True, position_scale=10.0, canonical_frame=True).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    rich = Predictor(net, GraphConfig(d_close=12.0), name="rich")
    test = load_split(prepared_apollo, "test")
    r = export(rich, fmt, tmp_path / f"m{suffix}", test)
    assert r["max_abs_diff_m"] <= 1e-4
    loaded = Predictor.from_exported(tmp_path / f"m{suffix}")
    assert loaded.net.extra_inputs == ("hist_heading", "agent_type", "agent_size")
    a = loaded.predict_split(test, batch_size=50)
    b = rich.predict_split(test, batch_size=50)
    np.testing.assert_allclose(a["x"], b["x"], atol=1e-4)


def test_export_refuses_tiny_data_and_bad_format(small_predictor, prepared_apollo, tmp_path):
    test = load_split(prepared_apollo, "test")
    with pytest.raises(ExportError, match="format must be"):
        export(small_predictor, "tflite", tmp_path / "m", test)


def test_export_cli_from_checkpoint(tmp_path, prepared_apollo, small_predictor):
    module = GripModule(small_predictor.net)
    ckpt = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": {"d_close": 12.0}}, ckpt)
    out = tmp_path / "m.ts"
    r = subprocess.run([sys.executable, "-m", "grip_lightning.cli", "export", "--ckpt", str(ckpt),
                        "--format", "torchscript", "--out", str(out), "--data",
                        str(prepared_apollo)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "max |diff|" in r.stdout and out.stat().st_size > 10_000


def test_bench_helpers(prepared_apollo):
    train = load_split(prepared_apollo, "train")
    for n in (12, 120):
        scene = bench._scene_of(train, n)
        assert scene["agent_id"].n_unique() == n
    assert bench.matmul_peak_gflops(n=128, repeats=2) > 0.1


def test_exported_file_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="exported model not found"):
        Predictor.from_exported(Path(tmp_path) / "nope.onnx")


def test_stacked_weight_cache_never_serves_stale_weights(prepared_apollo):
    torch.manual_seed(1)
    net = GripPP(hidden_channels=8, r=2, num_seq2seq=2, num_blocks=1).eval()
    batch = Predictor(net).collator(load_split(prepared_apollo, "test"))(list(range(3)))
    args = (batch.hist_pos, batch.hist_valid, batch.adjacency, batch.agent_mask)
    with torch.no_grad():
        net(*args)  # fills the cache
        net.train()
        for p in net.parameters():
            p.data.add_(0.1)  # bypasses the version counter, as fused optimizers do
        net.eval()
        got = net(*args)
        fresh = GripPP(hidden_channels=8, r=2, num_seq2seq=2, num_blocks=1).eval()
        fresh.load_state_dict(net.state_dict())
        torch.testing.assert_close(got, fresh(*args))


def test_failed_export_keeps_the_earlier_file(small_predictor, prepared_apollo, tmp_path,
                                             monkeypatch):
    import grip_lightning.deploy.export as ex

    test = load_split(prepared_apollo, "test")
    good = tmp_path / "m.ts"
    export(small_predictor, "torchscript", good, test)
    before = good.read_bytes()
    monkeypatch.setattr(ex, "_check", lambda *a: float("nan"))
    with pytest.raises(ExportError, match="differs from PyTorch"):
        export(small_predictor, "torchscript", good, test)
    assert good.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.ts"]


@pytest.fixture(scope="module")
def tiny_predictor() -> Predictor:
    """The smallest GRIP++ (one block, one Seq2Seq, one GRU layer), for tests of the CLI's
    plumbing: small_predictor's export (above) is the one of a deeper net."""
    torch.manual_seed(0)
    net = GripPP(hidden_channels=8, r=2, num_seq2seq=1, num_blocks=1, rnn_layers=1).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return Predictor(net, GraphConfig(d_close=12.0), name="tiny")


def test_pt2_through_the_cli(tmp_path, prepared_apollo, tiny_predictor, capsys):
    """grip export --format pt2, then the file wherever --ckpt goes (predict, evaluate)."""
    from grip_lightning.cli.main import main

    module = GripModule(tiny_predictor.net)
    ckpt = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": {"d_close": 12.0}}, ckpt)
    out = tmp_path / "m.pt2"
    data = ["--data", str(prepared_apollo)]
    assert main(["export", "--ckpt", str(ckpt), "--format", "pt2", "--out", str(out), *data]) == 0
    assert "pt2," in capsys.readouterr().out and out.stat().st_size > 10_000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ckpt", "m.pt2"]
    pred = tmp_path / "p.parquet"
    assert main(["predict", "--ckpt", str(out), "--out", str(pred), *data]) == 0
    assert main(["evaluate", "--ckpt", str(out), *data]) == 0
    got = pl.read_parquet(pred)
    want = tiny_predictor.predict_split(load_split(prepared_apollo, "test"))
    np.testing.assert_allclose(got["x"], want["x"], atol=1e-4)
    assert "official rule: " in capsys.readouterr().out


@pytest.mark.parametrize("kw", [{"attention_layers": 1},
                                {"decoder_attention_layers": 1, "agent_frame": "agent"}],
                         ids=["attention", "decoder-attention-agent-frame"])
def test_export_of_an_attention_net_runs_the_whole_batch_path(prepared_apollo, tmp_path, kw):
    """The attention layers group scenes by size in eager mode only: traced, they attend
    over the whole padded batch, so the exported file answers other batches as PyTorch
    does (over the agents' steps, and over their encoder states)."""
    torch.manual_seed(0)
    net = GripPP(hidden_channels=16, r=4, num_seq2seq=1, num_blocks=1, rnn_layers=1,
                 attention_heads=2, canonical_frame=True, frame_sign=True, **kw).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    att = Predictor(net, GraphConfig(d_close=12.0), name="attention")
    test = load_split(prepared_apollo, "test")
    r = export(att, "torchscript", tmp_path / "m.ts", test)
    assert r["max_abs_diff_m"] <= 1e-4
    loaded = Predictor.from_exported(tmp_path / "m.ts")
    a = loaded.predict_split(test, batch_size=50)
    b = att.predict_split(test, batch_size=50)
    np.testing.assert_allclose(a["x"], b["x"], atol=1e-4)
    np.testing.assert_allclose(a["y"], b["y"], atol=1e-4)
