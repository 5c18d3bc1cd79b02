"""Loading what ``grip export`` wrote: the network behind the shared forward signature,
and its metadata (graph settings, horizons, name). Reading only: ``deploy.export`` writes
these files and checks them through ``Predictor.from_exported``, which reads them here.

The format is told by the suffix: ``.onnx`` (ONNX Runtime), ``.pt2`` (``torch.export``),
anything else TorchScript (``.ts``; deprecated). A file that does not load (truncated,
empty, another format under the suffix) is a one-line ``ModelError`` naming it.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from grip_lightning.data.graph import GraphConfig
from grip_lightning.deploy.errors import ModelError, first_line

META_KEY = "grip_lightning"


class OnnxNet(nn.Module):
    """An ONNX Runtime session behind the shared forward signature (extra inputs by name,
    fed in the order of ``extra_inputs``)."""

    cpu_only = True  # the session's provider (``Predictor.to`` refuses other devices)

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


class ExportedNet(nn.Module):
    """A TorchScript module or a ``torch.export`` program behind the shared forward signature
    (the extra inputs passed after the four shared ones, in the order of ``extra_inputs``)."""

    cpu_only = True  # exported from CPU tensors (``Predictor.to`` refuses other devices)

    def __init__(self, module: Any, meta: dict[str, Any], path: Path) -> None:
        super().__init__()
        self.path = path
        # held outside the submodule registry: an exported program's module refuses
        # train()/eval(), which Predictor calls on the net (it is inference-only anyway)
        object.__setattr__(self, "module", module)
        self.history, self.future = meta.get("history"), meta.get("future")
        self.extra_inputs = tuple(meta.get("extra_inputs", ()))
        self.max_agent_slots = meta.get("max_agent_slots")  # .pt2: the range it was exported for

    def forward(self, *args: Tensor, **extra: Tensor) -> Tensor:
        cap = self.max_agent_slots
        if cap is not None and args[0].shape[1] > cap:
            raise ModelError(f"{self.path}: a batch of {args[0].shape[1]} agent slots, but this "
                             f"file takes at most {cap} (use the checkpoint or .onnx)")
        with torch.no_grad():
            return self.module(*args, *(extra[n] for n in self.extra_inputs))


def load_exported(path: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """(network, metadata) of an exported file (.onnx, .pt2, else TorchScript)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: exported model not found")
    kind = {".onnx": "ONNX", ".pt2": "torch.export"}.get(path.suffix, "TorchScript")
    if path.stat().st_size == 0:
        raise ModelError(f"{path}: empty file (expected an {kind} file of grip export)")
    try:
        if path.suffix == ".onnx":
            net, meta = _load_onnx(path)
        elif path.suffix == ".pt2":
            net, meta = _load_pt2(path)
        else:
            net, meta = _load_torchscript(path)
    except ModelError:
        raise
    except Exception as e:  # noqa: BLE001 (protobuf, zip, runtime errors: all "does not load")
        raise ModelError(f"{path}: not a loadable {kind} file (truncated, or written by "
                         f"something other than grip export?): {first_line(e)}") from None
    return net, meta


def _meta(path: Path, text: str | None) -> dict[str, Any]:
    try:
        meta = json.loads(text or "{}")
    except json.JSONDecodeError as e:
        raise ModelError(f"{path}: its {META_KEY} metadata is not JSON ({e})") from None
    if not isinstance(meta, dict):
        raise ModelError(f"{path}: its {META_KEY} metadata is not a JSON object")
    return meta


def _load_onnx(path: Path) -> tuple[nn.Module, dict[str, Any]]:
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    props = {p.key: p.value for p in model.metadata_props}
    meta = _meta(path, props.get(META_KEY))
    return OnnxNet(path, meta.get("history"), meta.get("future"),
                   tuple(meta.get("extra_inputs", ()))), meta


def _load_torchscript(path: Path) -> tuple[nn.Module, dict[str, Any]]:
    files = {f"{META_KEY}.json": ""}
    module = torch.jit.load(str(path), map_location="cpu", _extra_files=files)
    meta = _meta(path, files[f"{META_KEY}.json"])
    return ExportedNet(module, meta, path), meta


def _load_pt2(path: Path) -> tuple[nn.Module, dict[str, Any]]:
    files = {f"{META_KEY}.json": ""}
    with _quiet("torch.export", "torch._export"):  # it logs a traceback before raising
        program = torch.export.load(str(path), extra_files=files)
    meta = _meta(path, files[f"{META_KEY}.json"])
    return ExportedNet(program.module(), meta, path), meta


@contextlib.contextmanager
def _quiet(*loggers: str) -> Iterator[None]:
    saved = [(log, log.level) for log in map(logging.getLogger, loggers)]
    for log, _ in saved:
        log.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for log, level in saved:
            log.setLevel(level)


def graph_from_meta(meta: dict[str, Any], path: str | Path | None = None) -> GraphConfig:
    """The graph settings an exported file was trained with."""
    try:
        return GraphConfig.from_hparams(meta.get("graph"))
    except (TypeError, ValueError, KeyError, AttributeError) as e:
        raise ModelError(f"{path or 'exported file'}: its graph settings do not load "
                         f"({first_line(e)})") from None
