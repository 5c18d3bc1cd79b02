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
    """An ONNX Runtime session behind the shared forward signature (extra inputs by name,
    fed in the order of ``extra_inputs``)."""

    def __init__(self, path: str | Path, history: int | None, future: int | None,
                 extra_inputs: tuple[str, ...] = ()) -> None:
        super().__init__()
        self.extra_inputs = extra_inputs
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.names = [i.name for i in self.session.get_inputs()]
        self.history, self.future = history, future

    def forward(self, *args: Tensor, **extra: Tensor) -> Tensor:
        args = (*args, *(extra[n] for n in self.extra_inputs))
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
        return OnnxNet(path, meta.get("history"), meta.get("future"),
                       tuple(meta.get("extra_inputs", ()))), meta
    files = {f"{META_KEY}.json": ""}
    module = torch.jit.load(str(path), map_location="cpu", _extra_files=files)
    meta = json.loads(files[f"{META_KEY}.json"] or "{}")

    class Scripted(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.module = module
            self.history, self.future = meta.get("history"), meta.get("future")
            # passed after the four shared inputs, in this order (the Predictor names them)
            self.extra_inputs = tuple(meta.get("extra_inputs", ()))

        def forward(self, *args: Tensor, **extra: Tensor) -> Tensor:
            with torch.no_grad():
                return self.module(*args, *(extra[n] for n in self.extra_inputs))

    return Scripted(), meta


def graph_from_meta(meta: dict[str, Any]) -> GraphConfig:
    """The graph settings an exported file was trained with."""
    return GraphConfig.from_hparams(meta.get("graph"))
