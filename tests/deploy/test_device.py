"""``--device``: where a trained model runs outside Lightning (predict, evaluate, plot, bench).

This machine has no GPU, so what is tested is the choice of device, the refusals, and that
a predictor off the CPU sends each batch to its device and brings the forecast back; the
forward on a real GPU is checked on a GPU machine (docs/performance.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import grip_in_process
from test_bad_inputs import save_ckpt
from torch import nn

from grip_lightning.data.contract import load_split
from grip_lightning.deploy.ensemble import ensemble
from grip_lightning.deploy.errors import ModelError
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.models import GripPP
from grip_lightning.models.fast.lean import LeanGripPP
from grip_lightning.util.device import DeviceError, resolve_device

NO_CUDA = not torch.cuda.is_available()


def _fake_cuda(monkeypatch: pytest.MonkeyPatch, count: int) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)


def test_auto_is_the_gpu_when_torch_sees_one(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device(None) == torch.device("cpu")
    _fake_cuda(monkeypatch, 2)
    assert resolve_device("auto") == torch.device("cuda")
    assert resolve_device(" CUDA:1 ") == torch.device("cuda:1")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(DeviceError, match=r"there are 2 CUDA device\(s\), numbered 0..1"):
        resolve_device("cuda:2")


@pytest.mark.parametrize("spec", ["gpu", "cuda:x", "cuda:", "cuda:01", "cuda:-1", "cpu:0",
                                  "cpu:", "mps", ""])
def test_spellings_that_name_no_device_are_refused(spec: str) -> None:
    with pytest.raises(DeviceError, match="expected auto, cpu, cuda or cuda:N"):
        resolve_device(spec)


def test_cuda_without_a_gpu_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(DeviceError, match=r"sees no CUDA GPU .*use --device cpu"):
        resolve_device("cuda")


class _Recorder(nn.Module):
    """Records the device of the inputs it is given; answers float64 zeros in host memory
    (``meta`` tensors hold no data to copy back, so the way back is tested by the dtype:
    the forecast must come back float32 whatever the net answers)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[torch.device] = []

    def forward(self, hist_pos, hist_valid, adjacency, agent_mask):  # noqa: ANN001, ANN201
        self.seen += [t.device for t in (hist_pos, hist_valid, adjacency, agent_mask)]
        b, n = hist_pos.shape[:2]
        return torch.zeros(b, n, 6, 2, dtype=torch.float64)


def test_off_the_cpu_each_batch_goes_to_the_device_and_the_forecast_comes_back(
        synthetic_scenes: Path) -> None:
    arrays = load_split(synthetic_scenes, "test")
    net = _Recorder()
    p = Predictor(net, device="meta")  # a device without memory: no GPU needed to see moves
    assert p.device == torch.device("meta")
    split = next(p.iter_split(arrays, batch_size=4))
    assert set(net.seen) == {torch.device("meta")}
    assert split.pred.device.type == "cpu" and split.batch.pos.device.type == "cpu"
    assert split.pred.dtype == torch.float32


def test_the_device_defaults_to_where_the_weights_are() -> None:
    net = GripPP(hidden_channels=8, r=2).to("meta")
    assert Predictor(net).device == torch.device("meta")
    assert Predictor(_Recorder()).device == torch.device("cpu")  # no weights: the CPU


def test_on_the_cpu_the_forecast_is_unchanged(synthetic_scenes: Path) -> None:
    arrays = load_split(synthetic_scenes, "test")
    torch.manual_seed(0)
    net = GripPP(hidden_channels=8, r=2, num_seq2seq=1, num_blocks=1).eval()
    a = Predictor(net)
    b = Predictor(net, device="cpu")
    batch = a.collator(arrays)(np.arange(min(6, arrays.num_scenes)))
    assert torch.equal(a.predict_batch(batch), b.predict_batch(batch))
    assert a.to("cpu") is a and a.device == torch.device("cpu")


def test_an_exported_file_stays_on_the_cpu(tmp_path: Path) -> None:
    class Exported(nn.Module):
        cpu_only = True

        def forward(self, *args):  # noqa: ANN002, ANN201
            raise AssertionError("not run")

    p = Predictor(Exported(), source="m.onnx")
    with pytest.raises(ModelError, match=r"m.onnx: an exported file runs on the CPU here"):
        p.to("cuda")
    assert p.device == torch.device("cpu")
    torch.manual_seed(0)
    both = ensemble([Predictor(GripPP(hidden_channels=8, r=2), source="a.ckpt"), p])
    with pytest.raises(ModelError, match="runs on the CPU here"):
        both.to("cuda")  # one member exported: the ensemble cannot move


@pytest.mark.skipif(not NO_CUDA, reason="this machine has a GPU")
@pytest.mark.parametrize("verb", [["evaluate"], ["predict", "--out", "OUT"],
                                  ["plot", "scenes", "--out", "OUT"],
                                  ["plot", "errors", "--out", "OUT"]])
def test_cli_device_cuda_without_a_gpu_is_one_line(verb: list[str], synthetic_scenes: Path,
                                                   tmp_path: Path, capsys) -> None:
    torch.manual_seed(0)
    ckpt = save_ckpt(tmp_path / "m.ckpt", GripPP(hidden_channels=8, r=2).eval())
    out = tmp_path / ("out.png" if verb[0] == "plot" and verb[1] == "errors" else "out")
    args = [a if a != "OUT" else out for a in verb]
    rc, _, err = grip_in_process([*args, "--ckpt", ckpt, "--data", synthetic_scenes,
                                  "--device", "cuda"], capsys)
    assert rc == 2, err
    assert err.strip().splitlines() == [
        f"grip: error: --device cuda: this torch sees no CUDA GPU (torch {torch.__version__}, "
        "torch.cuda.is_available() is False); use --device cpu, or install a CUDA build of "
        "torch"]
    assert not out.exists()


def test_cli_device_cpu_scores_as_the_default(synthetic_scenes: Path, capsys) -> None:
    base = ["evaluate", "--model", "constant_velocity", "--data", synthetic_scenes]
    rc_a, out_a, _ = grip_in_process(base, capsys)
    rc_b, out_b, _ = grip_in_process([*base, "--device", "cpu"], capsys)
    assert rc_a == rc_b == 0 and out_a == out_b and "WSADE" in out_a


def _small_net() -> GripPP:
    torch.manual_seed(0)
    return GripPP(hidden_channels=8, r=2, num_seq2seq=1, num_blocks=1).eval()


def test_precision_bf16_runs_under_autocast_and_answers_float32(synthetic_scenes: Path) -> None:
    arrays = load_split(synthetic_scenes, "test")
    net = _small_net()
    full, mixed = Predictor(net), Predictor(net, precision="bf16")
    batch = full.collator(arrays)(np.arange(min(8, arrays.num_scenes)))
    a, b = full.predict_batch(batch), mixed.predict_batch(batch)
    assert b.dtype == torch.float32 and not b.is_inference()
    scored = batch.scored
    gap = (a - b)[scored].abs().max()
    assert 0 < gap < 0.5  # bfloat16's 8-bit mantissa: a change, not another forecast


def test_precision_is_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"precision 'fp8': expected one of 32, bf16, 16"):
        Predictor(_small_net(), precision="fp8")

    class Exported(nn.Module):
        cpu_only = True

    with pytest.raises(ModelError, match="an exported file runs in its own precision"):
        Predictor(Exported(), source="m.onnx").precision = "bf16"


def test_online_predict_in_bf16_takes_the_batch_path(synthetic_scenes: Path) -> None:
    """The one-scene path is float32 only: a mixed precision must not be ignored there."""
    from grip_lightning.experiments.bench import _scene_of

    arrays = load_split(synthetic_scenes, "test")
    scene = _scene_of(arrays, 5)
    p = Predictor(_small_net(), precision="bf16")
    out = p.predict(scene)
    assert p._lean is None and out.height == 6 * out["agent_id"].n_unique()
    p.precision = "32"
    p.predict(scene)
    assert (p._lean is not None) == LeanGripPP.covers(p.net)  # float32: the lean path again


def test_bench_checks_a_mixed_precision_against_float32(synthetic_scenes: Path) -> None:
    from grip_lightning.experiments.bench import _against_float32

    arrays = load_split(synthetic_scenes, "test")
    net = _small_net()
    rows = {r["metric"]: r["ours"] for r in
            _against_float32(Predictor(net, precision="bf16"), Predictor(net), arrays, "bf16")}
    assert set(rows) == {"infer bf16: max |forecast - float32's| m",
                         "infer bf16: test WSADE - float32's"}
    assert 0 < rows["infer bf16: max |forecast - float32's| m"] < 0.5
    assert abs(rows["infer bf16: test WSADE - float32's"]) < 0.05


def test_cli_precision_bf16_scores_close_to_float32(synthetic_scenes: Path, tmp_path: Path,
                                                    capsys) -> None:
    ckpt = save_ckpt(tmp_path / "m.ckpt", _small_net())
    base = ["evaluate", "--ckpt", ckpt, "--data", synthetic_scenes, "--json"]
    figures = []
    for precision in ("32-true", "bf16-mixed"):
        out = tmp_path / f"{precision}.json"
        rc, _, err = grip_in_process([*base, out, "--precision", precision], capsys)
        assert rc == 0, err
        figures.append(json.loads(out.read_text()))
    wsade = [f["metrics"]["wsade"] for f in figures]
    assert wsade[0] != wsade[1] and abs(wsade[0] - wsade[1]) < 0.05


def test_auto_leaves_an_exported_file_on_the_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    """On a GPU machine ``--device auto`` (the default) must not refuse an exported file:
    it runs where its runtime does; only an explicit ``--device cuda`` is refused."""
    import argparse

    from grip_lightning.cli.commands import _on_device

    class Exported(nn.Module):
        cpu_only = True

    _fake_cuda(monkeypatch, 1)
    p = _on_device(Predictor(Exported(), source="m.onnx"), argparse.Namespace(device="auto"))
    assert p.device == torch.device("cpu") and p.precision == "32"
    with pytest.raises(ModelError, match="runs on the CPU here"):
        _on_device(Predictor(Exported(), source="m.onnx"), argparse.Namespace(device="cuda"))
