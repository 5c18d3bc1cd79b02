"""The ``num_seq2seq`` Seq2Seq nets of GRIP++ run as one stacked ensemble.

Each net keeps its own ``nn.GRU`` / ``nn.LSTM`` modules (standard parameters and state
dicts); here their weights are stacked along a leading net dimension S, so every gate op
and matmul serves all nets at once (batched matmuls). That is the same function as
averaging ``net(feat, start, future)`` over the nets (``grip_lightning.models.grip_pp.
Seq2Seq.forward``, the reference the tests compare with), at a fraction of the per-op
overhead that dominates small RNNs on CPU. It also stops each row at its horizon.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from grip_lightning.models.fast.gru import _gru_cell, _lstm_cell
from grip_lightning.models.fast.tracing import tracing


class _StackedRNN:
    """One RNN layer's weights stacked over S nets, in the layout the fused loop needs.

    GRU: ``bias_i`` = b_ih + (b_hr, b_hz, 0) and ``b_hn`` separate (it sits inside r * ...),
    so the recurrent matmul needs no bias. LSTM: ``bias_i`` = b_ih + b_hh.
    """

    def __init__(self, rnns: list[nn.Module], layer: int, lstm: bool) -> None:
        def stacked(name: str) -> Tensor:
            return torch.stack([getattr(r, f"{name}_l{layer}") for r in rnns])

        self.lstm = lstm
        self.w_ih = stacked("weight_ih")  # (S, G*H, In)
        self.w_hh_t = stacked("weight_hh").transpose(1, 2)  # (S, H, G*H)
        b_ih, b_hh = stacked("bias_ih"), stacked("bias_hh")  # (S, G*H)
        if lstm:
            self.bias_i = b_ih + b_hh
            self.b_hn = b_ih.new_zeros(0)
        else:
            hid = self.w_hh_t.shape[1]
            zeros = b_hh.new_zeros(b_hh.shape[0], hid)
            self.bias_i = b_ih + torch.cat([b_hh[:, : 2 * hid], zeros], dim=1)
            self.b_hn = b_hh[:, None, 2 * hid :]  # (S, 1, H)

        # each net's weight twice, for matmuls over (2S, M/2) row halves (``_bmm``)
        self.w_hh_t2 = self.w_hh_t.repeat_interleave(2, dim=0)
        self.w_ih_t2 = self.w_ih.mT.repeat_interleave(2, dim=0)

    def step(self, gi: Tensor, h: Tensor, c: Tensor, add_bias: bool = False,
             zero_state: bool = False) -> tuple[Tensor, Tensor]:
        """One step; ``add_bias``: ``gi`` lacks ``bias_i`` (the cell adds it, in one pass).
        ``zero_state``: h (and c) are the all-zero initial state, so h W_hh is skipped."""
        b_i = self.bias_i[:, None] if add_bias else None
        if self.lstm:
            gates = gi if b_i is None else gi + b_i
            return _lstm_cell(gates if zero_state else gates + _bmm(h, self.w_hh_t,
                                                                    self.w_hh_t2), c)
        if zero_state:  # one zero row block shared by all nets (stride 0): no matmul
            gh = h.new_zeros(1, *gi.shape[1:]).expand(gi.shape)
        else:
            gh = _bmm(h, self.w_hh_t, self.w_hh_t2)
        return _gru_cell(gi, gh, self.b_hn, h, b_i), c


def _bmm(x: Tensor, w: Tensor, w2: Tensor) -> Tensor:
    """``torch.bmm(x, w)`` for x (S, R, In), w (S, In, Out); ``w2`` is w with each net's
    matrix twice.

    With S = 3 nets on 2 threads, the batched GEMM hands one thread two matrices and the
    other one; splitting every net's rows into two halves makes it 6 even pieces (~20 %
    faster, and so is its backward). Needs an even R (``fused_seq2seq`` pads M) and a
    reshape-able x; torch.export / tracing keep the plain call (M is symbolic there).
    """
    s, r, _ = x.shape
    if tracing() or r % 2:
        return torch.bmm(x, w)
    return torch.bmm(x.reshape(2 * s, r // 2, x.shape[-1]), w2).view(s, r, w.shape[-1])


def _stacked_weights(nets: Sequence[nn.Module], layers: int, lstm: bool) -> tuple[Any, ...]:
    """Stacked encoder/decoder/head weights of ``nets``; cached while no gradient is tracked.

    Stacking is ~30 small ops per forward: noticeable at batch 1. With gradients enabled the
    stacks must be rebuilt each call (they are part of the autograd graph); without, they
    are reused until any parameter changes (its ``_version``) or moves.
    """
    params = [p for net in nets for p in net.parameters()]
    cacheable = not (torch.is_grad_enabled() or tracing())
    key = (tuple(id(p) for p in params), tuple(p._version for p in params),
           tuple(p.data_ptr() for p in params), params[0].device, params[0].dtype) \
        if cacheable else None
    cached = getattr(nets[0], "_stack_cache", None)
    if key is not None and cached is not None and cached[0] == key:
        return cached[1]
    enc = [_StackedRNN([net.encoder for net in nets], k, lstm) for k in range(layers)]
    dec = [_StackedRNN([net.decoder for net in nets], k, lstm) for k in range(layers)]
    head_w = torch.stack([net.head.weight for net in nets]).mT  # (S, H, 2)
    head_b = torch.stack([net.head.bias for net in nets])[:, None]
    out = (enc, dec, head_w, head_b)
    if key is not None:
        object.__setattr__(nets[0], "_stack_cache", (key, out))
    return out


def fused_seq2seq(nets: Sequence[nn.Module], feat: Tensor, start: Tensor, future: int,
                  horizon: Tensor | None = None) -> Tensor:
    """Average of ``net(feat, start, future)`` over ``nets``, computed for all nets at once.

    feat: (M, T, C); start: (M, 2) -> (M, future, 2). Weights are stacked along a leading
    net dimension S, so each gate op / matmul serves every net (``bmm`` over S). An odd M
    gets one zero row (dropped from the result) so that ``_bmm`` can split rows evenly.
    ``horizon`` (M,), non-increasing: decode row i for its first horizon[i] steps only
    (decoder step k runs on the prefix of rows still needed); later outputs are 0.
    """
    s = len(nets)
    m_real = feat.shape[0]
    if not tracing() and m_real % 2:  # an even row count lets every matmul split evenly
        feat = torch.cat([feat, feat.new_zeros(1, *feat.shape[1:])])
        start = torch.cat([start, start.new_zeros(1, 2)])
    m = feat.shape[0]
    rows = [m] * future
    if horizon is not None and not tracing():
        if horizon.numel() > 1 and bool((horizon[1:] > horizon[:-1]).any()):
            raise ValueError("fused_seq2seq: horizon must be non-increasing (sort the rows)")
        needed = (horizon[:, None] > torch.arange(future, device=horizon.device)).sum(0)
        rows = [min(m, k + k % 2) for k in needed.tolist()]  # even, for ``_bmm``'s halves
    first = nets[0]
    lstm, residual = first.lstm, first.decoder_residual
    layers, hid = first.encoder.num_layers, first.encoder.hidden_size
    enc, dec, head_w, head_b = _stacked_weights(nets, layers, lstm)

    hs: list[Tensor] = []
    cs: list[Tensor] = []
    # encoder, layer by layer, each step's input projection its own (b)mm: one GEMM over
    # all T steps would leave autograd to stack the T per-step gradients back into its
    # (S, T, M, G*H) input in the backward (unbind's backward), an extra pass over the
    # largest tensor of the net; per step, each gradient goes straight into its GEMM.
    # The bias is added by the step (inside the fused kernel) rather than broadcast first.
    xs = list(feat.transpose(0, 1).contiguous().unbind(0))  # T x (M, C), shared by all nets
    for k, rnn in enumerate(enc):
        h = feat.new_zeros(s, m, hid)
        c = feat.new_zeros(s, m, hid) if lstm else h
        outs = []
        for step, x_t in enumerate(xs):
            if k == 0:  # the same input for every net: a stride-0 batch
                gi = torch.bmm(x_t.expand(s, *x_t.shape), rnn.w_ih.mT)
            else:
                gi = _bmm(x_t, rnn.w_ih.mT, rnn.w_ih_t2)
            h, c = rnn.step(gi, h, c, add_bias=True, zero_state=step == 0)
            outs.append(h)
        xs = outs
        hs.append(h)
        cs.append(c)

    # decoder, autoregressive, all layers per step
    prev = start.unsqueeze(0).expand(s, m, 2)
    preds = []
    for step in range(future):
        if rows[step] < prev.shape[1]:  # rows past their horizon drop out (a prefix)
            if rows[step] == 0:
                break
            prev = prev[:, : rows[step]]
            hs = [x[:, : rows[step]] for x in hs]
            cs = [x[:, : rows[step]] for x in cs]
        inp = prev
        for k, rnn in enumerate(dec):
            gi = _bmm(inp, rnn.w_ih.mT, rnn.w_ih_t2)  # bias_i is added inside the step
            hs[k], cs[k] = rnn.step(gi, hs[k], cs[k], add_bias=True)
            inp = hs[k]
        out = torch.baddbmm(head_b, inp, head_w)
        if residual:
            out = prev + out
        preds.append(out if out.shape[1] == m else F.pad(out, (0, 0, 0, m - out.shape[1])))
        prev = out
    preds += [prev.new_zeros(s, m, 2)] * (future - len(preds))
    return torch.stack(preds, dim=2).mean(dim=0)[:m_real]


def drop_cache(nets: Sequence[nn.Module]) -> None:
    """Forget the inference-time stacked weights of ``nets`` (``_stacked_weights``).

    Optimizers that update weights without bumping their version counter (fused Adam,
    ``p.data`` writes) would otherwise leave the cache stale.
    """
    for net in nets:
        net.__dict__.pop("_stack_cache", None)
