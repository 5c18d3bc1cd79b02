"""GRIP++ (Li et al.): a graph convolutional feature extractor + averaged Seq2Seq decoders.

Layout. Every per-agent operation (1x1 lift, temporal convs, BatchNorm, RNNs) runs on a
compact tensor of the M *real* agents of the batch, shape (M, C, T), gathered once from the
padded (B, N) slots. Only the graph operation needs the scene structure: it scatters the
compact features back to (B, N, ...) for one batched matmul and gathers them again. This
has three effects:

* padding never reaches a real agent: the effective graph is masked on rows and columns,
  and BatchNorm statistics are computed over real agents only (a padded BatchNorm would
  let the amount of padding shift the normalisation of real agents during training);
* the result is independent of how many padded slots a batch carries;
* the convolutions do ~N/M times less work (typically 40 slots for 12 real agents).

Graph operation (paper eq. 4): ``f_graph = Σ_k (G_fixed_k + G_train_k) f_k`` where ``f_k``
is the k-th slice of a 1x1 conv to K*C channels (the ST-GCN / authors' way: each hop gets
its own feature mixing). We follow the paper's *sum* with ``G_train`` initialised to zeros,
so an untrained model is exactly the fixed-graph model and the trainable graph is a learned
correction that may also add edges. The authors' code instead multiplies the fixed graph
elementwise by a ones-initialised "edge importance", which can only reweight existing
edges. Aggregation convention: ``out[w] = Σ_v G[v, w] f[v]`` (as in the authors' einsum),
so the ``column`` normalisation of ``grip_lightning.data.graph`` is a mean over neighbours;
the paper's normalisation is symmetric, where the convention does not matter.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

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


class GraphOperation(nn.Module):
    """``Σ_k (G_fixed_k + G_train_k) W_k f`` on compact node features (M, C, T).

    ``W_k`` is a 1x1 conv producing K*C channels. ``G_train`` (K, max_agents, max_agents)
    is indexed by agent slot, as in the paper ("same shape as the fixed graph"), and sliced
    to the batch's N.
    """

    def __init__(
        self, channels: int, k: int, trainable_graph: bool, max_agents: int
    ) -> None:
        super().__init__()
        self.k = k
        self.channels = channels
        self.max_agents = max_agents
        self.conv = nn.Conv1d(channels, k * channels, kernel_size=1)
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

    def forward(self, x: Tensor, graph_t: Tensor, idx: Tensor, b: int, n: int) -> Tensor:
        """x: (M, C, T) compact; graph_t: (B, N_w, N_v * K) prepared by ``prepare``."""
        m, c, t = x.shape
        y = self.conv(x).reshape(m, self.k * c * t)
        buf = y.new_zeros(b * n, self.k * c * t).index_copy(0, idx, y)
        # rows of buf.view(B, N*K, C*T) are ordered (v, k): matches graph_t's columns
        out = torch.bmm(graph_t, buf.view(b, n * self.k, c * t))  # (B, N_w, C*T)
        return out.view(b * n, c, t).index_select(0, idx)

    def prepare(self, adjacency: Tensor, pair_mask: Tensor) -> Tensor:
        """Effective graph rearranged to (B, N_w, N_v * K) for a single bmm."""
        g = self.effective_graph(adjacency, pair_mask)
        b, k, n, _ = g.shape
        return g.permute(0, 3, 2, 1).reshape(b, n, n * k)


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
        self.bn_graph: nn.Module = nn.BatchNorm1d(channels) if batchnorm else nn.Identity()
        self.dropout = nn.Dropout(dropout)
        self.temporal = nn.Conv1d(
            channels, channels, kernel_size=temporal_kernel, padding=temporal_kernel // 2
        )
        self.bn_temporal: nn.Module = nn.BatchNorm1d(channels) if batchnorm else nn.Identity()
        self.residual = residual

    def forward(self, x: Tensor, graph_t: Tensor, idx: Tensor, b: int, n: int) -> Tensor:
        y = self.dropout(self.bn_graph(self.graph(x, graph_t, idx, b, n)))
        y = self.bn_temporal(self.temporal(y))
        if self.residual:
            y = y + x
        return torch.relu(y)


class Seq2Seq(nn.Module):
    """Encoder RNN over the graph feature, autoregressive decoder RNN + linear head to 2.

    The decoder starts from the last observed motion value (velocity, or normalised position)
    and feeds each output back as the next input. With ``decoder_residual`` each output is
    ``input + delta`` (the net learns the change of velocity, paper B6).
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
    number of decoded steps.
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
        super().__init__()
        if input not in ("velocity", "position"):
            raise ValueError(f"input must be 'velocity' or 'position', got {input!r}")
        if rnn not in ("gru", "lstm"):
            raise ValueError(f"rnn must be 'gru' or 'lstm', got {rnn!r}")
        if temporal_kernel < 1 or temporal_kernel % 2 == 0:
            raise ValueError(f"temporal_kernel must be odd (same padding), got {temporal_kernel}")
        if min(history, future, num_seq2seq, r, rnn_layers) < 1 or num_blocks < 0 or hops < 0:
            raise ValueError("history, future, num_seq2seq, r, rnn_layers must be >= 1")
        self.history = history
        self.future = future
        self.input = input
        self.position_scale = position_scale
        self.trainable_graph = trainable_graph
        self.max_agents = max_agents
        self.k = hops + 1
        self.lift = nn.Conv1d(3, hidden_channels, kernel_size=1)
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

    def forward(
        self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor, agent_mask: Tensor
    ) -> Tensor:
        """Predict future positions.

        hist_pos: (B, N, Th, 2) float32 scene-frame metres, 0 where invalid;
        hist_valid: (B, N, Th) bool; adjacency: (B, K, N, N) normalised fixed graph;
        agent_mask: (B, N) bool real slots. Returns (B, N, Tf, 2) scene-frame metres, 0 in
        padded slots.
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
        x = feats.reshape(b * n, th, 3).index_select(0, idx)  # (M, Th, 3)
        anchor = last_observed_position(hist_pos, hist_valid).reshape(b * n, 2)
        anchor = anchor.index_select(0, idx)  # (M, 2) metres
        if self.input == "velocity":
            start = x[:, -1, :2]  # last observed velocity (0 if either end missing)
        else:
            start = anchor / self.position_scale

        maskf = agent_mask.to(adjacency.dtype)
        pair_mask = (maskf[:, :, None] * maskf[:, None, :]).unsqueeze(1)  # (B, 1, N, N)
        h = self.lift(x.transpose(1, 2))  # (M, C, Th)
        for block in self.blocks:
            graph_t = block.graph.prepare(adjacency, pair_mask)
            h = block(h, graph_t, idx, b, n)
        enc_in = h.transpose(1, 2)  # (M, Th, C)

        pred = self.seq2seq[0](enc_in, start, self.future)
        for net in self.seq2seq[1:]:
            pred = pred + net(enc_in, start, self.future)
        pred = pred / len(self.seq2seq)  # (M, Tf, 2) averaged velocities / norm. positions

        if self.input == "velocity":
            pos = anchor.unsqueeze(1) + pred.cumsum(dim=1)
        else:
            pos = pred * self.position_scale
        out = pos.new_zeros(b * n, self.future * 2).index_copy(0, idx, pos.reshape(m, -1))
        return out.view(b, n, self.future, 2)
