"""GRIP as the authors' code had it: to reproduce row B1 of the ablation table as it was run.

``GripPP`` with B1's switches is GRIP as the paper *describes* it. The paper's B1 figure
(WSADE 7.2352) was made by the authors' code at their commit of 2019-05-15 (its message is
that figure), and that code is a different net. This class builds it, quirks included; each
item below is read from that commit (their model, layers, feeder and training script):

- Input (their feeder): 4 channels per agent and frame: x / 150, y / 150, heading, mask.
  Positions are relative to the scene's mean over the agents visible at the last observed
  frame (positions, not velocities; 0 where the agent is absent). The mask is 1 where the
  agent is present in that frame *and* visible at the last observed frame: agents seen only
  earlier are kept, after the visible ones, with mask 0. 120 agent slots, zero padding.
- Input normalisation (their model): one ``BatchNorm1d`` over the 4 x 120 = 480
  (agent, channel) pairs, statistics over the batch and the frames.
- Graph (their feeder / graph code): D_close 10 m at the last observed frame, max_hop 1
  (hop 0 = self, hop 1 = neighbours), the combined adjacency divided by its column degrees
  (A D^-1), then split per hop: the data's ``graph_norm: authors``. A slot with no agent
  is given a hop-0 self entry of 1, as a graph whose hop 0 is A^0 = I over all 120 slots
  has it (the batch's graph gives padding none). This one is inferred from how such hop
  matrices are built, not read off their code: it only moves what padded slots feed the
  scene-level Seq2Seq.
- Quirk (their model): every scene of a batch is convolved with the *first* scene's graph,
  ``A[0]`` of the batch, times the edge importance.
- Edge importance (their model): one trainable (2, 120, 120) tensor per block, initialised
  to ones, *multiplied* with the graph.
- Ten graph-conv blocks (their layers), all stride 1, temporal kernel 9 (padding 4), no
  dropout, channels 4 -> 64, 64, 64, 128, 128, 128, 256, 256, 256, 512. A block: 1x1 conv to
  out x 2 channels, contracted with the 2 hop matrices (summed over hops), BatchNorm2d,
  ReLU, temporal conv (9, 1), BatchNorm2d, + residual, ReLU. The residual is a 1x1 conv +
  BatchNorm2d for the first block and every widening one, the identity for the others.
- Seq2Seq (their model): *one* scene-level net, not one row per agent. Encoder LSTM, 2
  layers, input 120 x 512 = 61,440 (a frame's features of all agents, flattened agent by
  agent), hidden 240 = 120 x 2. Decoder LSTM 240 -> 240, 2 layers, from the encoder's state;
  its first input is the last observed (x, y) / 150 of all 120 agents; each step is LSTM ->
  dropout 0.5 -> Linear(240, 240) -> tanh, whose output is all agents' next positions / 150
  (no residual, no velocity) and the next step's input. No teacher forcing. The tanh bounds
  every forecast to within 150 m of the scene mean on each axis.
- Their loss (training script) is ``GripModule``'s ``loss: position_mse``: Adam, lr 1e-3, no
  schedule, batch 64 (``configs/ablation/authors_b01.yaml``).

Built with 4 input channels, 120 agents and max_hop 1 it has 66,508,208 parameters: blocks
5,558,528, edge importance 288,000, Seq2Seq 60,660,720, input BatchNorm 960. A scene costs
about 3.5 GMAC forward.

Here the net takes the project's batch (``forward(hist_pos, hist_valid, adjacency,
agent_mask, hist_heading)``, (B, N, Th, 2) scene-frame metres in, (B, N, Tf, 2) out) and does
the rest itself: it orders the slots (visible agents first), pads or crops them to
``max_agents``, builds the 4 channels, and returns absolute positions in the batch's frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from grip_lightning.data.graph import GraphConfig
from grip_lightning.models.config import (
    NetConfig,
    check_at_least,
    check_positive,
    configured_by,
    setting,
)

#: the blocks' output channels (their model)
CHANNELS = (64, 64, 64, 128, 128, 128, 256, 256, 256, 512)
#: their temporal kernel (padding 4 keeps the 6 frames)
TEMPORAL_KERNEL = 9
#: input channels: x, y, heading, mask
IN_CHANNELS = 4


@dataclass(frozen=True)
class AuthorsGRIPConfig(NetConfig):
    """The authors' row-B1 GRIP's settings; the defaults are theirs."""

    history: int = setting(6, "observed steps (nominal: the convs and LSTMs take any Th)")
    future: int = setting(6, "decoded steps")
    hops: int = setting(GraphConfig.hops, "K = hops + 1 graph matrices (theirs: 1)")
    max_agents: int = setting(120, "agent slots (theirs: 120): they size the input "
                              "BatchNorm, the edge importance and the Seq2Seq")
    position_scale: float = setting(150.0, "metres positions are divided by (theirs: 150)")
    dropout: float = setting(0.5, "the decoder's dropout (theirs: 0.5)")

    def __post_init__(self) -> None:
        check_at_least(self, 1, "history", "future", "max_agents")
        check_at_least(self, 0, "hops")
        check_positive(self, "position_scale")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")


@configured_by(AuthorsGRIPConfig)
class AuthorsGRIP(nn.Module):
    """GRIP as the authors' commit of 2019-05-15 built it (the module docstring lists how).
    It reads the batch's heading (``extra_inputs``).
    """

    def __init__(self, config: AuthorsGRIPConfig | None = None, /, **settings: Any) -> None:
        super().__init__()
        cfg = self.config = AuthorsGRIPConfig.build(config, **settings)
        self.init_args = cfg.as_dict()  # plain data: checkpoints rebuild the net from it
        history, future, hops = cfg.history, cfg.future, cfg.hops
        max_agents, position_scale, dropout = cfg.max_agents, cfg.position_scale, cfg.dropout
        self.history = history
        self.future = future
        self.k = hops + 1
        self.max_agents = max_agents
        self.position_scale = position_scale
        # the batch fields forward() reads beyond the shared four (callers pass them by name)
        self.extra_inputs: tuple[str, ...] = ("hist_heading",)
        v = max_agents
        self.input_bn = nn.BatchNorm1d(IN_CHANNELS * v)  # per (agent, channel) pair
        self.blocks = nn.ModuleList()
        cin = IN_CHANNELS
        for i, cout in enumerate(CHANNELS):
            widening = i == 0 or cin != cout
            self.blocks.append(nn.ModuleDict({
                "graph": nn.Conv2d(cin, cout * self.k, 1),
                "graph_bn": nn.BatchNorm2d(cout),
                "temporal": nn.Conv2d(cout, cout, (TEMPORAL_KERNEL, 1),
                                      padding=(TEMPORAL_KERNEL // 2, 0)),
                "temporal_bn": nn.BatchNorm2d(cout),
                "residual": (nn.Sequential(nn.Conv2d(cin, cout, 1), nn.BatchNorm2d(cout))
                             if widening else nn.Identity()),
            }))
            cin = cout
        self.edge_importance = nn.ParameterList(
            nn.Parameter(torch.ones(self.k, v, v)) for _ in CHANNELS)
        hidden = 2 * v  # (x, y) of every agent
        self.encoder = nn.LSTM(v * CHANNELS[-1], hidden, 2, batch_first=True)
        self.decoder = nn.LSTM(hidden, hidden, 2, batch_first=True)
        self.decoder_dropout = nn.Dropout(dropout)
        self.head = nn.Linear(hidden, hidden)

    def forward(
        self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor, agent_mask: Tensor,
        hist_heading: Tensor | None = None,
    ) -> Tensor:
        """(B, N, Th, 2) scene-frame metres (0 where invalid), (B, N, Th) bool, (B, K, N, N)
        normalised fixed graph, (B, N) bool real slots, (B, N, Th) heading radians ->
        (B, N, Tf, 2) positions in the batch's frame, 0 in padded slots.

        N may be any width with at most ``max_agents`` real agents per scene. Only scene 0's
        ``adjacency`` is read (the authors' quirk).
        """
        b, n, th, _ = hist_pos.shape
        v = self.max_agents
        x, a0, mean, order = self.inputs(hist_pos, hist_valid, adjacency, agent_mask,
                                         hist_heading)
        last = x[:, :2, -1].transpose(1, 2).reshape(b, 1, 2 * v)  # (x, y) / 150 per agent

        # input BatchNorm over the (agent, channel) pairs
        h = x.permute(0, 3, 1, 2).reshape(b, v * IN_CHANNELS, th)
        h = self.input_bn(h).view(b, v, IN_CHANNELS, th).permute(0, 2, 3, 1)

        for block, importance in zip(self.blocks, self.edge_importance, strict=True):
            res = block["residual"](h)
            y = block["graph"](h)
            y = y.view(b, self.k, -1, th, v)
            y = torch.einsum("nkctv,kvw->nctw", y, a0 * importance)
            y = torch.relu(block["graph_bn"](y))
            y = block["temporal_bn"](block["temporal"](y))
            h = torch.relu(y + res)

        # one scene-level Seq2Seq: a frame's features of all agents as one vector
        feat = h.permute(0, 2, 3, 1).reshape(b, th, v * CHANNELS[-1])
        _, state = self.encoder(feat)
        step = last
        outs = []
        for _ in range(self.future):
            y, state = self.decoder(step, state)
            step = torch.tanh(self.head(self.decoder_dropout(y)))
            outs.append(step)
        pred = torch.cat(outs, dim=1).view(b, self.future, v, 2).transpose(1, 2)
        pred = pred * self.position_scale + mean[:, None, None, :]  # (B, V, Tf, 2) metres

        # back to the caller's N slots and order
        if n > v:
            pred = torch.cat([pred, pred.new_zeros(b, n - v, self.future, 2)], dim=1)
        else:
            pred = pred[:, :n]
        if order is not None:
            pred = torch.empty_like(pred).scatter_(
                1, order[:, :, None, None].expand_as(pred), pred)
        return pred * agent_mask.to(pred.dtype)[:, :, None, None]

    def inputs(
        self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor, agent_mask: Tensor,
        hist_heading: Tensor | None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """What the net computes on: ``(x, graph, mean, order)``.

        x: (B, 4, Th, V) the input channels (x / 150, y / 150, heading, mask) in the net's
        V = ``max_agents`` slots; graph: (K, V, V) scene 0's adjacency in those slots, with
        the self entry of 1 that their graph gives a slot without agent; mean: (B, 2) the
        scene mean of the agents visible at the last observed frame (batch-frame metres);
        order: (B, N) the caller's slot of each sorted slot, None when already in order.
        """
        if hist_heading is None:
            raise ValueError("AuthorsGRIP reads the heading (its third input channel): "
                             "forward needs hist_heading")
        b, n, th, _ = hist_pos.shape
        v = self.max_agents
        if b == 0:
            raise ValueError("AuthorsGRIP needs at least one scene (it reads scene 0's graph)")
        if adjacency.shape[1] != self.k:
            raise ValueError(f"adjacency has K={adjacency.shape[1]}, model expects {self.k}")
        real = agent_mask.bool()
        most = int(real.sum(dim=1).max())
        if most > v:
            raise ValueError(f"a scene has {most} agents but AuthorsGRIP has {v} agent slots "
                             f"(max_agents, the authors' 120): cap the data's max_agents at "
                             f"{v}")
        valid = hist_valid.bool() & real[:, :, None]
        heading = hist_heading.to(hist_pos.dtype)
        a0 = adjacency[0]  # the quirk: the first scene's graph for every scene
        # The slot order is part of this net (the input BatchNorm, the edge importance and
        # the Seq2Seq are indexed by slot): visible agents first, then the others, then
        # padding, as their feeder has it. The collator already puts the scored agents
        # first (the split's order), so for the prepared windows it holds and nothing is
        # moved; a re-split (``train_all_splits``) or data that score only a centre agent
        # are reordered, stably (each group keeps the data's order).
        rank = 2 - valid[:, :, -1].long() - real.long()  # 0 visible, 1 other real, 2 padding
        order = None
        if n > 1 and bool((rank[:, 1:] < rank[:, :-1]).any()):
            order = torch.sort(rank, dim=1, stable=True).indices
            hist_pos, heading, valid, real = (_take(t, order)
                                              for t in (hist_pos, heading, valid, real))
            a0 = a0[:, order[0]][:, :, order[0]]
        # to V slots: pad with empty slots, or crop (a crop drops padding only: the real
        # agents come first, at most V of them)
        if n >= v:
            hist_pos, heading, valid, real = (t[:, :v] for t in (hist_pos, heading, valid, real))
            a0 = a0[:, :v, :v]
        else:
            pad = v - n
            hist_pos = nn.functional.pad(hist_pos, (0, 0, 0, 0, 0, pad))
            heading = nn.functional.pad(heading, (0, 0, 0, pad))
            valid = nn.functional.pad(valid, (0, 0, 0, pad))
            real = nn.functional.pad(real, (0, pad))
            a0 = nn.functional.pad(a0, (0, pad, 0, pad))
        r0 = real[0].to(a0.dtype)
        a0 = a0 * (r0[:, None] * r0[None, :])  # padding has no edges
        # a slot with no edge at all (padding) keeps A^0's self entry of 1, as in theirs
        a0 = torch.cat([(a0[0] + torch.diag((a0.sum(dim=(0, 1)) == 0).to(a0.dtype)))[None],
                        a0[1:]])

        # the 4 input channels, as their feeder and training script made them
        visible = valid[:, :, -1].to(hist_pos.dtype)
        mean = (hist_pos[:, :, -1] * visible[..., None]).sum(1) / visible.sum(1).clamp_min(
            1)[:, None]
        validf = valid.to(hist_pos.dtype)
        rel = (hist_pos - mean[:, None, None, :]) * validf[..., None] / self.position_scale
        mask = validf * visible[:, :, None]
        x = torch.cat([rel, (heading * validf)[..., None], mask[..., None]], dim=-1)
        return x.permute(0, 3, 2, 1), a0, mean, order  # (B, V, T, C) -> (B, C, T, V)


def _take(x: Tensor, order: Tensor) -> Tensor:
    """``x`` (B, N, ...) with its slots reordered per scene by ``order`` (B, N)."""
    idx = order.view(*order.shape, *(1,) * (x.dim() - 2)).expand_as(x)
    return torch.gather(x, 1, idx)

