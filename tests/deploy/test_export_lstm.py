"""``grip export`` of the LSTM baselines (V-LSTM, CS-LSTM): TorchScript works and matches
the eager net; onnx and pt2 (both ``torch.export``) cannot trace their data-dependent early
return and are refused with one line naming why and where, leaving no file behind."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from grip_lightning.cli.main import main
from grip_lightning.data.contract import SceneArrays, load_split
from grip_lightning.data.graph import GraphConfig
from grip_lightning.deploy.export import ExportError, export
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.models import CSLSTM, VLSTM
from grip_lightning.train.module import GripModule


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _net(kind: str) -> nn.Module:
    torch.manual_seed(0)
    cls = {"vlstm": VLSTM, "cslstm": CSLSTM}[kind]
    # small sizes: the export path is what is tested, not the paper's widths
    net = cls(history=6, future=6, embedding=8, encoder_hidden=8, dyn_embedding=8,
              decoder_hidden=16)
    with torch.no_grad():  # non-trivial outputs: an untrained head sits near zero
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    return net.eval()


@pytest.fixture(scope="module")
def test_split(synthetic_scenes: Path) -> SceneArrays:
    return load_split(synthetic_scenes, "test")


@pytest.mark.parametrize("kind", ["vlstm", "cslstm"])
def test_torchscript_export_matches_eager(kind, test_split, tmp_path):
    predictor = Predictor(_net(kind), GraphConfig(d_close=12.0), name=kind)
    r = export(predictor, "torchscript", tmp_path / "m.ts", test_split)
    assert r["max_abs_diff_m"] <= 1e-4
    loaded = Predictor.from_exported(tmp_path / "m.ts")
    got = loaded.predict_split(test_split, batch_size=4)
    want = predictor.predict_split(test_split, batch_size=4)
    assert got.height == want.height > 0
    assert float(np.abs(want["x"].to_numpy()).max()) > 0.1  # a forecast, not all zeros
    np.testing.assert_allclose(got["x"], want["x"], atol=1e-4)
    np.testing.assert_allclose(got["y"], want["y"], atol=1e-4)


@pytest.mark.parametrize("kind, source", [("vlstm", "vlstm.py"), ("cslstm", "cslstm.py")])
@pytest.mark.parametrize("fmt", ["onnx", "pt2"])
def test_torch_export_formats_are_refused_in_one_line(kind, source, fmt, test_split, tmp_path):
    predictor = Predictor(_net(kind), GraphConfig(d_close=12.0), name=kind)
    with pytest.raises(ExportError) as info:
        export(predictor, fmt, tmp_path / f"m.{fmt}", test_split)
    msg = str(info.value)
    assert "\n" not in msg
    assert f"does not export as {fmt}: torch.export cannot trace it" in msg
    assert "data-dependent value" in msg and source in msg  # why, and where in the net
    assert "--format torchscript" in msg
    assert list(tmp_path.iterdir()) == []  # nothing written, no temp file left


def test_cli_refusal_is_one_grip_error_line(synthetic_scenes, tmp_path, capsys):
    net = _net("vlstm")
    ckpt = tmp_path / "v.ckpt"
    module = GripModule(net)
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": {"d_close": 12.0}}, ckpt)
    out = tmp_path / "v.onnx"
    rc = main(["export", "--ckpt", str(ckpt), "--format", "onnx", "--out", str(out),
               "--data", str(synthetic_scenes)])
    captured = capsys.readouterr()
    assert rc == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"grip: error: {out}: VLSTM does not export")
    assert not out.exists()
