"""The GRU and LSTM steps of the fused Seq2Seq ensemble, with a hand-written GRU backward.

``_gru_math`` is PyTorch's GRU step written out (the gate layout of ``nn.GRU``); the
autograd node ``_GRUCell`` runs it, or the C kernel of ``native`` where it applies
(float32 on CPU), in one pass each way. Checked against ``nn.GRU`` in the tests.
"""

from __future__ import annotations

import torch
from torch import Tensor

from grip_lightning.models.fast import native
from grip_lightning.models.fast.tracing import tracing


def _gru_math(gi: Tensor, gh: Tensor, b_hn: Tensor, h: Tensor, b_i: Tensor | None = None
              ) -> tuple[Tensor, ...]:
    """PyTorch's GRU step; ``gi`` (+ ``b_i`` if given) holds b_ih and b_hr/b_hz, ``gh`` =
    h W_hh^T without bias.

    r, z = σ(gi_rz + gh_rz); n = tanh(gi_n + r (gh_n + b_hn)); h' = n + z (h - n).
    """
    dt = gh.dtype  # the matmul's dtype: under autocast, gi / h / b_hn may differ
    if b_i is not None:
        gi = gi + b_i
    gi, b_hn, h = gi.to(dt), b_hn.to(dt), h.to(dt)
    hid = h.shape[-1]
    rz = torch.add(gi[..., : 2 * hid], gh[..., : 2 * hid]).sigmoid_()
    ghn = gh[..., 2 * hid :] + b_hn
    n = torch.addcmul(gi[..., 2 * hid :], rz[..., :hid], ghn).tanh_()
    return torch.lerp(n, h, rz[..., hid:]), rz, ghn, n


class _GRUCell(torch.autograd.Function):
    """GRU step with a hand-written backward: ~half the kernels of autograd's version.

    Small RNNs on CPU are bound by per-kernel cost, and autograd's backward of the sliced
    gates adds zero-fills and concatenations; this writes the gate gradients straight into
    one buffer. Where the fused C kernel is available (``native``) each direction is a
    single pass instead. Same math as ``_gru_math`` (checked against ``nn.GRU`` in the tests).
    """

    @staticmethod
    def forward(ctx, gi: Tensor, gh: Tensor, b_hn: Tensor, h: Tensor,  # type: ignore[override]
                b_i: Tensor | None = None) -> Tensor:
        h = h.to(gh.dtype)
        ctx.with_b_i = b_i is not None
        if native.usable(gi, gh, b_hn, h, b_i):
            h_new, rz, ghn, n = native.gru_forward(gi, gh, b_hn, h, b_i)
        else:
            h_new, rz, ghn, n = _gru_math(gi, gh, b_hn, h, b_i)
        ctx.save_for_backward(rz, ghn, n, h)
        return h_new

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        rz, ghn, n, h = ctx.saved_tensors
        if native.backward_usable(g, rz, ghn, n, h):
            d_gi, d_gh, d_bi, d_bhn, gz = native.gru_backward(g, rz, ghn, n, h, ctx.with_b_i)
            return d_gi, d_gh, d_bhn, gz, d_bi
        hid = h.shape[-1]
        r, z = rz[..., :hid], rz[..., hid:]
        d_gi = g.new_empty(*g.shape[:-1], 3 * hid)
        d_ar, d_az, d_an = d_gi.split(hid, dim=-1)
        gz = g * z  # dh' / dh through the update gate
        aten = torch.ops.aten
        aten.tanh_backward.grad_input(g - gz, n, grad_input=d_an)
        aten.sigmoid_backward.grad_input(g * (h - n), z, grad_input=d_az)
        aten.sigmoid_backward.grad_input(d_an * ghn, r, grad_input=d_ar)
        d_gh = torch.empty_like(d_gi)
        d_gh[..., : 2 * hid] = d_gi[..., : 2 * hid]
        d_ghn = torch.mul(d_an, r, out=d_gh[..., 2 * hid :])
        d_bi = d_gi.sum(dim=-2, keepdim=True) if ctx.with_b_i else None
        return d_gi, d_gh, d_ghn.sum(dim=-2, keepdim=True), gz, d_bi


def _gru_cell(gi: Tensor, gh: Tensor, b_hn: Tensor, h: Tensor, b_i: Tensor | None = None
              ) -> Tensor:
    if tracing():
        return _gru_math(gi, gh, b_hn, h, b_i)[0]
    if torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in (gi, gh, b_hn, h, b_i)
    ):
        return _GRUCell.apply(gi, gh, b_hn, h, b_i)
    if native.usable(gi, gh, b_hn, h, b_i):
        return native.gru_forward(gi, gh, b_hn, h, b_i)[0]
    return _gru_math(gi, gh, b_hn, h, b_i)[0]  # other dtypes / devices: plain ops


def _lstm_cell(gates: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
    """PyTorch's LSTM step (gate order i, f, g, o); ``gates`` include both biases."""
    i, f, g, o = gates.chunk(4, dim=-1)
    c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
    return torch.sigmoid(o) * torch.tanh(c), c
