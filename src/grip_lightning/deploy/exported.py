"""Loading what ``grip export`` wrote: the network behind the shared forward signature,
and its metadata (graph settings, horizons, name). Reading only: ``deploy.export`` writes
these files and checks them through ``Predictor.from_exported``, which reads them here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from grip_lightning.data.graph import GraphConfig

META_KEY = "grip_lightning"


class OnnxNet(nn.Module):
    """An ONNX Runtime session behind the shared forward signature."""

    def __init__(self, path: str | Path, history: int | None, future: int | None) -> None:
        super().__init__()
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.names = [i.name for i in self.session.get_inputs()]
        self.history, self.future = history, future

    def forward(self, *args: Tensor) -> Tensor:
        feeds = {n: a.detach().cpu().numpy() for n, a in zip(self.names, args, strict=True)}
        return torch.from_numpy(self.session.run(None, feeds)[0])


def load_exported(path: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """(network, metadata) of an exported file (.onnx, else TorchScript)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: exported model not found")
    if path.suffix == ".onnx":
        import onnx

        model = onnx.load(str(path), load_external_data=False)
        props = {p.key: p.value for p in model.metadata_props}
        meta = json.loads(props.get(META_KEY, "{}"))
        return OnnxNet(path, meta.get("history"), meta.get("future")), meta
    files = {f"{META_KEY}.json": ""}
    module = torch.jit.load(str(path), map_location="cpu", _extra_files=files)
    meta = json.loads(files[f"{META_KEY}.json"] or "{}")

    class Scripted(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.module = module
            self.history, self.future = meta.get("history"), meta.get("future")

        def forward(self, *args: Tensor) -> Tensor:
            with torch.no_grad():
                return self.module(*args)

    return Scripted(), meta


def graph_from_meta(meta: dict[str, Any]) -> GraphConfig:
    """The graph settings an exported file was trained with."""
    return GraphConfig.from_hparams(meta.get("graph"))
