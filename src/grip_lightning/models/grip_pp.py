"""GRIP++ (Li, Ying, Chuah) in plain torch, in the order of the paper's Sec. IV.

1. Input preprocessing (IV-A): per agent, the last Th observed steps as (motion, mask) features:
   velocities for GRIP++, scaled positions for GRIP (``build_features``). Beyond the paper,
   ``canonical_frame`` first turns each scene to its axis of motion (``scene_axis``).
2. Graph (IV-B): the fixed graph is built from the last observed positions in the data
   pipeline (``grip_lightning.data.graph``) and arrives as ``adjacency`` (B, K, N, N).
3. Graph convolutional blocks (IV-B, eq. 4): ``GraphOperation`` computes
   ``Σ_k (G_fixed_k + G_train_k) W_k f``; ``GraphConvBlock`` wraps it with BatchNorm,
   dropout, a temporal convolution, a skip connection and a ReLU.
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

Backend. This file is the reference: ``GripPP(backend="torch")`` runs exactly the code
below. ``backend="auto"`` (the default) runs the same modules and parameters through
``grip_lightning.models.fast`` (fused CPU kernels, the stacked Seq2Seq ensemble), which
computes the same function faster; the equivalence tests are the contract between the two.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor, nn

from grip_lightning.models import fast

InputMode = Literal["velocity", "position"]
RnnKind = Literal["gru", "lstm"]
Backend = Literal["auto", "torch"]
DropoutAt = Literal["blocks", "decoder"]
GraphInit = Literal["zeros", "ones"]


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
) -> Tensor | None:
    """Extra input channels (B, N, Th, C) beyond the paper's three, or None.

    ``hist_heading`` (radians, scene frame): (cos, sin), 0 where unobserved, so the angle's
    wrap-around is no jump. ``agent_type`` with ``agent_types`` > 0: a one-hot of types
    1..agent_types on every observed step (other ids: all zeros), so one net can tell a
    parked car from a standing pedestrian, which velocity alone cannot. ``scene_pos``
    (B, N, Th, 2, already scaled): scene-frame positions, 0 where unobserved, so the graph
    op's neighbour sums carry where the neighbours are, not only how they move.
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
    return torch.cat(parts, dim=-1) if parts else None


def _turn(pos: Tensor, angle: float) -> Tensor:
    """Positions (..., 2) turned by ``angle`` radians about the origin."""
    c, s = math.cos(angle), math.sin(angle)
    x, y = pos[..., 0], pos[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], dim=-1)


def _turn_each(pos: Tensor, angle: Tensor) -> Tensor:
    """Positions (B, ..., 2) of each scene b turned by its own ``angle[b]`` radians."""
    shape = (angle.shape[0],) + (1,) * (pos.dim() - 2)
    c, s = torch.cos(angle).view(shape), torch.sin(angle).view(shape)
    x, y = pos[..., 0], pos[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], dim=-1)


def scene_axis(hist_pos: Tensor, hist_valid: Tensor) -> Tensor:
    """Each scene's axis of motion (B,), radians in (-pi/2, pi/2]: half the angle of the
    sum of its observed steps squared as complex numbers, Σ (dx + i dy)².

    Squaring doubles each step's angle, so a step and its reverse count alike (an axis,
    defined modulo 180°), weighted by the squared length (fast movers, i.e. the lanes,
    dominate; a standing agent adds nothing). Turning the scene by α turns the axis by α
    (modulo 180°): a scene turned to its axis looks the same however it was turned. 0 for
    a scene in which nothing moves.
    """
    step = (hist_valid[..., 1:] & hist_valid[..., :-1]).to(hist_pos.dtype)
    d = (hist_pos[..., 1:, :] - hist_pos[..., :-1, :]) * step.unsqueeze(-1)
    dx, dy = d[..., 0].flatten(1), d[..., 1].flatten(1)
    return 0.5 * torch.atan2((2 * dx * dy).sum(1), (dx * dx - dy * dy).sum(1))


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

    def forward(self, x: Tensor, graph_t: Tensor, idx: Tensor, b: int, n: int) -> Tensor:
        y = self.bn_graph(self.graph(x, graph_t, idx, b, n))
        if self.relu_after_graph:
            y = torch.relu(y)
        y = self.bn_temporal(self.temporal(self.dropout(y)))
        if self.residual:
            y = y + x
        return torch.relu(y)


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


class GripPP(nn.Module):
    """GRIP++ trajectory predictor; defaults are the paper's final model.

    GRIP (the predecessor) is ``input="position", batchnorm=False, residual=False,
    num_blocks=10, rnn="lstm", trainable_graph=False, num_seq2seq=1``.

    ``residual`` (skips around GCN blocks) is separate from ``batchnorm`` so the paper's
    ablation steps (B2 adds BatchNorm) can be reproduced one switch at a time. ``hops``
    only fixes K = hops + 1, the number of graph matrices (it sizes the trainable graph);
    the adjacency itself is an input. ``max_agents`` bounds N when the trainable graph is
    on. ``position_scale`` (metres) normalises positions in ``position`` mode and for
    ``position_input``. ``history`` is nominal: any Th works (the convs and RNNs do not
    depend on it), ``future`` is the number of decoded steps. Encoder/decoder hidden size
    is ``2 * r``.

    The authors' code differs from the paper in places (docs/model.md); each is a switch,
    off by default: ``relu_after_graph`` (a ReLU inside each block), ``dropout_at``
    (``blocks``: after each graph op, the paper; ``decoder``: on the decoder output before
    its head, the authors'), ``input_batchnorm`` (a BatchNorm over the input channels) and
    ``graph_init`` (``G_train`` starting at ``zeros``, or ``ones`` as theirs), and
    ``heading_input`` (their heading channel, here as cos/sin turned with the scene). Beyond
    both: ``agent_types`` > 0 feeds a one-hot of the agent type; ``position_input`` feeds
    the scene-frame positions / ``position_scale`` beside the velocities (the graph op then
    sums where the neighbours are, not only how they move; the forecast is no longer
    translation-equivariant); ``eval_rotations`` = k > 1 averages the prediction (in eval
    mode only) over the scene turned by 360°/k · 0..k-1 and each forecast turned back: the
    net is not exactly rotation-equivariant, and averaging over turns cancels part of its
    error; ``canonical_frame`` turns each scene to its axis of motion (``scene_axis``)
    before the net and the forecast back after it, in training and eval, so the net sees
    every scene in one of two orientations (the axis is defined modulo 180°: the rotation
    augmentation then draws which one, ``eval_rotations: 2`` averages the two) and its
    forecast is rotation-equivariant by construction; ``eval_mirror`` also averages over
    the mirrored scene (x -> -x) of each turn, forecast mirrored back (for nets trained
    with the mirror augmentation, ``data.mirror_p``). ``backend``: ``auto`` runs the
    modules through ``grip_lightning.models.fast`` (same function, faster), ``torch`` runs
    this file's plain code; it changes no parameter.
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
        relu_after_graph: bool = False,
        dropout_at: DropoutAt = "blocks",
        input_batchnorm: bool = False,
        graph_init: GraphInit = "zeros",
        heading_input: bool = False,
        agent_types: int = 0,
        position_input: bool = False,
        canonical_frame: bool = False,
        eval_rotations: int = 1,
        eval_mirror: bool = False,
        backend: Backend = "auto",
    ) -> None:
        # constructor arguments as plain data: checkpoints rebuild the net from them
        self_args = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        super().__init__()
        self.init_args = self_args
        if input not in ("velocity", "position"):
            raise ValueError(f"input must be 'velocity' or 'position', got {input!r}")
        if rnn not in ("gru", "lstm"):
            raise ValueError(f"rnn must be 'gru' or 'lstm', got {rnn!r}")
        if backend not in ("auto", "torch"):
            raise ValueError(f"backend must be 'auto' or 'torch', got {backend!r}")
        if dropout_at not in ("blocks", "decoder"):
            raise ValueError(f"dropout_at must be 'blocks' or 'decoder', got {dropout_at!r}")
        for key, value, low in (("history", history, 1), ("future", future, 1),
                                ("num_seq2seq", num_seq2seq, 1), ("r", r, 1),
                                ("rnn_layers", rnn_layers, 1), ("num_blocks", num_blocks, 0),
                                ("hops", hops, 0)):
            if value < low:
                raise ValueError(f"{key} must be an integer >= {low}, got {value}")
        if agent_types < 0:
            raise ValueError(f"agent_types must be >= 0, got {agent_types}")
        if eval_rotations < 1:
            raise ValueError(f"eval_rotations must be >= 1, got {eval_rotations}")
        self.eval_rotations = eval_rotations
        self.eval_mirror = bool(eval_mirror)
        if not math.isfinite(position_scale) or position_scale <= 0:
            raise ValueError(f"position_scale must be > 0, got {position_scale}")
        self.backend = backend
        self.history = history
        self.future = future
        self.input = input
        self.position_scale = position_scale
        self.trainable_graph = trainable_graph
        self.max_agents = max_agents
        self.k = hops + 1
        self.agent_types = agent_types
        self.heading_input = heading_input
        self.position_input = bool(position_input)
        self.canonical_frame = bool(canonical_frame)
        # the batch fields forward() reads beyond the shared four (callers pass them by name)
        self.extra_inputs: tuple[str, ...] = (("hist_heading",) if heading_input else ()) + (
            ("agent_type",) if agent_types else ())
        self.in_channels = 3 + 2 * heading_input + agent_types + 2 * self.position_input
        self.input_bn: nn.Module = (ChannelBatchNorm(self.in_channels) if input_batchnorm
                                    else nn.Identity())
        self.lift = nn.Linear(self.in_channels, hidden_channels)  # the paper's 1x1 Conv2D
        block_p, decoder_p = (dropout, 0.0) if dropout_at == "blocks" else (0.0, dropout)
        self.blocks = nn.ModuleList(
            GraphConvBlock(
                hidden_channels,
                self.k,
                temporal_kernel,
                block_p,
                batchnorm,
                residual,
                trainable_graph,
                max_agents,
                relu_after_graph,
                graph_init,
            )
            for _ in range(num_blocks)
        )
        self.seq2seq = nn.ModuleList(
            Seq2Seq(hidden_channels, 2 * r, rnn_layers, rnn, decoder_residual, decoder_p)
            for _ in range(num_seq2seq)
        )

    def train(self, mode: bool = True) -> GripPP:
        fast.drop_cache(self.seq2seq)  # the fast path's inference-time weight stacks
        return super().train(mode)

    def forward(
        self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor, agent_mask: Tensor,
        need: Tensor | None = None, hist_heading: Tensor | None = None,
        agent_type: Tensor | None = None,
    ) -> Tensor:
        """Predict future positions.

        hist_pos: (B, N, Th, 2) float32 scene-frame metres, 0 where invalid;
        hist_valid: (B, N, Th) bool; adjacency: (B, K, N, N) normalised fixed graph;
        agent_mask: (B, N) bool real slots. Returns (B, N, Tf, 2) scene-frame metres, 0 in
        padded slots.

        ``need`` (optional; training passes what the loss reads): per agent, the number of
        leading future steps whose prediction is used (int), or a bool for all or none. A
        hint for the fast backend, which then skips the decoders for agents needing none
        (they are held where last seen) and stops them early for agents needing fewer
        steps (their later steps are filler, not a forecast). Decoder rows are
        independent, so every used prediction and every gradient is the same as without
        it; the torch backend ignores it. ``hist_heading`` (B, N, Th) and ``agent_type``
        (B, N): read when ``heading_input`` / ``agent_types`` ask for them.
        """
        if self.canonical_frame:  # turn each scene to its axis, the forecast back from it
            axis = scene_axis(hist_pos, hist_valid)
            valid = hist_valid.unsqueeze(-1).to(hist_pos.dtype)
            heading = None if hist_heading is None else (hist_heading - axis.view(-1, 1, 1)
                                                         ) * hist_valid
            out = self._over_turns(_turn_each(hist_pos, -axis) * valid, hist_valid,
                                   adjacency, agent_mask, need, heading, agent_type)
            return _turn_each(out, axis)
        return self._over_turns(hist_pos, hist_valid, adjacency, agent_mask, need,
                                hist_heading, agent_type)

    def _over_turns(
        self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor, agent_mask: Tensor,
        need: Tensor | None, hist_heading: Tensor | None, agent_type: Tensor | None,
    ) -> Tensor:
        """``forward`` in the scene's frame: one pass in training, the average over the
        eval-time turns (and mirrors) in eval."""
        k = 1 if self.training else self.eval_rotations
        mirrors = (False, True) if self.eval_mirror and not self.training else (False,)
        if k == 1 and len(mirrors) == 1:
            return self._predict(hist_pos, hist_valid, adjacency, agent_mask, need,
                                 hist_heading, agent_type)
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
                                     agent_type)
                out = out + _turn(_mirror(pred) if mirror else pred, -angle)
        return out / (k * len(mirrors))

    def _predict(
        self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor, agent_mask: Tensor,
        need: Tensor | None, hist_heading: Tensor | None, agent_type: Tensor | None,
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
        extra = context_features(
            hist_valid, agent_type, self.agent_types,
            hist_heading if self.heading_input else None,
            hist_pos / self.position_scale if self.position_input else None)
        if extra is not None:
            feats = torch.cat([feats, extra.to(feats.dtype)], dim=-1)
        idx = agent_mask.reshape(-1).nonzero().squeeze(1)  # (M,) flat indices of real slots
        m = idx.shape[0]
        if not torch.jit.is_tracing():  # also tells torch.export the data-dependent M is > 0
            torch._check(m > 0, lambda: "GripPP needs at least one real agent in the batch")
        x = feats.reshape(b * n, th, self.in_channels).index_select(0, idx)  # (M, Th, C_in)
        anchor = last_observed_position(hist_pos, hist_valid).reshape(b * n, 2)
        anchor = anchor.index_select(0, idx)  # (M, 2) metres
        # decoder start: last observed velocity (0 if either end missing) / norm. position
        start = x[:, -1, :2] if self.input == "velocity" else anchor / self.position_scale

        maskf = agent_mask.to(adjacency.dtype)
        pair_mask = (maskf[:, :, None] * maskf[:, None, :]).unsqueeze(1)  # (B, 1, N, N)
        use_fast = self.backend == "auto"
        h = self.lift(self.input_bn(x))  # (M, Th, C): the paper's 1x1 Conv2D, channels-last
        for block in self.blocks:
            graph_t = block.graph.prepare(adjacency, pair_mask)
            h = fast.block_forward(block, h, graph_t, idx, b, n) if use_fast else \
                block(h, graph_t, idx, b, n)

        # Decode only agents present at the last observed step (the scored set). The others
        # have no current position to predict from; they are held where last seen.
        present = hist_valid[:, :, -1].reshape(b * n).index_select(0, idx)
        if use_fast and not self._decoder_dropout_active():
            sel, pred = self._decode_fast(h, start, present, idx, need)
        else:
            sel = present.nonzero().squeeze(1)
            feat_s, start_s = h.index_select(0, sel), start.index_select(0, sel)
            # (S, Tf, 2) velocities / normalised positions, averaged over the nets
            pred = torch.stack([net(feat_s, start_s, self.future) for net in self.seq2seq])
            pred = pred.mean(dim=0)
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
        decoders then run on the plain modules (same parameters)."""
        net = self.seq2seq[0] if len(self.seq2seq) else None
        return net is not None and net.dropout.p > 0 and net.dropout.training

    def execution_path(self) -> str:
        """Which code runs this model's training step (``grip bench`` prints it)."""
        if self.backend == "torch":
            return "plain torch modules"
        block = self.blocks[0] if len(self.blocks) else None
        if block is None:
            blocks = "no blocks"
        elif block.relu_after_graph or not fast.tail.usable_for(block):
            blocks = "blocks: fast ops"
        else:
            blocks = "blocks: fused C tail"
        net = self.seq2seq[0]
        seq = "seq2seq: plain (decoder dropout)" if net.dropout.p > 0 else \
            "seq2seq: stacked ensemble"
        return f"{blocks}, {seq}"

    def _decode_fast(self, h: Tensor, start: Tensor, present: Tensor, idx: Tensor,
                     need: Tensor | None) -> tuple[Tensor, Tensor]:
        """The rows to decode and their averaged predictions, on the fast path: only rows
        with ``need`` > 0, sorted by steps needed (most first) so every decoder step runs
        on a prefix of the rows."""
        horizon = None
        if need is not None:
            steps = need.long() * self.future if need.dtype == torch.bool else need.long()
            steps = steps.reshape(-1).index_select(0, idx)
            present = present & (steps > 0)
        sel = present.nonzero().squeeze(1)
        if need is not None:
            horizon = steps.index_select(0, sel)
            horizon, order = horizon.clamp(max=self.future).sort(descending=True, stable=True)
            sel = sel.index_select(0, order)
        pred = fast.fused_seq2seq(list(self.seq2seq), h.index_select(0, sel),
                                  start.index_select(0, sel), self.future, horizon)
        return sel, pred
