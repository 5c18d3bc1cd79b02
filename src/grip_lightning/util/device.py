"""Which torch device a prediction runs on: ``--device auto|cpu|cuda|cuda:N``.

Training picks its device through Lightning (``trainer.accelerator: auto``); the verbs that
run a trained model outside Lightning (predict, evaluate, plot, bench) take this option.
``auto`` is the first GPU when torch sees one, else the CPU, so nothing needs a GPU.
"""

from __future__ import annotations

from typing import Any

from grip_lightning.util.errors import GripError

#: ``--precision``: float32, or the forward under autocast to bfloat16 / float16
#: (``deploy.predictor.PRECISIONS`` maps them to dtypes; here without importing torch)
PRECISION_CHOICES = ("32", "bf16", "16")
#: each precision as the command line spells it (Lightning's words)
PRECISION_WORDS = {"32": "32-true", "bf16": "bf16-mixed", "16": "16-mixed"}


class DeviceError(GripError, ValueError):
    """A device that this machine does not have, or a spelling that names none."""


def resolve_device(spec: str | None) -> Any:
    """``spec`` as a ``torch.device`` this machine has; ``DeviceError`` (one line) if not.

    ``None`` and ``"auto"``: ``cuda`` when ``torch.cuda.is_available()``, else ``cpu``.
    """
    import torch

    if is_auto(spec):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    spec = str(spec).strip().lower()
    kind, colon, index = spec.partition(":")
    if kind == "cpu" and not colon:
        return torch.device("cpu")
    if kind != "cuda" or (colon and not (index.isdigit() and str(int(index)) == index)):
        raise DeviceError(f"--device {spec}: expected auto, cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        raise DeviceError(f"--device {spec}: this torch sees no CUDA GPU "
                          f"(torch {torch.__version__}, torch.cuda.is_available() is False); "
                          "use --device cpu, or install a CUDA build of torch")
    count = torch.cuda.device_count()
    if index and int(index) >= count:
        raise DeviceError(f"--device {spec}: there are {count} CUDA device(s), "
                          f"numbered 0..{count - 1}")
    return torch.device("cuda", int(index)) if index else torch.device("cuda")


def is_auto(spec: str | None) -> bool:
    """Whether ``spec`` leaves the choice to :func:`resolve_device` (``None``, ``auto``)."""
    return spec is None or str(spec).strip().lower() == "auto"


def net_device(net: Any) -> Any:
    """The device of ``net``'s first parameter or buffer; the CPU for a net with none."""
    import itertools

    import torch

    first = next(itertools.chain(net.parameters(), net.buffers()), None)
    return torch.device("cpu") if first is None else first.device


def synchronize(device: Any) -> None:
    """Wait for the device's queued work (a timing on a GPU must; the CPU has none)."""
    import torch

    if getattr(device, "type", str(device)).startswith("cuda"):
        torch.cuda.synchronize(device)


def describe(device: Any) -> str:
    """``cpu``, or ``cuda:0 (NVIDIA H100 ...)``: the device line of ``grip bench``."""
    import torch

    if getattr(device, "type", None) != "cuda":
        return "cpu"
    index = device.index if device.index is not None else torch.cuda.current_device()
    return f"cuda:{index} ({torch.cuda.get_device_name(index)})"
