"""A graph-conv block's training-mode pointwise work as two fused autograd nodes.

``norm_drop_shift``: BatchNorm (batch statistics) -> dropout -> the time-shifted copies the
temporal conv's GEMM reads; ``norm_add_relu``: BatchNorm -> + skip -> ReLU. Each is one
statistics pass and one apply pass forward, two passes backward (``gcn_block.c``), where
eager torch makes ~26 passes over the block's (M*T, C) tensors in all. Same math as
``ChannelBatchNorm`` / ``fast.block.dropout`` / ``TemporalConv`` (same random bits for the
dropout mask); running statistics are updated as ``nn.BatchNorm1d`` does.
"""

from __future__ import annotations

import ctypes

import torch
from torch import Tensor, nn

from grip_lightning.models.fast import native


def _partial(c: int) -> Tensor:
    """Per-thread slots for the kernels' deterministic sums (threads x 2C doubles)."""
    return torch.empty(torch.get_num_threads() * 2 * c, dtype=torch.float64)


def _stats(x: Tensor, eps: float) -> tuple[Tensor, Tensor, Tensor]:
    """Per-channel mean, biased variance and 1/sqrt(var + eps) of x (R, C)."""
    r, c = x.shape
    mean, var, rstd = (x.new_empty(c) for _ in range(3))
    partial = _partial(c)  # held here: a temporary's memory could be reused mid-call
    native.call("bn_stats", x, r, c, eps, partial, torch.get_num_threads(), mean, var, rstd)
    return mean, var, rstd


def _bn_backward(g: Tensor, x: Tensor, gamma: Tensor, mean: Tensor, rstd: Tensor,
                 partial: Tensor, used: ctypes.c_int64) -> tuple[Tensor, Tensor]:
    """BatchNorm's backward from pass 1's per-thread sums: turns g (the gradient at the
    BatchNorm output) into the input's gradient in place; returns (d_gamma, d_beta)."""
    r, c = x.shape
    sum_g, sum_gh = (g.new_empty(c) for _ in range(2))
    native.call("reduce_partials", partial, used.value, c, sum_g, sum_gh)
    gamma = gamma.detach().contiguous()
    native.call("bn_backward_apply", g, x, mean, rstd, gamma, sum_g, sum_gh, r, c)
    return sum_gh, sum_g


class _NormDropShift(torch.autograd.Function):
    @staticmethod
    def forward(ctx, y: Tensor, gamma: Tensor, beta: Tensor, bits: Tensor | None,  # type: ignore[override]
                k: int, t: int, eps: float) -> tuple[Tensor, Tensor, Tensor]:
        r, c = y.shape
        mean, var, rstd = _stats(y, eps)
        scale = rstd * gamma.detach()
        shift = beta.detach() - mean * scale
        cols = y.new_empty(r, k * c)
        native.call("norm_drop_shift", y, scale, shift, bits, cols, r, t, c, k)
        ctx.save_for_backward(y, gamma, mean, rstd)
        ctx.bits, ctx.k, ctx.t = bits, k, t
        ctx.mark_non_differentiable(mean, var)
        return cols, mean, var

    @staticmethod
    def backward(ctx, d_cols: Tensor, *_: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        y, gamma, mean, rstd = ctx.saved_tensors
        r, c = y.shape
        d_cols = d_cols.contiguous()
        g_y, partial, used = torch.empty_like(y), _partial(c), ctypes.c_int64(1)
        native.call("norm_drop_shift_backward1", d_cols, y, mean, rstd, ctx.bits, g_y, r, ctx.t,
                    c, ctx.k, partial, torch.get_num_threads(), used)
        d_gamma, d_beta = _bn_backward(g_y, y, gamma, mean, rstd, partial, used)
        return g_y, d_gamma, d_beta, None, None, None, None


class _NormAddRelu(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u: Tensor, gamma: Tensor, beta: Tensor, res: Tensor | None,  # type: ignore[override]
                eps: float) -> tuple[Tensor, Tensor, Tensor]:
        r, c = u.shape
        mean, var, rstd = _stats(u, eps)
        scale = rstd * gamma.detach()
        shift = beta.detach() - mean * scale
        out = torch.empty_like(u)
        native.call("norm_add_relu", u, scale, shift, res, out, r, c)
        ctx.save_for_backward(u, out, gamma, mean, rstd)
        ctx.has_res = res is not None
        ctx.mark_non_differentiable(mean, var)
        return out, mean, var

    @staticmethod
    def backward(ctx, g_out: Tensor, *_: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        u, out, gamma, mean, rstd = ctx.saved_tensors
        r, c = u.shape
        g_out = g_out.contiguous()
        g_u, partial, used = torch.empty_like(u), _partial(c), ctypes.c_int64(1)
        g_res = torch.empty_like(u) if ctx.has_res else None
        native.call("norm_add_relu_backward1", g_out, out, u, mean, rstd, g_u, g_res, r, c,
                    partial, torch.get_num_threads(), used)
        d_gamma, d_beta = _bn_backward(g_u, u, gamma, mean, rstd, partial, used)
        return g_u, d_gamma, d_beta, g_res, None


def _update_running(bn: nn.BatchNorm1d, mean: Tensor, var: Tensor, rows: int) -> None:
    """``nn.BatchNorm1d``'s training-mode update: momentum (or cumulative) average of the
    batch mean and the unbiased batch variance."""
    if not bn.track_running_stats or bn.running_mean is None:
        return
    with torch.no_grad():
        bn.num_batches_tracked.add_(1)
        mom = bn.momentum if bn.momentum is not None else 1.0 / float(bn.num_batches_tracked)
        bn.running_mean.lerp_(mean, mom)
        bn.running_var.lerp_(var * (rows / max(rows - 1, 1)), mom)


def usable(x: Tensor, bn: nn.Module, p: float) -> bool:
    """Whether a block's training-mode tail can run fused (else the module-by-module path).

    x: the (M, T, C) graph-op output. One row (M = T = 1) is left to BatchNorm, which
    refuses it in training ("Expected more than 1 value per channel").
    """
    return (isinstance(bn, nn.BatchNorm1d) and bn.affine and p in (0.0, 0.5)
            and x.dtype == torch.float32 and x.device.type == "cpu"
            and x.shape[0] * x.shape[1] > 1
            and not torch.is_autocast_enabled("cpu") and native.library() is not None)


def usable_for(block: nn.Module) -> bool:
    """Whether a block's settings let its training-mode tail run fused (the data permitting:
    see ``usable``)."""
    bn = block.bn_graph
    return (isinstance(bn, nn.BatchNorm1d) and bn.affine and block.dropout.p in (0.0, 0.5)
            and not getattr(block, "relu_after_graph", False) and native.library() is not None)


def norm_drop_shift(y: Tensor, bn: nn.BatchNorm1d, bits: Tensor | None, k: int) -> Tensor:
    """(M, T, C) graph-op output -> (M*T, k*C) conv input: shifted dropout(BN(y)) blocks."""
    m, t, c = y.shape
    cols, mean, var = _NormDropShift.apply(y.reshape(m * t, c).contiguous(), bn.weight,
                                           bn.bias, bits, k, t, bn.eps)
    _update_running(bn, mean, var, m * t)
    return cols


def norm_add_relu(u: Tensor, bn: nn.BatchNorm1d, res: Tensor | None) -> Tensor:
    """relu(BN(u) + res) for u, res (R, C)."""
    out, mean, var = _NormAddRelu.apply(u.contiguous(), bn.weight, bn.bias,
                                        None if res is None else res.contiguous(), bn.eps)
    _update_running(bn, mean, var, u.shape[0])
    return out
