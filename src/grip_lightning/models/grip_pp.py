"""GRIP++ (Li, Ying, Chuah) in plain torch, in the order of the paper's Sec. IV.

1. Input preprocessing (IV-A): per agent, the last Th observed steps as (motion, mask) features:
   velocities for GRIP++, scaled positions for GRIP (``build_features``). Beyond the paper,
   ``canonical_frame`` first turns each scene to its axis of motion (``scene_axis``), or
   with ``frame_sign`` to its main direction of motion (``scene_direction``).
2. Graph (IV-B): the fixed graph is built from the last observed positions in the data
   pipeline (``grip_lightning.data.graph``) and arrives as ``adjacency`` (B, K, N, N).
3. Graph convolutional blocks (IV-B, eq. 4): ``GraphOperation`` computes
   ``Σ_k (G_fixed_k + G_train_k) W_k f``; ``GraphConvBlock`` wraps it with BatchNorm,
   dropout, a temporal convolution, a skip connection and a ReLU.
   Beyond the paper, ``attention_layers`` Transformer layers over each scene's agents
   follow the blocks (``models.agent_attention``), then ``time_attention_layers`` over
   each agent's observed steps (``models.time_attention``).
4. Trajectory prediction (IV-C): ``num_seq2seq`` GRU (or LSTM) encoder-decoders
   (``Seq2Seq``) read the block output; their predictions are averaged; velocities are
   summed back into positions from each agent's last observed position.

Layout. Every per-agent operation (1x1 lift, temporal convs, BatchNorm, RNNs) runs on a
compact channels-last tensor of the M *real* agents of the batch, shape (M, T, C), gathered
once from the padded (B, N) slots. Only the graph operation needs the scene structure: it
scatters the compact features back to (B, N, ...) for one batched matmul and gathers them
again. So padding never reaches a real agent (padded slots carry zero features, the
effective graph is masked on rows and columns, BatchNorm statistics come from real agents
only), and results do not depend on how many padded slots a batch carries.

Trainable graph. We follow the paper's *sum* ``G_fixed + G_train`` with ``G_train``
initialised to zeros, so an untrained model is exactly the fixed-graph model and the
trainable graph is a learned correction that may also add edges. Aggregation convention:
``out[w] = Σ_v G[v, w] f[v]`` (as in the authors' einsum), so the ``column`` normalisation
of ``grip_lightning.data.graph`` is a mean over neighbours; the paper's normalisation is
symmetric, where the convention does not matter. ``docs/model.md`` lists where the
authors' code differs from the paper.

One forward. The modules below are the model as it runs: a block's training-mode
BatchNorm / dropout / shift / skip / ReLU passes are two custom operators
(``grip::norm_drop_shift``, ``grip::norm_add_relu``), the ``num_seq2seq`` nets run as one
stacked ensemble (``Seq2SeqEnsemble``: every matmul serves all nets) whose GRU steps are
``grip::gru_cell``. Which kernel runs is the operators' business
(``grip_lightning.models.fast.ops``: C on CPU float32, torch ops elsewhere), and
``torch.compile`` / ``torch.export`` see them as ops. ``backend="torch"`` runs the same code
with the operators replaced by their plain-torch math (autograd differentiates it): the
reference the equivalence tests compare with. ``Seq2Seq.forward`` is one net on its own
``nn.GRU`` modules: the definition the ensemble is tested against, and what runs in
training with decoder dropout (each net draws its own).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from grip_lightning.data.graph import GraphConfig
from grip_lightning.models.agent_attention import AgentAttention
from grip_lightning.models.config import (
    NetConfig,
    check_at_least,
    check_choice,
    check_positive,
    configured_by,
    setting,
)
from grip_lightning.models.fast import ensemble, native, ops
from grip_lightning.models.fast.block import dropout as bit_dropout
from grip_lightning.models.fast.block import keep_bits, temporal_conv
from grip_lightning.models.time_attention import TimeAttention
from grip_lightning.util.rotation import turn_xy

InputMode = Literal["velocity", "position"]
RnnKind = Literal["gru", "lstm"]
Backend = Literal["auto", "torch"]
DropoutAt = Literal["blocks", "decoder"]
GraphInit = Literal["zeros", "ones"]
AgentFrame = Literal["scene", "decoder", "agent"]

#: metres an agent must travel over its history for ``agent_frame`` to turn to its
#: direction: below it (standing, or position noise), the agent keeps the scene's frame
AGENT_FRAME_MIN_TRAVEL = 1.0


# -- 1. input ---------------------------------------------------------------------------------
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


def context_features(
    hist_valid: Tensor,
    agent_type: Tensor | None = None,
    agent_types: int = 0,
    hist_heading: Tensor | None = None,
    scene_pos: Tensor | None = None,
    agent_size: Tensor | None = None,
) -> Tensor | None:
    """Extra input channels (B, N, Th, C) beyond the paper's three, or None.

    ``hist_heading`` (radians, scene frame): (cos, sin), 0 where unobserved, so the angle's
    wrap-around is no jump. ``agent_type`` with ``agent_types`` > 0: a one-hot of types
    1..agent_types on every observed step (other ids: all zeros), so one net can tell a
    parked car from a standing pedestrian, which velocity alone cannot. ``scene_pos``
    (B, N, Th, 2, already scaled): scene-frame positions, 0 where unobserved, so the graph
    op's neighbour sums carry where the neighbours are, not only how they move.
    ``agent_size`` (B, N, 2 metres): log(1 + length), log(1 + width) on every observed step
    (S2TNet's shape input): a bus from a car, a cyclist from a pedestrian within one type.
    """
    parts = []
    mask = hist_valid.float().unsqueeze(-1)
    if hist_heading is not None:
        parts.append(torch.stack([hist_heading.cos(), hist_heading.sin()], -1).float() * mask)
    if agent_types > 0:
        if agent_type is None:
            raise ValueError("agent_types > 0 needs the agent_type input")
        ids = torch.arange(1, agent_types + 1, device=agent_type.device)
        onehot = (agent_type.unsqueeze(-1) == ids).float()  # (B, N, types)
        parts.append(onehot.unsqueeze(2) * mask)
    if scene_pos is not None:
        parts.append(scene_pos.float() * mask)
    if agent_size is not None:
        parts.append(torch.log1p(agent_size.float().clamp_min(0)).unsqueeze(2) * mask)
    return torch.cat(parts, dim=-1) if parts else None


def _turn(pos: Tensor, angle: float) -> Tensor:
    """Positions (..., 2) turned by ``angle`` radians about the origin."""
    c, s = math.cos(angle), math.sin(angle)
    return torch.stack(turn_xy(pos[..., 0], pos[..., 1], c, s), dim=-1)


def _turn_each(pos: Tensor, angle: Tensor) -> Tensor:
    """Positions (B, ..., 2) of each scene b turned by its own ``angle[b]`` radians."""
    shape = (angle.shape[0],) + (1,) * (pos.dim() - 2)
    c, s = torch.cos(angle).view(shape), torch.sin(angle).view(shape)
    return torch.stack(turn_xy(pos[..., 0], pos[..., 1], c, s), dim=-1)


def scene_axis(hist_pos: Tensor, hist_valid: Tensor) -> Tensor:
    """Each scene's axis of motion (B,), radians in (-pi/2, pi/2]: half the angle of the
    sum of its observed steps squared as complex numbers, Σ (dx + i dy)².

    Squaring doubles each step's angle, so a step and its reverse count alike (an axis,
    defined modulo 180°), weighted by the squared length (fast movers, i.e. the lanes,
    dominate; a standing agent adds nothing). Turning the scene by α turns the axis by α
    (modulo 180°): a scene turned to its axis looks the same however it was turned. 0 for
    a scene in which nothing moves.
    """
    dx, dy = _observed_steps(hist_pos, hist_valid)
    return 0.5 * torch.atan2((2 * dx * dy).sum(1), (dx * dx - dy * dy).sum(1))


def _observed_steps(hist_pos: Tensor, hist_valid: Tensor) -> tuple[Tensor, Tensor]:
    """Each scene's steps between observed positions, (B, N * (Th - 1)) x and y, 0 where
    either end is unobserved."""
    step = (hist_valid[..., 1:] & hist_valid[..., :-1]).to(hist_pos.dtype)
    d = (hist_pos[..., 1:, :] - hist_pos[..., :-1, :]) * step.unsqueeze(-1)
    return d[..., 0].flatten(1), d[..., 1].flatten(1)


def scene_direction(hist_pos: Tensor, hist_valid: Tensor) -> Tensor:
    """Each scene's main direction of motion (B,), radians in (-pi/2, 3pi/2]: its
    ``scene_axis`` turned by a half turn where the observed steps, summed, point against it.

    The axis is defined modulo 180°; the sign of the summed displacement along it (the
    traffic's main direction, weighted by distance travelled) makes it unique modulo 360°:
    turning the scene by α turns the direction by α (modulo 360°), so a scene turned to it
    looks the same however it was turned, with no half-turn left to average over. The axis
    itself where the sum is 0 (nothing moves, or both ways alike).
    """
    dx, dy = _observed_steps(hist_pos, hist_valid)
    axis = 0.5 * torch.atan2((2 * dx * dy).sum(1), (dx * dx - dy * dy).sum(1))  # scene_axis
    along = dx.sum(1) * torch.cos(axis) + dy.sum(1) * torch.sin(axis)
    return axis + math.pi * (along < 0).to(axis.dtype)


def agent_direction(motion: Tensor) -> tuple[Tensor, Tensor]:
    """Each agent's direction of travel as (cos, sin), each (...,), from its velocity
    channels ``motion`` (..., Th, 2): the sum of its observed steps (the history's
    displacement, 0 where a step is unobserved). (1, 0), the frame it is in, where it
    travelled less than ``AGENT_FRAME_MIN_TRAVEL`` metres: a standing agent's direction
    is noise."""
    disp = motion.sum(dim=-2)
    norm = disp.norm(dim=-1)
    moving = norm >= AGENT_FRAME_MIN_TRAVEL
    safe = torch.where(moving, norm, torch.ones_like(norm))
    cos = torch.where(moving, disp[..., 0] / safe, torch.ones_like(norm))
    sin = torch.where(moving, disp[..., 1] / safe, torch.zeros_like(norm))
    return cos, sin


def _mirror(pos: Tensor) -> Tensor:
    """Positions (..., 2) mirrored across the y axis (x -> -x)."""
    return torch.stack([-pos[..., 0], pos[..., 1]], dim=-1)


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


# -- 3. graph convolutional blocks -----------------------------------------------------------
class TemporalConv(nn.Conv1d):
    """Conv along time with same padding (the paper's temporal Conv2D (1 x k)), applied to
    channels-last input (M, T, C)."""

    def __init__(self, channels: int, kernel_size: int) -> None:
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"temporal_kernel must be odd (same padding), got {kernel_size}")
        super().__init__(channels, channels, kernel_size, padding=kernel_size // 2)

    def forward(self, x: Tensor) -> Tensor:  # (M, T, C) -> (M, T, C)
        return super().forward(x.transpose(1, 2)).transpose(1, 2)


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

    def __init__(self, channels: int, k: int, trainable_graph: bool, max_agents: int,
                 graph_init: GraphInit = "zeros") -> None:
        super().__init__()
        if graph_init not in ("zeros", "ones"):
            raise ValueError(f"graph_init must be 'zeros' or 'ones', got {graph_init!r}")
        self.k = k
        self.channels = channels
        self.max_agents = max_agents
        self.conv = nn.Linear(channels, k * channels)
        self.g_train: nn.Parameter | None
        if trainable_graph:  # zeros: the paper's sum starts as the fixed graph; ones: authors'
            init = torch.zeros if graph_init == "zeros" else torch.ones
            self.g_train = nn.Parameter(init(k, max_agents, max_agents))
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
    """graph op -> [BN] -> [ReLU] -> dropout -> temporal conv -> [BN] -> (+ skip) -> ReLU.

    The skip is added before the final ReLU (ResNet / ST-GCN style), so block outputs stay
    non-negative instead of growing with depth. ``relu_after_graph`` adds the authors'
    ReLU between the graph op and the temporal conv (without it the block is one linear
    spatio-temporal map and one nonlinearity, as the paper's text reads).

    In training (BatchNorm on batch statistics, dropout below 1) everything after the graph
    op but the conv's GEMM is two operators, ``ops.norm_drop_shift`` and
    ``ops.norm_add_relu`` (~26 passes over the block's tensors become 8 in C). Otherwise it
    runs op by op; dropout draws the same mask either way (``fast.block.keep_bits``).
    ``ops``: the operators, or their plain math (``GripPP(backend="torch")``).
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
        relu_after_graph: bool = False,
        graph_init: GraphInit = "zeros",
    ) -> None:
        super().__init__()
        if not 0.0 <= dropout <= 1.0:
            raise ValueError(f"dropout probability must be in [0, 1], got {dropout}")
        self.graph = GraphOperation(channels, k, trainable_graph, max_agents, graph_init)
        self.relu_after_graph = relu_after_graph
        self.bn_graph: nn.Module = ChannelBatchNorm(channels) if batchnorm else nn.Identity()
        self.dropout = nn.Dropout(dropout)
        self.temporal = TemporalConv(channels, temporal_kernel)
        self.bn_temporal: nn.Module = ChannelBatchNorm(channels) if batchnorm else nn.Identity()
        self.residual = residual
        self.ops: ops.Ops = ops.operators

    def fuses_tail(self) -> bool:
        """Whether the block's settings let its training-mode tail run as the two fused
        operators (``forward`` also needs training mode and more than one row)."""
        return (all(isinstance(bn, nn.BatchNorm1d) and bn.affine
                    for bn in (self.bn_graph, self.bn_temporal))
                and self.dropout.p < 1.0 and not self.relu_after_graph)

    def forward(self, x: Tensor, graph_t: Tensor, idx: Tensor, b: int, n: int) -> Tensor:
        y = self.graph(x, graph_t, idx, b, n)
        # one row (M = T = 1) is left to BatchNorm, which refuses it in training
        if (self.bn_graph.training and self.bn_temporal.training and self.dropout.training
                and self.fuses_tail() and y.shape[0] * y.shape[1] > 1
                and not torch.is_autocast_enabled(y.device.type)):
            return self._fused_tail(x, y)
        y = self.bn_graph(y)
        if self.relu_after_graph:
            y = torch.relu(y)
        y = bit_dropout(y, self.dropout.p, self.dropout.training)
        reference = self.ops is ops.reference
        y = self.bn_temporal(self.temporal(y) if reference else temporal_conv(self.temporal, y))
        if self.residual:
            y = y + x
        return torch.relu(y)

    def _fused_tail(self, x: Tensor, y: Tensor) -> Tensor:
        """BN -> dropout -> temporal conv -> BN -> (+ x) -> ReLU in training mode: the
        pointwise passes in two operators around the conv's one GEMM."""
        m, t, c = y.shape
        conv, bn1, bn2 = self.temporal, self.bn_graph, self.bn_temporal
        k = conv.kernel_size[0]
        p = self.dropout.p
        bits = keep_bits(y.numel(), p, y.device) if p else None
        # the operator scales what it keeps by 2; 1 / (1 - p) is 2 c_keep, and BatchNorm's
        # affine map before it is linear in (gamma, beta): c_keep goes there (autograd
        # follows)
        c_keep = 0.5 / (1.0 - p) if p else 1.0
        gamma, beta = (bn1.weight, bn1.bias) if c_keep == 1.0 else (bn1.weight * c_keep,
                                                                     bn1.bias * c_keep)
        cols, mean, var = self.ops.norm_drop_shift(y.reshape(m * t, c).contiguous(), gamma,
                                                   beta, bits, k, t, bn1.eps)
        _update_running(bn1, mean, var, m * t)
        w = conv.weight.permute(0, 2, 1).reshape(c, k * c)  # cols' order: block j, channel
        u = torch.addmm(conv.bias, cols, w.t())
        res = x.reshape(m * t, c).contiguous() if self.residual else None
        out, mean, var = self.ops.norm_add_relu(u.contiguous(), bn2.weight, bn2.bias, res,
                                                bn2.eps)
        _update_running(bn2, mean, var, m * t)
        return out.view(m, t, c)


def _decoded_rows(present: Tensor) -> Tensor:
    """The rows to decode. Compiled, there is at least one (``torch._check``): without it
    the graph cannot tell the decoded count from 0, and cumsum's backward guards on it, so
    a compiled training step would not trace (a batch decoding nobody has no loss)."""
    sel = present.nonzero().squeeze(1)
    if torch.compiler.is_compiling():
        torch._check(sel.shape[0] > 0, lambda: "GripPP compiled: no agent to decode")
    return sel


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


# -- 4. trajectory prediction ----------------------------------------------------------------
class Seq2Seq(nn.Module):
    """Encoder RNN over the graph feature, autoregressive decoder RNN + linear head to 2.

    The decoder starts from the last observed motion value (velocity, or normalised position)
    and feeds each output back as the next input. With ``decoder_residual`` each output is
    ``input + delta`` (the net learns the change of velocity, paper B6). ``dropout``: on the
    decoder RNN's output before the linear head (the authors' place for it).
    """

    def __init__(
        self,
        in_channels: int,
        hidden: int,
        layers: int,
        rnn: RnnKind,
        decoder_residual: bool,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        cls = nn.GRU if rnn == "gru" else nn.LSTM
        self.dropout = nn.Dropout(dropout)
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
            out = self.head(self.dropout(h.squeeze(1)))
            if self.decoder_residual:
                out = prev + out
            outs.append(out)
            prev = out
        return torch.stack(outs, dim=1)


def _lstm_cell(gates: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
    """PyTorch's LSTM step (gate order i, f, g, o); ``gates`` include both biases."""
    i, f, g, o = gates.chunk(4, dim=-1)
    c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
    return torch.sigmoid(o) * torch.tanh(c), c


def _bmm(x: Tensor, w: Tensor, w2: Tensor) -> Tensor:
    """``torch.bmm(x, w)`` for x (S, R, In), w (S, In, Out); ``w2`` is w with each net's
    matrix twice.

    With S = 3 nets on 2 threads, the batched GEMM hands one thread two matrices and the
    other one; splitting every net's rows into two halves makes it 6 even pieces (~20 %
    faster, and so is its backward). Needs an even R (the ensemble pads M) and a
    reshape-able x; under compile / export (M symbolic) the plain call.
    """
    s, r, _ = x.shape
    if ops.capturing() or r % 2:
        return torch.bmm(x, w)
    return torch.bmm(x.reshape(2 * s, r // 2, x.shape[-1]), w2).view(s, r, w.shape[-1])


def _step_rows(m: int, future: int, horizon: Tensor | None) -> list[int]:
    """The rows each decoder step runs: all m, or with ``horizon`` (non-increasing) the
    prefix still needed, rounded up to even (for ``_bmm``'s halves). Under compile /
    export (m symbolic) every row runs every step."""
    if horizon is None or ops.capturing():
        return [m] * future
    if horizon.numel() > 1 and bool((horizon[1:] > horizon[:-1]).any()):
        raise ValueError("Seq2SeqEnsemble: horizon must be non-increasing (sort the rows)")
    needed = (horizon[:, None] > torch.arange(future, device=horizon.device)).sum(0)
    return [min(m, k + k % 2) for k in needed.tolist()]


class _StackedRNN:
    """One RNN layer's weights stacked over S nets, in the layout the ensemble's loop needs.

    GRU: ``bias_i`` = b_ih + (b_hr, b_hz, 0) and ``b_hn`` separate (it sits inside r * ...),
    so the recurrent matmul needs no bias. LSTM: ``bias_i`` = b_ih + b_hh.
    """

    def __init__(self, rnns: list[nn.Module], layer: int, lstm: bool, gru_cell: Any) -> None:
        def stacked(name: str) -> Tensor:
            return torch.stack([getattr(r, f"{name}_l{layer}") for r in rnns])

        self.lstm = lstm
        self.gru_cell = gru_cell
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
        return self.gru_cell(gi, gh, self.b_hn, h, b_i), c


class Seq2SeqEnsemble(nn.ModuleList):
    """The ``num_seq2seq`` Seq2Seq nets, run as one stacked ensemble.

    Each net keeps its own ``nn.GRU`` / ``nn.LSTM`` modules (standard parameters, state dict
    keys ``seq2seq.<i>.encoder...``); ``forward`` stacks their weights along a leading net
    dimension S, so every gate op and matmul serves all nets at once (batched matmuls): the
    average of ``net(feat, start, future)`` over the nets (``Seq2Seq.forward``, which the
    tests compare with) at a fraction of the per-op cost that dominates small RNNs on CPU.
    GRU steps are ``ops.gru_cell`` (``grip::gru_cell``). It also stops each row at its
    horizon.
    """

    ops: ops.Ops = ops.operators

    def stacked_weights(self) -> tuple[Any, ...]:
        """Stacked encoder/decoder/head weights; cached while no gradient is tracked.

        Stacking is ~30 small ops per forward: noticeable at batch 1. With gradients enabled
        the stacks are rebuilt each call (they are part of the autograd graph); without,
        they are reused until any parameter changes (its ``_version``) or moves. Under
        compile / export they are part of the graph.
        """
        nets: Sequence[nn.Module] = list(self)
        first = nets[0]
        layers, lstm = first.encoder.num_layers, first.lstm
        params = [p for net in nets for p in net.parameters()]
        cacheable = not (torch.is_grad_enabled() or ops.capturing())
        key = (tuple(id(p) for p in params), tuple(p._version for p in params),
               tuple(p.data_ptr() for p in params), params[0].device, params[0].dtype,
               self.ops is ops.reference) if cacheable else None
        cached = self.__dict__.get("_stack_cache")
        if key is not None and cached is not None and cached[0] == key:
            return cached[1]
        cell = self.ops.gru_cell
        enc = [_StackedRNN([net.encoder for net in nets], k, lstm, cell) for k in range(layers)]
        dec = [_StackedRNN([net.decoder for net in nets], k, lstm, cell) for k in range(layers)]
        head_w = torch.stack([net.head.weight for net in nets]).mT  # (S, H, 2)
        head_b = torch.stack([net.head.bias for net in nets])[:, None]
        out = (enc, dec, head_w, head_b)
        if key is not None:
            self.__dict__["_stack_cache"] = (key, out)
        return out

    def drop_cache(self) -> None:
        """Forget the inference-time stacked weights (``stacked_weights``): optimizers that
        update weights without bumping their version counter (fused Adam, ``p.data``
        writes) would otherwise leave the cache stale."""
        self.__dict__.pop("_stack_cache", None)

    def forward(self, feat: Tensor, start: Tensor, future: int,  # type: ignore[override]
                horizon: Tensor | None = None) -> Tensor:
        """Average of ``net(feat, start, future)`` over the nets, computed for all at once.

        feat: (M, T, C); start: (M, 2) -> (M, future, 2). An odd M gets one zero row
        (dropped from the result) so that ``_bmm`` can split rows evenly. ``horizon`` (M,),
        non-increasing: decode row i for its first horizon[i] steps only (decoder step k
        runs on the prefix of rows still needed); later outputs are 0. Under compile /
        export (M symbolic) every row runs every step.
        """
        nets = list(self)
        if self.ops is ops.operators and not ops.capturing() and ensemble.usable(nets, feat):
            return ensemble.seq2seq_gru(nets, feat, start, future,
                                        _step_rows(feat.shape[0], future, horizon))
        m_real = feat.shape[0]
        if not ops.capturing() and m_real % 2:  # an even row count: matmuls split evenly
            feat = torch.cat([feat, feat.new_zeros(1, *feat.shape[1:])])
            start = torch.cat([start, start.new_zeros(1, 2)])
        weights = self.stacked_weights()  # once: with gradients on, the stacks are rebuilt
        hs, cs = self.encode(feat, weights)
        return self.decode(hs, cs, start, future, horizon, weights)[:m_real]

    def encode(self, feat: Tensor, weights: tuple[Any, ...] | None = None
               ) -> tuple[list[Tensor], list[Tensor]]:
        """The encoders' final states of every net, per RNN layer: (S, M, H) each, hidden
        and (LSTM) cell; for a GRU the cells are the hidden states. ``weights``:
        ``stacked_weights()``, where the caller has them already."""
        s, m = len(self), feat.shape[0]
        lstm, hid = self[0].lstm, self[0].encoder.hidden_size
        enc = (weights or self.stacked_weights())[0]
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
        return hs, cs

    def decode(self, hs: list[Tensor], cs: list[Tensor], start: Tensor, future: int,
               horizon: Tensor | None = None, weights: tuple[Any, ...] | None = None
               ) -> Tensor:
        """The decoders from the states ``encode`` gave (rows M), averaged over the nets:
        (M, future, 2). ``horizon``: as in ``forward``; ``weights``: as in ``encode``."""
        m = start.shape[0]
        rows = _step_rows(m, future, horizon)
        residual = self[0].decoder_residual
        _, dec, head_w, head_b = weights or self.stacked_weights()
        hs, cs = list(hs), list(cs)

        # decoder, autoregressive, all layers per step
        prev = start.unsqueeze(0).expand(len(self), m, 2)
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
        preds += [prev.new_zeros(len(self), m, 2)] * (future - len(preds))
        return torch.stack(preds, dim=2).mean(dim=0)


@dataclass(frozen=True)
class GripPPConfig(NetConfig):
    """GRIP++'s settings; the defaults are the paper's final model.

    GRIP (the predecessor) is ``input="position", batchnorm=False, residual=False,
    num_blocks=10, rnn="lstm", trainable_graph=False, num_seq2seq=1``. Where the authors'
    code differs from the paper, the difference is a setting, off by default
    (``relu_after_graph``, ``dropout_at``, ``input_batchnorm``, ``graph_init``,
    ``heading_input``; docs/model.md); the settings after them go beyond both.
    """

    history: int = setting(6, "observed steps Th (nominal: the convs and RNNs take any Th)")
    future: int = setting(6, "decoded steps Tf")
    input: InputMode = setting(
        "velocity", "velocity (GRIP++) or position (GRIP: positions / position_scale)")
    batchnorm: bool = setting(True, "BatchNorm in each graph-conv block (ablation B2)")
    residual: bool = setting(True, "skip connections around the graph-conv blocks")
    rnn: RnnKind = setting("gru", "gru (GRIP++) or lstm (GRIP) encoder-decoders")
    num_blocks: int = setting(3, "graph-conv blocks")
    temporal_kernel: int = setting(3, "temporal convolution kernel (the authors' code: 5)")
    hidden_channels: int = setting(64, "channels of the blocks")
    dropout: float = setting(0.5, "dropout probability (where: dropout_at)")
    decoder_residual: bool = setting(
        True, "the decoder adds its input to its output (velocity residual)")
    trainable_graph: bool = setting(True, "add a learned G_train (K x max_agents^2) to the "
                                    "fixed graph (the paper's sum, starts at graph_init)")
    num_seq2seq: int = setting(3, "encoder-decoders whose predictions are averaged")
    r: int = setting(30, "encoder / decoder hidden size is 2 * r")
    rnn_layers: int = setting(2, "layers of each encoder / decoder RNN")
    hops: int = setting(GraphConfig.hops, "graph hops: K = hops + 1 matrices (the adjacency "
                        "itself is an input; LightningCLI links it from data.hops)")
    max_agents: int = setting(GraphConfig.max_agents, "agent slots the trainable graph holds "
                              "(LightningCLI links it from data.max_agents)")
    position_scale: float = setting(
        100.0, "metres: positions are divided by it in position mode and for position_input")
    relu_after_graph: bool = setting(False, "the authors': a ReLU after each graph op")
    dropout_at: DropoutAt = setting(
        "blocks", "blocks: after each graph op (the paper); decoder: on the decoder output "
        "before its head (the authors')")
    input_batchnorm: bool = setting(False, "the authors': a BatchNorm over the input channels")
    graph_init: GraphInit = setting(
        "zeros", "G_train starts at zeros (an untrained net is the fixed-graph net) or ones "
        "(the authors')")
    heading_input: bool = setting(
        False, "the authors' heading channel, here as cos/sin turned with the scene")
    agent_types: int = setting(0, "> 0: a one-hot of the agent type (that many classes)")
    size_input: bool = setting(
        False, "also feed each agent's length and width, log(1 + metres) (S2TNet's shape "
        "input; needs the prepared data's length / width columns)")
    position_input: bool = setting(
        False, "also feed scene-frame positions / position_scale (the graph op then sums "
        "where neighbours are; the forecast is no longer translation-equivariant)")
    canonical_frame: bool = setting(
        False, "turn each scene to its axis of motion (scene_axis, modulo 180 degrees) before "
        "the net and the forecast back after it, in training and eval")
    frame_sign: bool = setting(
        False, "with canonical_frame: turn to the scene's main direction of motion "
        "(scene_direction, modulo 360 degrees), so every scene's traffic runs to +x; a net "
        "trained so never sees the half turn (use eval_rotations 1)")
    attention_layers: int = setting(
        0, "> 0: that many Transformer layers over each scene's agents after the graph-conv "
        "blocks, with a learned bias from relative positions (models.agent_attention; "
        "S2TNet's idea beside the graph op)")
    time_attention_layers: int = setting(
        0, "> 0: that many Transformer layers over each agent's observed steps, after the "
        "agent attention layers, with a learned bias from the time offset "
        "(models.time_attention; S2TNet's temporal Transformer beside the temporal convs)")
    decoder_attention_layers: int = setting(
        0, "> 0: that many Transformer layers over each scene's agents on the encoders' final "
        "states (every RNN layer's, side by side), before the decoders start from them: the "
        "agents' summaries of their histories see each other (models.agent_attention; GRU "
        "or LSTM hidden states; not with dropout_at: decoder). Each starts as the identity "
        "(its output weights 0)")
    attention_dropout: float = setting(
        0.0, "dropout on each attention layer's two residual branches (its attention's and "
        "its feed-forward net's output), in training only")
    attention_heads: int = setting(4, "heads of each attention layer, over agents and over "
                                   "time (divides hidden_channels, and 2r x rnn_layers for "
                                   "decoder_attention_layers)")
    agent_frame: AgentFrame = setting(
        "scene", "scene: every agent's velocities in the scene's frame; decoder: the "
        "decoder's in each agent's own (its direction of travel over the history), the "
        "forecast turned back; agent: the encoder's velocity channels too, with the "
        "direction as (cos, sin) input channels (velocity input only)")
    eval_rotations: int = setting(
        1, "k > 1: in eval, average the forecast over the scene turned by 360/k degrees "
        "times 0..k-1, each turned back (cancels part of the net's rotation error)")
    eval_mirror: bool = setting(
        False, "in eval, also average over each turn's mirror (x -> -x), mirrored back (for "
        "nets trained with data.mirror_p)")
    backend: Backend = setting(
        "auto", "auto: the grip:: operators (C kernels where they apply); torch: their "
        "plain-torch math (the reference; exports to plain ops); changes no parameter")

    def __post_init__(self) -> None:
        check_choice(self, "input", ("velocity", "position"))
        check_choice(self, "rnn", ("gru", "lstm"))
        check_choice(self, "backend", ("auto", "torch"))
        check_choice(self, "dropout_at", ("blocks", "decoder"))
        check_choice(self, "graph_init", ("zeros", "ones"))
        check_choice(self, "agent_frame", ("scene", "decoder", "agent"))
        check_at_least(self, 1, "history", "future", "num_seq2seq", "r", "rnn_layers",
                       "temporal_kernel", "hidden_channels", "eval_rotations", "max_agents")
        check_at_least(self, 0, "num_blocks", "hops", "agent_types", "attention_layers",
                       "time_attention_layers", "decoder_attention_layers")
        check_at_least(self, 1, "attention_heads")
        if (self.attention_layers or self.time_attention_layers) and \
                self.hidden_channels % self.attention_heads:
            raise ValueError(f"attention_heads ({self.attention_heads}) must divide "
                             f"hidden_channels ({self.hidden_channels})")
        if self.decoder_attention_layers:
            if (2 * self.r * self.rnn_layers) % self.attention_heads:
                raise ValueError(f"attention_heads ({self.attention_heads}) must divide the "
                                 f"encoder states' width 2r x rnn_layers "
                                 f"({2 * self.r * self.rnn_layers})")
            if self.dropout_at == "decoder" and self.dropout > 0:
                raise ValueError("decoder_attention_layers does not run the net-by-net "
                                 "decoders of dropout_at: decoder")
        for name in ("dropout", "attention_dropout"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        check_positive(self, "position_scale")
        if self.frame_sign and not self.canonical_frame:
            raise ValueError("frame_sign signs the canonical frame's axis: it needs "
                             "canonical_frame: true")
        if self.agent_frame != "scene" and self.input != "velocity":
            raise ValueError(f"agent_frame {self.agent_frame!r} turns velocities: it needs "
                             "input: velocity")
        if self.agent_frame == "agent" and self.heading_input:
            raise ValueError("agent_frame 'agent' does not turn the heading channels: use "
                             "heading_input: false or agent_frame 'scene' / 'decoder'")

    @property
    def k(self) -> int:
        """Graph matrices the net reads (A_0 = self, A_1 .. A_hops)."""
        return self.hops + 1

    @property
    def in_channels(self) -> int:
        """Input channels per agent and step: motion (2) + mask, then the optional ones."""
        return (3 + 2 * self.heading_input + self.agent_types + 2 * self.position_input
                + 2 * self.size_input + 2 * (self.agent_frame == "agent"))


@configured_by(GripPPConfig)
class GripPP(nn.Module):
    """GRIP++ trajectory predictor (Li, Ying, Chuah), built from a :class:`GripPPConfig`.

    ``GripPP()`` is the paper's final model, ``GripPP(r=60)`` or ``GripPP(config, r=60)``
    one setting changed; ``net.config`` is what it was built from.
    """

    def __init__(self, config: GripPPConfig | None = None, /, **settings: Any) -> None:
        super().__init__()
        cfg = self.config = GripPPConfig.build(config, **settings)
        # the settings as plain data: checkpoints rebuild the net from them
        self.init_args = cfg.as_dict()
        self.eval_rotations = cfg.eval_rotations
        self.eval_mirror = bool(cfg.eval_mirror)
        self.backend = cfg.backend
        self.history = cfg.history
        self.future = cfg.future
        self.input = cfg.input
        self.position_scale = cfg.position_scale
        self.trainable_graph = cfg.trainable_graph
        self.max_agents = cfg.max_agents
        self.k = cfg.k
        self.agent_types = cfg.agent_types
        self.heading_input = cfg.heading_input
        self.position_input = bool(cfg.position_input)
        self.canonical_frame = bool(cfg.canonical_frame)
        self.frame_sign = bool(cfg.frame_sign)
        self.agent_frame = cfg.agent_frame
        # the batch fields forward() reads beyond the shared four (callers pass them by name)
        self.size_input = bool(cfg.size_input)
        self.extra_inputs: tuple[str, ...] = (("hist_heading",) if cfg.heading_input else ()) + (
            ("agent_type",) if cfg.agent_types else ()) + (
            ("agent_size",) if cfg.size_input else ())
        self.in_channels = cfg.in_channels
        self.input_bn: nn.Module = (ChannelBatchNorm(self.in_channels) if cfg.input_batchnorm
                                    else nn.Identity())
        self.lift = nn.Linear(self.in_channels, cfg.hidden_channels)  # the paper's 1x1 Conv2D
        block_p, decoder_p = (cfg.dropout, 0.0) if cfg.dropout_at == "blocks" else (
            0.0, cfg.dropout)
        self.blocks = nn.ModuleList(
            GraphConvBlock(
                cfg.hidden_channels,
                self.k,
                cfg.temporal_kernel,
                block_p,
                cfg.batchnorm,
                cfg.residual,
                cfg.trainable_graph,
                cfg.max_agents,
                cfg.relu_after_graph,
                cfg.graph_init,
            )
            for _ in range(cfg.num_blocks)
        )
        heads, att_p = cfg.attention_heads, cfg.attention_dropout
        self.attention = nn.ModuleList(
            AgentAttention(cfg.hidden_channels, heads, dropout=att_p)
            for _ in range(cfg.attention_layers))
        self.time_attention = nn.ModuleList(
            TimeAttention(cfg.hidden_channels, heads, dropout=att_p)
            for _ in range(cfg.time_attention_layers))
        self.decoder_attention = nn.ModuleList(
            AgentAttention(2 * cfg.r * cfg.rnn_layers, heads, dropout=att_p)
            for _ in range(cfg.decoder_attention_layers))
        with torch.no_grad():  # each starts as the identity: the decoders get the states as
            for layer in self.decoder_attention:  # the encoders left them until it learns
                for lin in (layer.out, layer.ffn[2]):
                    lin.weight.zero_()
                    lin.bias.zero_()
        self.seq2seq = Seq2SeqEnsemble(
            Seq2Seq(cfg.hidden_channels, 2 * cfg.r, cfg.rnn_layers, cfg.rnn,
                    cfg.decoder_residual, decoder_p)
            for _ in range(cfg.num_seq2seq)
        )
        # the operators, or their plain math for the reference (the one place that picks)
        fused = ops.operators if cfg.backend == "auto" else ops.reference
        for block in self.blocks:
            block.ops = fused
        for layer in (*self.attention, *self.decoder_attention):
            layer.ops = fused
        self.seq2seq.ops = fused

    def for_inference(self) -> Any:
        """The one-scene forecast path of this net as its weights are now
        (``models.fast.lean.LeanGripPP``: BatchNorm folded, the ensemble's GRU weights
        stacked, once, on the operators' C kernels), or None where it does not cover this
        net (its allow-list, ``LeanGripPP.covers``): a setting it does not know, training
        mode, another dtype or device. Its ``current(net)`` tells when to ask again."""
        from grip_lightning.models.fast.lean import LeanGripPP  # it builds on this module

        return LeanGripPP(self) if LeanGripPP.covers(self) else None

    def train(self, mode: bool = True) -> GripPP:
        self.seq2seq.drop_cache()  # the ensemble's inference-time weight stacks
        return super().train(mode)

    def forward(
        self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor, agent_mask: Tensor,
        need: Tensor | None = None, hist_heading: Tensor | None = None,
        agent_type: Tensor | None = None, agent_size: Tensor | None = None,
    ) -> Tensor:
        """Predict future positions.

        hist_pos: (B, N, Th, 2) float32 scene-frame metres, 0 where invalid;
        hist_valid: (B, N, Th) bool; adjacency: (B, K, N, N) normalised fixed graph;
        agent_mask: (B, N) bool real slots. Returns (B, N, Tf, 2) scene-frame metres, 0 in
        padded slots.

        ``need`` (optional; training passes what the loss reads): per agent, the number of
        leading future steps whose prediction is used (int), or a bool for all or none. The
        decoders then skip agents needing none (they are held where last seen) and stop
        early for agents needing fewer steps (their later steps are filler, not a
        forecast). Decoder rows are independent, so every used prediction and every
        gradient is the same as without it. ``hist_heading`` (B, N, Th), ``agent_type``
        (B, N) and ``agent_size`` (B, N, 2): read when ``heading_input`` / ``agent_types`` /
        ``size_input`` ask for them (a size does not turn with the scene).
        """
        if self.canonical_frame:  # turn each scene to its axis, the forecast back from it
            axis = self.frame_angle(hist_pos, hist_valid)
            valid = hist_valid.unsqueeze(-1).to(hist_pos.dtype)
            heading = None if hist_heading is None else (hist_heading - axis.view(-1, 1, 1)
                                                         ) * hist_valid
            out = self._over_turns(_turn_each(hist_pos, -axis) * valid, hist_valid,
                                   adjacency, agent_mask, need, heading, agent_type,
                                   agent_size)
            return _turn_each(out, axis)
        return self._over_turns(hist_pos, hist_valid, adjacency, agent_mask, need,
                                hist_heading, agent_type, agent_size)

    def frame_angle(self, hist_pos: Tensor, hist_valid: Tensor) -> Tensor:
        """The angle (B,) ``canonical_frame`` turns each scene by minus: its axis of motion,
        or with ``frame_sign`` its main direction of motion."""
        return (scene_direction if self.frame_sign else scene_axis)(hist_pos, hist_valid)

    def _over_turns(
        self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor, agent_mask: Tensor,
        need: Tensor | None, hist_heading: Tensor | None, agent_type: Tensor | None,
        agent_size: Tensor | None = None,
    ) -> Tensor:
        """``forward`` in the scene's frame: one pass in training, the average over the
        eval-time turns (and mirrors) in eval."""
        k = 1 if self.training else self.eval_rotations
        mirrors = (False, True) if self.eval_mirror and not self.training else (False,)
        if k == 1 and len(mirrors) == 1:
            return self._predict(hist_pos, hist_valid, adjacency, agent_mask, need,
                                 hist_heading, agent_type, agent_size)
        out = 0
        valid = hist_valid.unsqueeze(-1).to(hist_pos.dtype)
        for j in range(k):  # distances do not change: the adjacency holds for every turn
            angle = 2 * math.pi * j / k
            turned = _turn(hist_pos, angle) * valid
            heading = None if hist_heading is None else (hist_heading + angle) * hist_valid
            for mirror in mirrors:  # a mirror keeps distances too
                pos, head = turned, heading
                if mirror:
                    pos = _mirror(turned)
                    head = None if heading is None else (math.pi - heading) * hist_valid
                pred = self._predict(pos, hist_valid, adjacency, agent_mask, need, head,
                                     agent_type, agent_size)
                out = out + _turn(_mirror(pred) if mirror else pred, -angle)
        return out / (k * len(mirrors))

    def _predict(
        self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor, agent_mask: Tensor,
        need: Tensor | None, hist_heading: Tensor | None, agent_type: Tensor | None,
        agent_size: Tensor | None = None,
    ) -> Tensor:
        """One forward pass (``forward`` without the eval-time rotations)."""
        b, n, th, _ = hist_pos.shape
        if self.trainable_graph and n > self.max_agents:
            raise ValueError(
                f"scene has {n} agent slots but the trainable graph holds max_agents="
                f"{self.max_agents}; raise max_agents or pad less"
            )
        if adjacency.shape[1] != self.k:
            raise ValueError(f"adjacency has K={adjacency.shape[1]}, model expects {self.k}")
        feats = build_features(hist_pos, hist_valid, self.input, self.position_scale)
        if self.heading_input and hist_heading is None:
            raise ValueError("heading_input is on: forward needs hist_heading")
        if self.size_input and agent_size is None:
            raise ValueError("size_input is on: forward needs agent_size")
        extra = context_features(
            hist_valid, agent_type, self.agent_types,
            hist_heading if self.heading_input else None,
            hist_pos / self.position_scale if self.position_input else None,
            agent_size if self.size_input else None)
        if extra is not None:
            feats = torch.cat([feats, extra.to(feats.dtype)], dim=-1)
        turn = None
        if self.agent_frame != "scene":  # each agent's direction of travel, (B, N) each
            turn = agent_direction(feats[..., :2])
            if self.agent_frame == "agent":  # its velocities in its own frame, + (cos, sin)
                c, s = (t[:, :, None] for t in turn)  # turned by minus the direction
                vx, vy = turn_xy(feats[..., 0], feats[..., 1], c, -s)
                mask = hist_valid.to(feats.dtype).unsqueeze(-1)
                direction = torch.stack(turn, -1).unsqueeze(2).to(feats.dtype) * mask
                feats = torch.cat([torch.stack([vx, vy], -1), feats[..., 2:], direction], -1)
        idx = agent_mask.reshape(-1).nonzero().squeeze(1)  # (M,) flat indices of real slots
        m = idx.shape[0]
        if not torch.jit.is_tracing():  # also tells torch.export the data-dependent M is > 0
            torch._check(m > 0, lambda: "GripPP needs at least one real agent in the batch")
        x = feats.reshape(b * n, th, self.in_channels).index_select(0, idx)  # (M, Th, C_in)
        anchor = last_observed_position(hist_pos, hist_valid).reshape(b * n, 2)
        anchor = anchor.index_select(0, idx)  # (M, 2) metres
        # decoder start: last observed velocity (0 if either end missing) / norm. position
        start = x[:, -1, :2] if self.input == "velocity" else anchor / self.position_scale
        if turn is not None:  # (M,) cos, sin of each real agent's direction
            turn = tuple(t.reshape(b * n).index_select(0, idx) for t in turn)
            if self.agent_frame == "decoder":  # the encoder's stay in the scene frame
                start = torch.stack(turn_xy(start[:, 0], start[:, 1], turn[0], -turn[1]), -1)

        maskf = agent_mask.to(adjacency.dtype)
        pair_mask = (maskf[:, :, None] * maskf[:, None, :]).unsqueeze(1)  # (B, 1, N, N)
        h = self.lift(self.input_bn(x))  # (M, Th, C): the paper's 1x1 Conv2D, channels-last
        for block in self.blocks:
            h = block(h, block.graph.prepare(adjacency, pair_mask), idx, b, n)
        for layer in self.attention:
            h = layer(h, anchor, hist_valid, agent_mask, idx)
        if len(self.time_attention):
            seen = hist_valid.reshape(b * n, th).index_select(0, idx)  # (M, Th)
            for layer in self.time_attention:
                h = layer(h, seen)

        # Decode only agents present at the last observed step (the scored set). The others
        # have no current position to predict from; they are held where last seen.
        present = hist_valid[:, :, -1].reshape(b * n).index_select(0, idx)
        if len(self.decoder_attention):
            sel, pred = self._decode_mixed(h, start, present, idx, need, anchor, agent_mask)
        elif not self._decoder_dropout_active():
            sel, pred = self._decode(h, start, present, idx, need)
        else:  # decoder dropout in training: each net on its own, drawing its own
            sel = _decoded_rows(present)
            feat_s, start_s = h.index_select(0, sel), start.index_select(0, sel)
            # (S, Tf, 2) velocities / normalised positions, averaged over the nets
            pred = torch.stack([net(feat_s, start_s, self.future) for net in self.seq2seq])
            pred = pred.mean(dim=0)
        if turn is not None:  # the decoded velocities back from each agent's frame
            c, s = (t.index_select(0, sel)[:, None].to(pred.dtype) for t in turn)
            pred = torch.stack(turn_xy(pred[..., 0], pred[..., 1], c, s), -1)
        pos = anchor.unsqueeze(1).expand(m, self.future, 2)
        if self.input == "velocity":
            dec = anchor.index_select(0, sel).unsqueeze(1) + pred.cumsum(dim=1)
        else:
            dec = pred * self.position_scale
        # under autocast (``Predictor.precision``) ``pred`` may be half: the positions stay
        # in the anchor's float32 (CUDA's autocast has no promoting index_copy)
        pos = pos.index_copy(0, sel, dec.to(pos.dtype))
        out = pos.new_zeros(b * n, self.future * 2).index_copy(0, idx, pos.reshape(m, -1))
        return out.view(b, n, self.future, 2)

    def _decoder_dropout_active(self) -> bool:
        """Decoder dropout in training: the stacked ensemble does not draw it, so the
        decoders then run net by net (``Seq2Seq.forward``, same parameters)."""
        net = self.seq2seq[0] if len(self.seq2seq) else None
        return net is not None and net.dropout.p > 0 and net.dropout.training

    def execution_path(self) -> str:
        """Which code runs this model's training step (``grip bench`` prints it)."""
        if self.backend == "torch":
            return "reference: plain torch ops (no grip:: operators)"
        kernels = "C kernels" if native.library() is not None else "torch fallbacks"
        block = self.blocks[0] if len(self.blocks) else None
        if block is None:
            blocks = "no blocks"
        elif not block.fuses_tail():
            blocks = "blocks: op by op"
        else:
            blocks = f"blocks: grip:: operators ({kernels})"
        net = self.seq2seq[0]
        fused = ensemble.usable(list(self.seq2seq), next(net.parameters()).new_empty(1))
        seq = "seq2seq: net by net (decoder dropout)" if net.dropout.p > 0 else \
            "seq2seq: grip::seq2seq_gru (the ensemble in one C call each way)" if fused else \
            f"seq2seq: stacked ensemble, grip::gru_cell ({kernels})" if not net.lstm else \
            "seq2seq: stacked ensemble (LSTM, torch ops)"
        return f"{blocks}, {seq}"

    def _decoded(self, present: Tensor, idx: Tensor, need: Tensor | None
                 ) -> tuple[Tensor, Tensor | None]:
        """The rows to decode and their horizons: only rows with ``need`` > 0, sorted by
        steps needed (most first) so every decoder step runs on a prefix of the rows."""
        horizon = None
        if need is not None:
            steps = need.long() * self.future if need.dtype == torch.bool else need.long()
            steps = steps.reshape(-1).index_select(0, idx)
            present = present & (steps > 0)
        sel = _decoded_rows(present)
        if need is not None:
            horizon = steps.index_select(0, sel)
            horizon, order = horizon.clamp(max=self.future).sort(descending=True, stable=True)
            sel = sel.index_select(0, order)
        return sel, horizon

    def _decode(self, h: Tensor, start: Tensor, present: Tensor, idx: Tensor,
                need: Tensor | None) -> tuple[Tensor, Tensor]:
        """The rows to decode (``_decoded``) and their averaged predictions."""
        sel, horizon = self._decoded(present, idx, need)
        pred = self.seq2seq(h.index_select(0, sel), start.index_select(0, sel), self.future,
                            horizon)
        return sel, pred

    def _decode_mixed(self, h: Tensor, start: Tensor, present: Tensor, idx: Tensor,
                      need: Tensor | None, anchor: Tensor, agent_mask: Tensor
                      ) -> tuple[Tensor, Tensor]:
        """``_decode`` with ``decoder_attention``: every real agent encoded (also those not
        decoded: they are part of the scene), its RNN layers' final states side by side
        attended over its scene's agents, each net's states as one step of the layer (so
        the nets stay apart), then the decoded rows' states split back and decoded."""
        weights = self.seq2seq.stacked_weights()
        hs, cs = self.seq2seq.encode(h, weights)  # per RNN layer (S, M, H)
        s, hid = hs[0].shape[0], hs[0].shape[2]
        x = torch.cat(hs, dim=-1).transpose(0, 1)  # (M, S, L*H): the nets as "steps"
        every = agent_mask[:, :, None].expand(*agent_mask.shape, s)  # each a key at each
        for layer in self.decoder_attention:
            x = layer(x, anchor, every, agent_mask, idx)
        sel, horizon = self._decoded(present, idx, need)
        mixed = x.transpose(0, 1).index_select(1, sel).split(hid, dim=-1)
        cells = [c.index_select(1, sel) for c in cs] if self.seq2seq[0].lstm else list(mixed)
        return sel, self.seq2seq.decode(list(mixed), cells, start.index_select(0, sel),
                                        self.future, horizon, weights)
