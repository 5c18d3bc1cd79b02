"""Whether a graph is being captured: the fast path then hands over to plain torch ops."""

from __future__ import annotations

import torch


def tracing() -> bool:
    """Inside torch.jit.trace / torch.export / torch.compile: plain ops only (the kernels are
    opaque ctypes calls, and the custom autograd nodes are not traceable)."""
    exporting = getattr(torch.compiler, "is_exporting", lambda: False)()
    return torch.jit.is_tracing() or exporting or torch.compiler.is_compiling()
