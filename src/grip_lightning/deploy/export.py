"""Export a trained network to ONNX, torch.export (.pt2) or TorchScript, checked against
PyTorch on real scenes.

TorchScript (``torch.jit.trace``) is deprecated upstream in favour of ``torch.export``; it is
kept for runtimes that only read TorchScript (LibTorch's ``torch::jit::load`` in C++).
All formats take the shared forward signature ``(hist_pos, hist_valid, adjacency,
agent_mask)``, then the net's ``extra_inputs`` in order (``agent_type``, ...), with a dynamic
number of scenes and agents, and carry the graph options, horizons and extra input names as
metadata, so ``Predictor.from_exported`` rebuilds the same predictor (graph built in Python,
the network in the exported runtime). A net ``torch.export`` cannot trace (the LSTM
baselines V-LSTM and CS-LSTM: an early return on a data-dependent count) is refused for onnx
and pt2 with one line saying why and where; TorchScript exports them.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import tempfile
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from grip_lightning.data.contract import SceneArrays
from grip_lightning.deploy.exported import META_KEY
from grip_lightning.deploy.paths import check_out_file
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.util.atomic import atomic_write
from grip_lightning.util.errors import GripError

INPUT_NAMES = ["hist_pos", "hist_valid", "adjacency", "agent_mask"]

#: the suffixes each format is written under (``Predictor.load`` tells formats by suffix)
SUFFIXES = {"onnx": (".onnx",), "pt2": (".pt2",), "torchscript": (".ts", ".pt"),
            "weights": (".ckpt",)}


class ExportError(GripError):
    """Export failed or the exported model disagrees with PyTorch."""


#: extra net inputs export can pass (each with dynamic scenes (dim 0) and agents (dim 1))
EXPORTABLE_EXTRA = ("agent_type", "hist_heading", "agent_size")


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
           atol: float = 1e-4, progress: Callable[[str], None] | None = None
           ) -> dict[str, Any]:
    """Write ``out`` and check it on other real scenes; returns the check's figures.
    ``progress``: told each step (tracing and checking take a minute or two)."""
    say = progress or (lambda line: None)
    if fmt not in SUFFIXES:
        raise ExportError(f"format must be one of {', '.join(SUFFIXES)}, got {fmt!r}")
    final = Path(out)
    if final.suffix not in SUFFIXES[fmt]:
        raise ExportError(f"{final}: a {fmt} export is read back by its suffix: name it "
                          f"{' or '.join('*' + x for x in SUFFIXES[fmt])}")
    check_out_file(final, ExportError)
    if arrays.num_scenes < 8:
        raise ExportError(f"{final}: the export needs at least 8 scenes of the split to "
                          f"trace and check it; this split has {arrays.num_scenes}")
    net = _Positional(predictor.net.eval(), _extra(predictor))
    example = _inputs(predictor, arrays, list(range(4)))
    # written and checked beside the target, renamed over it only once the check passes:
    # a failed export never costs an earlier good file
    how = "its weights" if fmt == "weights" else "traced on 4 scenes of the split"
    say(f"exporting {predictor.name} to {final} as {fmt} ({how}) ...")
    try:
        # a name of its own (mkstemp): never a file of the user's that happens to be there
        fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.checking-", suffix=final.suffix,
                                   dir=final.parent)
        os.close(fd)
        out = Path(tmp)
    except OSError as e:
        raise ExportError(f"{final}: cannot write ({e.strerror or e})") from None
    try:
        _write(predictor, fmt, net, example, out, final)
    except OSError as e:  # the folder turned unwritable, the disk filled, ...
        out.unlink(missing_ok=True)
        raise ExportError(f"{final}: cannot write ({e.strerror or e})") from None
    except BaseException:  # a net the exporter cannot trace, Ctrl-C: nothing left behind
        out.unlink(missing_ok=True)
        raise
    say("checking the exported file against PyTorch on 1, 7 and 32 other scenes ...")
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
    try:
        os.replace(out, final)
    except OSError as e:  # e.g. a folder created at the target meanwhile
        out.unlink(missing_ok=True)
        raise ExportError(f"{final}: cannot write ({e.strerror or e})") from None
    return {"path": str(final), "bytes": final.stat().st_size, "max_abs_diff_m": worst}


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


@contextlib.contextmanager
def _traced(predictor: Predictor, fmt: str, final: Path) -> Iterator[None]:
    """Around a trace: a net the exporter cannot trace is one ``ExportError`` line saying
    why and where, not torch's multi-page traceback.

    The usual cause is Python control flow on a data-dependent size (V-LSTM's and
    CS-LSTM's ``if idx.numel() == 0`` early return): ``torch.export``, behind both onnx and
    pt2, refuses to guess the branch; ``torch.jit.trace`` records the one taken."""
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            yield  # quiet: the ONNX exporter narrates its steps, torch.export dumps the graph
    except (OSError, ExportError):
        raise
    except Exception as e:  # noqa: BLE001 (torch's exporters raise many kinds)
        root: BaseException = e
        while root.__cause__ is not None:  # the ONNX exporter wraps torch.export's error
            root = root.__cause__
        text = _ANSI.sub("", str(root))
        where = re.search(r"Caused by: \((.+?)\)", text)  # torch names the user frame
        expr = re.search(r"data-dependent expression (.+?) \(unhinted", text)
        if expr:
            why = f"its forward branches on a data-dependent value ({expr.group(1)})"
        else:
            lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
            why = f"{type(root).__name__}: {lines[0][:200] if lines else ''}"
        at = f" at {where.group(1)}" if where else ""
        tracer = "torch.jit.trace" if fmt == "torchscript" else "torch.export"
        hint = "" if fmt == "torchscript" else \
            "; --format torchscript records the path taken (checked as any export)"
        raise ExportError(f"{final}: {type(predictor.net).__name__} does not export as {fmt}: "
                          f"{tracer} cannot trace it: {why}{at}{hint}") from e


def _dynamic_shapes(predictor: Predictor, fmt: str = "onnx") -> tuple[Any, ...]:
    """Scenes (dim 0) and agents dynamic on every input; the extra inputs as one group.

    Up to 4096 of each; for ``pt2`` agents up to the net's cap where it has one (a trainable
    graph's ``max_agents``): ``torch.export`` refuses a range wider than the net allows,
    where the ONNX exporter relaxes it."""
    cap = _agent_cap(predictor) if fmt == "pt2" else 4096
    b = torch.export.Dim("scenes", min=1, max=4096)
    n = torch.export.Dim("agents", min=1, max=cap)
    shapes = ({0: b, 1: n}, {0: b, 1: n}, {0: b, 2: n, 3: n}, {0: b, 1: n},
              *({0: b, 1: n} for _ in _extra(predictor)))
    if shapes[4:]:  # the extra inputs arrive as one *args group
        shapes = (*shapes[:4], shapes[4:])
    return shapes


def _agent_cap(predictor: Predictor) -> int:
    """Agent slots a .pt2 takes: 4096, or ``max_agents - 1`` with a trainable graph (its
    ``g_train[:, :n, :n]`` makes torch.export guard ``n != max_agents``)."""
    if getattr(predictor.net, "trainable_graph", False):
        return int(getattr(predictor.net, "max_agents", 4097)) - 1
    return 4096


def _write(predictor: Predictor, fmt: str, net: nn.Module, example: tuple[Tensor, ...],
           out: Path, final: Path) -> None:
    """Trace or export ``net`` on ``example`` and write it to ``out`` (atomically); errors
    name ``final``, the file asked for."""
    extra_files = {f"{META_KEY}.json": _meta(predictor)}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if fmt == "weights":
            slim = weights_checkpoint(predictor)
            atomic_write(out, lambda tmp: torch.save(slim, tmp))
        elif fmt == "torchscript":
            with _traced(predictor, fmt, final):
                traced = torch.jit.trace(net, example, check_trace=False)
            atomic_write(out, lambda tmp: torch.jit.save(traced, str(tmp),
                                                         _extra_files=extra_files))
        elif fmt == "pt2":
            with _traced(predictor, fmt, final):
                program = torch.export.export(net, example, strict=False,
                                              dynamic_shapes=_dynamic_shapes(predictor, fmt))
            buf = io.BytesIO()  # torch.export.save warns on a path not ending in .pt2
            meta = {**json.loads(_meta(predictor)), "max_agent_slots": _agent_cap(predictor)}
            torch.export.save(program, buf, extra_files={f"{META_KEY}.json": json.dumps(meta)})
            atomic_write(out, lambda tmp: tmp.write_bytes(buf.getvalue()))
        else:
            import logging

            logging.getLogger("torch.onnx").setLevel(logging.ERROR)
            shapes = _dynamic_shapes(predictor)
            with _traced(predictor, fmt, final):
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


def weights_checkpoint(predictor: Predictor) -> dict[str, Any]:
    """The net's weights and what rebuilds it (its class and arguments, the graph options),
    nothing of the training state: a checkpoint ``Predictor.from_checkpoint`` loads, a third
    of a ``grip fit`` checkpoint's size (no optimiser moments). What the released model is."""
    from grip_lightning.models.registry import net_config

    net = predictor.net
    return {
        "state_dict": {f"net.{k}": v.detach().cpu().contiguous()
                       for k, v in net.state_dict().items()},
        "hyper_parameters": {"net": net_config(net)},
        "datamodule_hyper_parameters": predictor.graph.as_dict(),
        "grip_export": {"name": predictor.name, "source": Path(predictor.source).name
                        if predictor.source else None},
    }


def _check(predictor: Predictor, path: Path, arrays: SceneArrays) -> float:
    """Largest |exported - PyTorch| over real agents of scene sets unlike the trace example."""
    loaded = (Predictor.from_checkpoint(path) if path.suffix == ".ckpt"
              else Predictor.from_exported(path))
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
