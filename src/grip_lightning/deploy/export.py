"""Export a trained network to ONNX or TorchScript, checked against PyTorch on real scenes.

Both formats take the shared forward signature ``(hist_pos, hist_valid, adjacency,
agent_mask)``, then the net's ``extra_inputs`` in order (``agent_type``, ...), with a dynamic
number of scenes and agents, and carry the graph options, horizons and extra input names as
metadata, so ``Predictor.from_exported`` rebuilds the same predictor (graph built in Python,
the network in the exported runtime).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from grip_lightning.data.contract import SceneArrays
from grip_lightning.deploy.exported import META_KEY
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.util.atomic import atomic_write

INPUT_NAMES = ["hist_pos", "hist_valid", "adjacency", "agent_mask"]


class ExportError(Exception):
    """Export failed or the exported model disagrees with PyTorch."""


#: extra net inputs export can pass (each with dynamic scenes (dim 0) and agents (dim 1))
EXPORTABLE_EXTRA = ("agent_type", "hist_heading")


class _Positional(nn.Module):
    """The net with its extra inputs as positional arguments (what exporters trace)."""

    def __init__(self, net: nn.Module, extra: tuple[str, ...]) -> None:
        super().__init__()
        self.net, self.extra = net, extra

    def forward(self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor,
                agent_mask: Tensor, *extra: Tensor) -> Tensor:
        return self.net(hist_pos, hist_valid, adjacency, agent_mask,
                        **dict(zip(self.extra, extra, strict=True)))


def _extra(predictor: Predictor) -> tuple[str, ...]:
    names = tuple(getattr(predictor.net, "extra_inputs", ()))
    unknown = [n for n in names if n not in EXPORTABLE_EXTRA]
    if unknown:
        raise ExportError(f"the net reads {unknown}, which export does not know how to pass")
    return names


def _inputs(predictor: Predictor, arrays: SceneArrays, scenes: list[int]) -> tuple[Tensor, ...]:
    b = predictor.collator(predictor.layout(arrays))(scenes)
    extra = b.net_inputs(_extra(predictor))
    return (b.hist_pos, b.hist_valid, b.adjacency, b.agent_mask,
            *(extra[n] for n in _extra(predictor)))


def _meta(predictor: Predictor) -> str:
    return json.dumps({
        "graph": predictor.graph.as_dict(), "name": predictor.name,
        "history": getattr(predictor.net, "history", None),
        "future": getattr(predictor.net, "future", None),
        "extra_inputs": list(_extra(predictor)),
    })


def export(predictor: Predictor, fmt: str, out: str | Path, arrays: SceneArrays,
           atol: float = 1e-4) -> dict[str, Any]:
    """Write ``out`` and check it on other real scenes; returns the check's figures."""
    if fmt not in ("onnx", "torchscript"):
        raise ExportError(f"format must be onnx or torchscript, got {fmt!r}")
    if arrays.num_scenes < 8:
        raise ExportError("need at least 8 scenes to trace and check the export")
    net = _Positional(predictor.net.eval(), _extra(predictor))
    example = _inputs(predictor, arrays, list(range(4)))
    final = Path(out)
    # written and checked beside the target, renamed over it only once the check passes:
    # a failed export never costs an earlier good file
    out = final.parent / f".{final.stem}.checking{final.suffix}"
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if fmt == "torchscript":
            traced = torch.jit.trace(net, example, check_trace=False)
            atomic_write(out, lambda tmp: torch.jit.save(
                traced, str(tmp), _extra_files={f"{META_KEY}.json": _meta(predictor)}))
        else:
            b, n = torch.export.Dim("scenes", min=1, max=4096), torch.export.Dim("agents",
                                                                                 min=1, max=4096)
            shapes = ({0: b, 1: n}, {0: b, 1: n}, {0: b, 2: n, 3: n}, {0: b, 1: n},
                      *({0: b, 1: n} for _ in _extra(predictor)))
            import contextlib
            import io
            import logging

            logging.getLogger("torch.onnx").setLevel(logging.ERROR)
            if shapes[4:]:  # the extra inputs arrive as one *args group
                shapes = (*shapes[:4], shapes[4:])
            with contextlib.redirect_stdout(io.StringIO()):  # the exporter narrates its steps
                program = torch.onnx.export(
                    net, example, dynamo=True, dynamic_shapes=shapes,
                    input_names=[*INPUT_NAMES, *_extra(predictor)], output_names=["future"],
                    verbose=False)

            def save(tmp: Path) -> None:
                import onnx

                program.save(str(tmp))
                model = onnx.load(str(tmp))
                entry = model.metadata_props.add()
                entry.key, entry.value = META_KEY, _meta(predictor)
                onnx.save(model, str(tmp))

            atomic_write(out, save)
    try:
        worst = _check(predictor, out, arrays)
    except Exception as e:
        out.unlink(missing_ok=True)
        raise ExportError(f"{final}: the exported file does not load or run: "
                          f"{type(e).__name__}: {e}") from e
    if not worst <= atol:  # NaN compares False: refused too
        out.unlink(missing_ok=True)
        raise ExportError(f"{final}: exported model differs from PyTorch by {worst:.2e} m "
                          f"(> {atol:.0e}); not written")
    os.replace(out, final)
    return {"path": str(final), "bytes": final.stat().st_size, "max_abs_diff_m": worst}


def _check(predictor: Predictor, path: Path, arrays: SceneArrays) -> float:
    """Largest |exported - PyTorch| over real agents of scene sets unlike the trace example."""
    loaded = Predictor.from_exported(path)
    rng = np.random.default_rng(0)
    worst = 0.0
    for k in (1, 7, 32):
        idx = sorted(rng.choice(arrays.num_scenes, size=min(k, arrays.num_scenes),
                                replace=False).tolist())
        args = _inputs(predictor, arrays, idx)
        names = _extra(predictor)
        kwargs = dict(zip(names, args[4:], strict=True))
        with torch.no_grad():
            ref = predictor.net(*args[:4], **kwargs)
        got = loaded.net(*args[:4], **kwargs)
        diff = (got - ref).abs()[args[3]]  # real slots only
        d = float(diff.max()) if diff.numel() else 0.0
        if math.isnan(d) or not torch.isfinite(got[args[3]]).all():
            return math.inf
        worst = max(worst, d)
    return worst
