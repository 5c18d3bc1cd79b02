"""GRIP++ (Li et al.): a graph convolutional feature extractor + averaged Seq2Seq decoders.

Layout. Every per-agent operation (1x1 lift, temporal convs, BatchNorm, RNNs) runs on a
compact channels-last tensor of the M *real* agents of the batch, shape (M, T, C), gathered
once from the padded (B, N) slots. Only the graph operation needs the scene structure: it
scatters the compact features back to (B, N, ...) for one batched matmul and gathers them
again. Consequences:

* padding never reaches a real agent: padded slots carry zero features into the graph
  matmul, the effective graph is masked on rows and columns as well, and BatchNorm
  statistics come from real agents only (a padded BatchNorm would let the amount of
  padding shift the normalisation of real agents during training);
* results do not depend on how many padded slots a batch carries;
* per-agent layers do ~N/M times less work (typically 40 slots for 12 real agents), and
  channels-last lets 1x1 / temporal convs run as single GEMMs (2-3x faster than Conv1d
  with T = 6 on CPU).

Graph operation (paper eq. 4): ``f_graph = Σ_k (G_fixed_k + G_train_k) f_k`` where ``f_k``
is the k-th slice of a 1x1 conv to K*C channels (the ST-GCN / authors' way: each hop gets
its own feature mixing). We follow the paper's *sum* with ``G_train`` initialised to zeros,
so an untrained model is exactly the fixed-graph model and the trainable graph is a learned
correction that may also add edges. The authors' code instead multiplies the fixed graph
elementwise by a ones-initialised "edge importance", which can only reweight existing
edges. Aggregation convention: ``out[w] = Σ_v G[v, w] f[v]`` (as in the authors' einsum),
so the ``column`` normalisation of ``grip_lightning.data.graph`` is a mean over neighbours;
the paper's normalisation is symmetric, where the convention does not matter.

Seq2Seq ensemble. The ``num_seq2seq`` nets keep their own ``nn.GRU`` / ``nn.LSTM`` modules
(standard parameters and state dicts), but are *run* together by ``fused_seq2seq``: their
weights are stacked and every gate op covers all nets at once (batched matmuls). That is
the same function as running them one by one (``Seq2Seq.forward``, kept as the reference
and tested against), at a fraction of the per-op overhead that dominates small RNNs on CPU.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from grip_lightning.models.fast import block as fused_block, native

InputMode = Literal["velocity", "position"]
RnnKind = Literal["gru", "lstm"]


def build_features(
    hist_pos: Tensor,
    hist_valid: Tensor,
    input: InputMode = "velocity",
    position_scale: float = 100.0,
) -> Tensor:
    """Model input features (B, N, Th, 3): two motion channels + the validity mask.

    ``velocity`` (GRIP++): displacement p[t] - p[t-1], 0 at the first step and wherever
    either end is invalid (so a missing step never looks like a jump to the origin).
    ``position`` (GRIP): p / position_scale, 0 where invalid. The mask channel lets the
    network tell "standing still" from "not observed".
    """
    mask = hist_valid.to(hist_pos.dtype).unsqueeze(-1)
    if input == "velocity":
        both = (hist_valid[:, :, 1:] & hist_valid[:, :, :-1]).to(hist_pos.dtype).unsqueeze(-1)
        disp = (hist_pos[:, :, 1:] - hist_pos[:, :, :-1]) * both
        motion = torch.cat([torch.zeros_like(hist_pos[:, :, :1]), disp], dim=2)
    elif input == "position":
        motion = hist_pos * mask / position_scale
    else:
        raise ValueError(f"input must be 'velocity' or 'position', got {input!r}")
    return torch.cat([motion, mask], dim=-1)


def last_observed_position(hist_pos: Tensor, hist_valid: Tensor) -> Tensor:
    """Position (B, N, 2) at each agent's latest valid history step (0 if never observed).

    Equals ``hist_pos[:, :, -1]`` for every agent present at the last observed step (all
    scored agents); for agents that vanished earlier it is where they were last seen, a
    saner anchor than the zero fill.
    """
    th = hist_valid.shape[-1]
    steps = torch.arange(1, th + 1, device=hist_valid.device)
    last = (hist_valid.long() * steps).argmax(dim=-1)  # latest valid index; 0 if none
    pos = torch.gather(hist_pos, 2, last[:, :, None, None].expand(-1, -1, 1, 2)).squeeze(2)
    return pos * hist_valid.any(dim=-1, keepdim=True).to(pos.dtype)


def _half_keep_bits(n: int) -> Tensor:
    """n fair random bits (uint8 bytes, at least n/8 of them) from torch's generator
    (``manual_seed`` reproduces them), 64 per draw."""
    words = torch.empty((n + 63) // 64, dtype=torch.int64)
    words.random_(-(2**63), 2**63 - 1)  # full 64-bit range: every bit is a fair coin
    return words.view(torch.uint8)


def _half_keep_mask(x: Tensor) -> Tensor:
    """Bernoulli(1/2) keep mask (uint8, shape of ``x``) from one random bit per element.

    numpy unpacks the bits of ``_half_keep_bits`` (most significant bit of each byte
    first; the fused block kernel reads them in the same order). ~10x cheaper than
    ``rand_like`` + compare, which draws and converts one float per element.
    """
    bits = np.unpackbits(_half_keep_bits(x.numel()).numpy(), count=x.numel())
    return torch.from_numpy(bits).view(x.shape)  # CPU only (the caller checks)


class FastDropout(nn.Module):
    """Inverted dropout, same distribution as ``nn.Dropout``.

    The keep mask costs one random bit per element when p = 1/2 (the paper's value),
    else one ``rand_like`` draw; on CPU ``nn.Dropout``'s ``bernoulli_`` is ~3x slower than
    the latter and the mask was a top cost of the training step.
    """

    def __init__(self, p: float = 0.5) -> None:
        super().__init__()
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"dropout probability must be in [0, 1], got {p}")
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        if self.p == 1.0:
            return torch.zeros_like(x)
        if self.p == 0.5 and x.device.type == "cpu":
            keep = _half_keep_mask(x).to(x.dtype)
        else:
            keep = (torch.rand_like(x) >= self.p).to(x.dtype)
        return x * keep.mul_(1.0 / (1.0 - self.p))  # one saved mask, one mul each way

    def extra_repr(self) -> str:
        return f"p={self.p}"


def _shifted_columns(x: Tensor, k: int) -> Tensor:
    """(M, T, C) -> (M, T, k*C): block j holds x[:, t + j - k//2] (0 outside), same padding."""
    t = x.shape[1]
    xp = F.pad(x, (0, 0, k // 2, k // 2))
    return torch.cat([xp[:, j : j + t] for j in range(k)], dim=-1)


class _TemporalConvFn(torch.autograd.Function):
    """Temporal conv as one GEMM on shifted columns, with a hand-written backward.

    The input gradient is the k column blocks of ``grad @ W`` added back at their shifts
    (k strided adds); autograd's route through ``unfold`` / ``cat`` + ``pad`` costs a
    zero-filled buffer per block and was ~5 % of a training step.
    """

    @staticmethod
    def forward(ctx, x: Tensor, w: Tensor, bias: Tensor | None, k: int) -> Tensor:  # type: ignore[override]
        m, t, c = x.shape
        cols = _shifted_columns(x, k).view(m * t, k * c)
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


class TemporalConv(nn.Conv1d):
    """Conv along time with same padding, applied to channels-last input (M, T, C).

    Holds a standard ``nn.Conv1d`` weight (C_out, C_in, k) and init, but runs as one GEMM
    on time-shifted copies of the input laid side by side (block j = step offset j - k//2;
    the weight is permuted to that order).
    """

    def __init__(self, channels: int, kernel_size: int) -> None:
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"temporal_kernel must be odd (same padding), got {kernel_size}")
        super().__init__(channels, channels, kernel_size, padding=kernel_size // 2)

    def forward(self, x: Tensor) -> Tensor:  # (M, T, C) -> (M, T, C)
        k = self.kernel_size[0]
        if k == 1:
            return F.linear(x, self.weight.squeeze(-1), self.bias)
        w = self.weight.permute(0, 2, 1).reshape(self.out_channels, -1)  # (C_out, k*C_in)
        if torch.is_grad_enabled() and (x.requires_grad or w.requires_grad):
            return _TemporalConvFn.apply(x, w, self.bias, k)
        return F.linear(_shifted_columns(x, k), w, self.bias)  # inference / export


class ChannelBatchNorm(nn.BatchNorm1d):
    """BatchNorm over the channel (last) dim of (M, T, C): statistics over real agents x time.

    The 2-D (M*T, C) call is ~3x faster on CPU than BatchNorm1d on (M, C, T) with small T.
    """

    def forward(self, x: Tensor) -> Tensor:
        m, t, c = x.shape  # explicit sizes (not -1): keeps torch.export happy with dynamic M
        return super().forward(x.reshape(m * t, c)).view(m, t, c)


class GraphOperation(nn.Module):
    """``Σ_k (G_fixed_k + G_train_k) W_k f`` on compact node features (M, T, C).

    ``W_k`` is a 1x1 conv (a Linear on channels-last) producing K*C channels. ``G_train``
    (K, max_agents, max_agents) is indexed by agent slot, as in the paper ("same shape as the
    fixed graph"), and sliced to the batch's N.
    """

    def __init__(self, channels: int, k: int, trainable_graph: bool, max_agents: int) -> None:
        super().__init__()
        self.k = k
        self.channels = channels
        self.max_agents = max_agents
        self.conv = nn.Linear(channels, k * channels)
        self.g_train: nn.Parameter | None
        if trainable_graph:
            self.g_train = nn.Parameter(torch.zeros(k, max_agents, max_agents))
        else:
            self.register_parameter("g_train", None)

    def effective_graph(self, adjacency: Tensor, pair_mask: Tensor) -> Tensor:
        """(B, K, N, N) fixed (+ trainable) graph, zero on any row/column of a padded slot."""
        n = adjacency.shape[-1]
        g = adjacency
        if self.g_train is not None:
            g = g + self.g_train[:, :n, :n].unsqueeze(0)
        return g * pair_mask

    def prepare(self, adjacency: Tensor, pair_mask: Tensor) -> Tensor:
        """Effective graph rearranged to (B, N_w, N_v * K) for a single bmm."""
        g = self.effective_graph(adjacency, pair_mask)
        b, k, n, _ = g.shape
        return g.permute(0, 3, 2, 1).reshape(b, n, n * k)

    def forward(self, x: Tensor, graph_t: Tensor, idx: Tensor, b: int, n: int) -> Tensor:
        """x: (M, T, C) compact; graph_t from ``prepare``; idx: (M,) flat real slots."""
        m, t, c = x.shape
        y = self.conv(x).view(m, t, self.k, c).transpose(1, 2).reshape(m, self.k * t * c)
        buf = y.new_zeros(b * n, self.k * t * c).index_copy_(0, idx, y)
        # rows of buf.view(B, N*K, T*C) are ordered (v, k): matches graph_t's columns
        out = torch.bmm(graph_t, buf.view(b, n * self.k, t * c))  # (B, N_w, T*C)
        return out.view(b * n, t, c).index_select(0, idx)


class GraphConvBlock(nn.Module):
    """graph op -> [BN] -> dropout -> temporal conv -> [BN] -> (+ skip) -> ReLU.

    The skip is added before the final ReLU (ResNet / ST-GCN style), so block outputs stay
    non-negative instead of growing with depth.
    """

    def __init__(
        self,
        channels: int,
        k: int,
        temporal_kernel: int,
        dropout: float,
        batchnorm: bool,
        residual: bool,
        trainable_graph: bool,
        max_agents: int,
    ) -> None:
        super().__init__()
        self.graph = GraphOperation(channels, k, trainable_graph, max_agents)
        self.bn_graph: nn.Module = ChannelBatchNorm(channels) if batchnorm else nn.Identity()
        self.dropout = FastDropout(dropout)
        self.temporal = TemporalConv(channels, temporal_kernel)
        self.bn_temporal: nn.Module = ChannelBatchNorm(channels) if batchnorm else nn.Identity()
        self.residual = residual

    def forward(self, x: Tensor, graph_t: Tensor, idx: Tensor, b: int, n: int) -> Tensor:
        y = self.graph(x, graph_t, idx, b, n)
        training = self.bn_graph.training and self.bn_temporal.training and self.dropout.training
        if training and not _tracing() and fused_block.usable(y, self.bn_graph, self.dropout.p):
            return self._fused_tail(x, y)  # (frozen BatchNorm / dropout: the modules)
        y = self.bn_temporal(self.temporal(self.dropout(self.bn_graph(y))))
        if self.residual:
            y = y + x
        return torch.relu(y)

    def _fused_tail(self, x: Tensor, y: Tensor) -> Tensor:
        """The same BN -> dropout -> temporal conv -> BN -> (+ x) -> ReLU in training mode,
        its pointwise passes fused in C (``fused_block``): ~2x fewer passes over memory."""
        m, t, c = y.shape
        k = self.temporal.kernel_size[0]
        bits = _half_keep_bits(y.numel()) if self.dropout.p else None
        cols = fused_block.norm_drop_shift(y, self.bn_graph, bits, k)
        w = self.temporal.weight.permute(0, 2, 1).reshape(c, k * c)  # TemporalConv's order
        u = torch.addmm(self.temporal.bias, cols, w.t())
        res = x.reshape(m * t, c) if self.residual else None
        return fused_block.norm_add_relu(u, self.bn_temporal, res).view(m, t, c)


class Seq2Seq(nn.Module):
    """Encoder RNN over the graph feature, autoregressive decoder RNN + linear head to 2.

    The decoder starts from the last observed motion value (velocity, or normalised position)
    and feeds each output back as the next input. With ``decoder_residual`` each output is
    ``input + delta`` (the net learns the change of velocity, paper B6). ``forward`` is the
    plain reference; ``GripPP`` runs its nets through the equivalent ``fused_seq2seq``.
    """

    def __init__(
        self,
        in_channels: int,
        hidden: int,
        layers: int,
        rnn: RnnKind,
        decoder_residual: bool,
    ) -> None:
        super().__init__()
        cls = nn.GRU if rnn == "gru" else nn.LSTM
        self.encoder = cls(in_channels, hidden, num_layers=layers, batch_first=True)
        self.decoder = cls(2, hidden, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hidden, 2)
        self.decoder_residual = decoder_residual
        self.lstm = rnn == "lstm"

    def forward(self, feat: Tensor, start: Tensor, future: int) -> Tensor:
        """feat: (M, T, C); start: (M, 2) -> (M, future, 2)."""
        _, state = self.encoder(feat)
        prev = start
        outs = []
        for _ in range(future):
            h, state = self.decoder(prev.unsqueeze(1), state)
            out = self.head(h.squeeze(1))
            if self.decoder_residual:
                out = prev + out
            outs.append(out)
            prev = out
        return torch.stack(outs, dim=1)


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


def _tracing() -> bool:
    """Inside torch.jit.trace / torch.export / torch.compile: plain ops only."""
    exporting = getattr(torch.compiler, "is_exporting", lambda: False)()
    return torch.jit.is_tracing() or exporting or torch.compiler.is_compiling()


def _gru_cell(gi: Tensor, gh: Tensor, b_hn: Tensor, h: Tensor, b_i: Tensor | None = None
              ) -> Tensor:
    if _tracing():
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
    if _tracing() or r % 2:
        return torch.bmm(x, w)
    return torch.bmm(x.reshape(2 * s, r // 2, x.shape[-1]), w2).view(s, r, w.shape[-1])


def _stacked_weights(nets: list[Seq2Seq], layers: int, lstm: bool) -> tuple[Any, ...]:
    """Stacked encoder/decoder/head weights of ``nets``; cached while no gradient is tracked.

    Stacking is ~30 small ops per forward: noticeable at batch 1. With gradients enabled the
    stacks must be rebuilt each call (they are part of the autograd graph); without, they
    are reused until any parameter changes (its ``_version``) or moves.
    """
    params = [p for net in nets for p in net.parameters()]
    cacheable = not (torch.is_grad_enabled() or _tracing())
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


def fused_seq2seq(nets: list[Seq2Seq], feat: Tensor, start: Tensor, future: int,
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
    if not _tracing() and m_real % 2:  # an even row count lets every matmul split evenly
        feat = torch.cat([feat, feat.new_zeros(1, *feat.shape[1:])])
        start = torch.cat([start, start.new_zeros(1, 2)])
    m = feat.shape[0]
    rows = [m] * future
    if horizon is not None and not _tracing():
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


class GripPP(nn.Module):
    """GRIP++ trajectory predictor; defaults are the paper's final model.

    GRIP (the predecessor) is ``input="position", batchnorm=False, residual=False,
    num_blocks=10, rnn="lstm", trainable_graph=False, num_seq2seq=1``.

    ``residual`` (skips around GCN blocks) is separate from ``batchnorm`` so the paper's
    ablation steps (B2 adds BatchNorm) can be reproduced one switch at a time. ``hops``
    only fixes K = hops + 1, the number of graph matrices (it sizes the trainable graph);
    the adjacency itself is an input. ``max_agents`` bounds N when the trainable graph is
    on. ``position_scale`` (metres) normalises positions in ``position`` mode. ``history``
    is nominal: any Th works (the convs and RNNs do not depend on it), ``future`` is the
    number of decoded steps. Encoder/decoder hidden size is ``2 * r``.
    """

    def __init__(
        self,
        history: int = 6,
        future: int = 6,
        input: InputMode = "velocity",
        batchnorm: bool = True,
        residual: bool = True,
        rnn: RnnKind = "gru",
        num_blocks: int = 3,
        temporal_kernel: int = 3,
        hidden_channels: int = 64,
        dropout: float = 0.5,
        decoder_residual: bool = True,
        trainable_graph: bool = True,
        num_seq2seq: int = 3,
        r: int = 30,
        rnn_layers: int = 2,
        hops: int = 1,
        max_agents: int = 120,
        position_scale: float = 100.0,
    ) -> None:
        # constructor arguments as plain data: checkpoints rebuild the net from them
        self_args = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        super().__init__()
        self.init_args = self_args
        if input not in ("velocity", "position"):
            raise ValueError(f"input must be 'velocity' or 'position', got {input!r}")
        if rnn not in ("gru", "lstm"):
            raise ValueError(f"rnn must be 'gru' or 'lstm', got {rnn!r}")
        if min(history, future, num_seq2seq, r, rnn_layers) < 1 or num_blocks < 0 or hops < 0:
            raise ValueError("history, future, num_seq2seq, r, rnn_layers must be >= 1")
        if not math.isfinite(position_scale) or position_scale <= 0:
            raise ValueError(f"position_scale must be > 0, got {position_scale}")
        self.history = history
        self.future = future
        self.input = input
        self.position_scale = position_scale
        self.trainable_graph = trainable_graph
        self.max_agents = max_agents
        self.k = hops + 1
        self.lift = nn.Linear(3, hidden_channels)  # the paper's Conv2D (1x1), channels-last
        self.blocks = nn.ModuleList(
            GraphConvBlock(
                hidden_channels,
                self.k,
                temporal_kernel,
                dropout,
                batchnorm,
                residual,
                trainable_graph,
                max_agents,
            )
            for _ in range(num_blocks)
        )
        self.seq2seq = nn.ModuleList(
            Seq2Seq(hidden_channels, 2 * r, rnn_layers, rnn, decoder_residual)
            for _ in range(num_seq2seq)
        )

    def train(self, mode: bool = True) -> GripPP:
        # drop the inference-time stacked-weight cache: optimizers that update weights
        # without bumping their version counter (fused Adam, p.data writes) would leave it stale
        for net in self.seq2seq:
            net.__dict__.pop("_stack_cache", None)
        return super().train(mode)

    def forward(
        self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor, agent_mask: Tensor,
        need: Tensor | None = None,
    ) -> Tensor:
        """Predict future positions.

        hist_pos: (B, N, Th, 2) float32 scene-frame metres, 0 where invalid;
        hist_valid: (B, N, Th) bool; adjacency: (B, K, N, N) normalised fixed graph;
        agent_mask: (B, N) bool real slots. Returns (B, N, Tf, 2) scene-frame metres, 0 in
        padded slots.

        ``need`` (optional; training passes what the loss reads): per agent, the number of
        leading future steps whose prediction is used (int), or a bool for all or none.
        Agents needing none still take part in the graph but skip the decoders and are held
        where last seen; the decoders stop early for agents that need fewer steps (their
        later steps are filler, not a forecast). Decoder rows are independent, so every
        used prediction and every gradient is unchanged.
        """
        b, n, th, _ = hist_pos.shape
        if self.trainable_graph and n > self.max_agents:
            raise ValueError(
                f"scene has {n} agent slots but the trainable graph holds max_agents="
                f"{self.max_agents}; raise max_agents or pad less"
            )
        if adjacency.shape[1] != self.k:
            raise ValueError(f"adjacency has K={adjacency.shape[1]}, model expects {self.k}")
        feats = build_features(hist_pos, hist_valid, self.input, self.position_scale)
        idx = agent_mask.reshape(-1).nonzero().squeeze(1)  # (M,) flat indices of real slots
        m = idx.shape[0]
        if not torch.jit.is_tracing():  # also tells torch.export the data-dependent M is > 0
            torch._check(m > 0, lambda: "GripPP needs at least one real agent in the batch")
        x = feats.reshape(b * n, th, 3).index_select(0, idx)  # (M, Th, 3)
        anchor = last_observed_position(hist_pos, hist_valid).reshape(b * n, 2)
        anchor = anchor.index_select(0, idx)  # (M, 2) metres
        # decoder start: last observed velocity (0 if either end missing) / norm. position
        start = x[:, -1, :2] if self.input == "velocity" else anchor / self.position_scale

        maskf = agent_mask.to(adjacency.dtype)
        pair_mask = (maskf[:, :, None] * maskf[:, None, :]).unsqueeze(1)  # (B, 1, N, N)
        h = self.lift(x)  # (M, Th, C)
        for block in self.blocks:
            h = block(h, block.graph.prepare(adjacency, pair_mask), idx, b, n)

        # Decode only agents present at the last observed step (the scored set). The others
        # have no current position to predict from; they are held where last seen. This
        # skips ~25% of the RNN work, the largest cost of a training step.
        present = hist_valid[:, :, -1]
        horizon = None
        if need is not None:
            steps = need.long() * self.future if need.dtype == torch.bool else need.long()
            present = present & (steps > 0)
        sel = present.reshape(b * n).index_select(0, idx).nonzero().squeeze(1)
        if need is not None:  # rows by steps needed, most first: each decoder step a prefix
            horizon = steps.reshape(b * n).index_select(0, idx).index_select(0, sel)
            horizon, order = horizon.clamp(max=self.future).sort(descending=True, stable=True)
            sel = sel.index_select(0, order)
        pos = anchor.unsqueeze(1).expand(m, self.future, 2)
        # (S, Tf, 2) averaged velocities / normalised positions; S may be 0
        pred = fused_seq2seq(list(self.seq2seq), h.index_select(0, sel),
                             start.index_select(0, sel), self.future, horizon)
        if self.input == "velocity":
            dec = anchor.index_select(0, sel).unsqueeze(1) + pred.cumsum(dim=1)
        else:
            dec = pred * self.position_scale
        pos = pos.index_copy(0, sel, dec)
        out = pos.new_zeros(b * n, self.future * 2).index_copy(0, idx, pos.reshape(m, -1))
        return out.view(b, n, self.future, 2)
