"""Op-by-op pieces of a graph-conv block (``grip_pp.GraphConvBlock``) where its fused
operators do not apply (eval mode, ``relu_after_graph``, frozen BatchNorm, autocast):

* ``dropout``: the mask drawn from one random bit per element at p = 1/2
  (``half_keep_bits``), one ``torch.rand`` draw otherwise; ``keep_bits`` packs the same
  mask for ``grip::norm_drop_shift``, so both paths draw alike,
* ``temporal_conv``: the temporal conv as one GEMM on time-shifted columns with a
  hand-written backward.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from grip_lightning.models.fast.ops import capturing, shifted_columns, unpack_bits


def half_keep_bits(n: int, device: torch.device | str = "cpu") -> Tensor:
    """n fair random bits (uint8 bytes, at least n/8 of them) from torch's generator
    (``manual_seed`` reproduces them), 64 per draw."""
    size = ((n + 63) // 64,)
    if capturing():  # Dynamo takes no in-place random_: randint draws the same (from, to)
        words = torch.randint(-(2**63), 2**63 - 1, size, dtype=torch.int64, device=device)
    else:
        words = torch.empty(size, dtype=torch.int64, device=device)
        words.random_(-(2**63), 2**63 - 1)  # full 64-bit range: every bit is a fair coin
    return words.view(torch.uint8)


def keep_bits(n: int, p: float, device: torch.device | str = "cpu") -> Tensor:
    """Dropout's keep mask for n elements as bits (uint8 bytes, numpy's ``packbits`` order,
    the one ``grip::norm_drop_shift`` reads): ``half_keep_bits`` for p = 1/2, else the
    elements whose ``torch.rand`` draw is at least p, the same draws and comparison as
    ``dropout`` makes op by op, so both paths drop alike."""
    if p == 0.5:
        return half_keep_bits(n, device)
    keep = torch.rand(n, device=device) >= p
    if capturing() or keep.device.type != "cpu":
        k = F.pad(keep.to(torch.uint8), (0, (-n) % 8)).view(-1, 8)
        shifts = torch.arange(7, -1, -1, dtype=torch.uint8, device=keep.device)
        return (k << shifts).sum(-1, dtype=torch.uint8)
    return torch.from_numpy(np.packbits(keep.numpy()))


def _half_keep_mask(x: Tensor) -> Tensor:
    """Bernoulli(1/2) keep mask (uint8, shape of ``x``) from one random bit per element.

    numpy unpacks the bits of ``half_keep_bits`` (most significant bit of each byte
    first; the fused block kernel reads them in the same order). ~10x cheaper than
    ``rand_like`` + compare, which draws and converts one float per element. (Under
    torch.compile / export: the same bits unpacked by torch ops.)
    """
    bits = half_keep_bits(x.numel())
    if capturing():
        return unpack_bits(bits, x.numel()).view(x.shape)
    return torch.from_numpy(np.unpackbits(bits.numpy(), count=x.numel())).view(x.shape)


def dropout(x: Tensor, p: float, training: bool) -> Tensor:
    """Inverted dropout, the same distribution as ``nn.Dropout`` (``F.dropout``).

    The keep mask costs one random bit per element when p = 1/2 (the paper's value),
    else one ``rand_like`` draw; on CPU ``F.dropout``'s ``bernoulli_`` is ~3x slower than
    the latter and the mask was a top cost of the training step.
    """
    if not training or p == 0.0:
        return x
    if p == 1.0:
        return torch.zeros_like(x)
    if p == 0.5 and x.device.type == "cpu":
        keep = _half_keep_mask(x).to(x.dtype)
    else:
        keep = (torch.rand_like(x) >= p).to(x.dtype)
    return x * keep.mul_(1.0 / (1.0 - p))  # one saved mask, one mul each way


class _TemporalConvFn(torch.autograd.Function):
    """Temporal conv as one GEMM on shifted columns, with a hand-written backward.

    The input gradient is the k column blocks of ``grad @ W`` added back at their shifts
    (k strided adds); autograd's route through ``unfold`` / ``cat`` + ``pad`` costs a
    zero-filled buffer per block and was ~5 % of a training step.
    """

    @staticmethod
    def forward(ctx, x: Tensor, w: Tensor, bias: Tensor | None, k: int) -> Tensor:  # type: ignore[override]
        m, t, c = x.shape
        cols = shifted_columns(x, k).view(m * t, k * c)
        ctx.save_for_backward(cols, w)
        ctx.k, ctx.has_bias = k, bias is not None
        out = cols @ w.t() if bias is None else torch.addmm(bias, cols, w.t())
        return out.view(m, t, -1)

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        cols, w = ctx.saved_tensors
        k = ctx.k
        m, t, c_out = g.shape
        g2 = g.reshape(m * t, c_out).to(cols.dtype)  # under autocast g is bf16/fp16
        d_w = g2.t() @ cols
        d_b = g2.sum(0) if ctx.has_bias else None
        d_x = None
        if ctx.needs_input_grad[0]:
            c = w.shape[1] // k
            d_cols = (g2 @ w.to(g2.dtype)).view(m, t, k, c)
            p = k // 2
            d_x = d_cols[:, :, p].clone()  # centre block: no shift
            for j in range(k):
                s = j - p  # block j read x[t + s]
                if s < 0:
                    d_x[:, : t + s] += d_cols[:, -s:, j]
                elif s > 0:
                    d_x[:, s:] += d_cols[:, : t - s, j]
        return d_x, d_w, d_b, None


def temporal_conv(conv: nn.Conv1d, x: Tensor) -> Tensor:
    """``grip_pp.TemporalConv`` (same padding, channels-last (M, T, C)) as one GEMM on
    time-shifted copies of the input laid side by side (block j = step offset j - k//2;
    the Conv1d weight is permuted to that order)."""
    k = conv.kernel_size[0]
    if k == 1:
        return F.linear(x, conv.weight.squeeze(-1), conv.bias)
    w = conv.weight.permute(0, 2, 1).reshape(conv.out_channels, -1)  # (C_out, k*C_in)
    if torch.is_grad_enabled() and (x.requires_grad or w.requires_grad):
        return _TemporalConvFn.apply(x, w, conv.bias, k)
    return F.linear(shifted_columns(x, k), w, conv.bias)  # inference / export
