"""Self-attention over the agents of a scene, an option beside GRIP++'s graph convolution.

Beyond the paper, in the spirit of S2TNet (the ApolloScape leaderboard's best published
model, whose abstract describes a spatio-temporal Transformer for the interactions): at
every observed step each agent attends to the agents of its scene, with a learned bias per
head from where each one was last seen relative to it. The graph op sums its neighbours
within ``d_close`` with fixed weights; attention weighs every agent of the scene by what it
is doing and where it is. A pre-norm Transformer layer (attention, then a feed-forward
net, each added to its input), so a layer whose output weights are 0 is the identity.

Layout: the net's compact (M, T, C) rows of real agents are gathered into groups of scenes
of similar size, (g, T, heads, S, S) each, and put back. Keys are the agents observed at
that step, and the agent itself (so a row never attends to nobody); padded slots are
neither keys nor read back.
"""

from __future__ import annotations

import torch
from torch import Tensor

from grip_lightning.models.fast import ops
from grip_lightning.models.prenorm_attention import PreNormAttention


class AgentAttention(PreNormAttention):
    """One pre-norm Transformer layer over each scene's agents, at every step.

    channels: the block features' width C; heads: attention heads (C % heads == 0);
    position_scale: metres the relative positions are divided by before the bias MLP;
    groups: the batch's scenes are attended in this many groups of similar size (eager mode
    only; traced, the whole batch at once), since a batch pads every scene to its largest:
    evaluation batches of 128 are not size-bucketed as training batches are, and a third
    of their padded pairs are real on ApolloScape's val and test splits.
    """

    #: ``grip::attend`` (C on CPU float32, heads of 16 channels) or the reference's torch ops
    ops: ops.Ops = ops.operators

    def __init__(self, channels: int, heads: int = 4, position_scale: float = 10.0,
                 dropout: float = 0.0, groups: int = 4) -> None:
        # the bias MLP reads (dx, dy, distance) / position_scale
        super().__init__(channels, heads, 3, dropout)
        self.groups = groups
        self.position_scale = position_scale

    def forward(self, x: Tensor, anchor: Tensor, hist_valid: Tensor, agent_mask: Tensor,
                idx: Tensor) -> Tensor:
        """x: (M, T, C) compact rows; anchor: (M, 2) each agent's last observed position
        (metres, the net's frame); hist_valid: (B, N, T); agent_mask: (B, N); idx: (M,)
        the flat real slots in ascending order (``nonzero``'s), so each scene's rows are
        contiguous. Returns (M, T, C)."""
        m, t, c = x.shape
        b, n = agent_mask.shape
        valid = hist_valid.reshape(b * n, t).index_select(0, idx)  # (M, T)
        qkv = self.qkv(self.norm1(x))  # (M, T, 3C)
        counts = agent_mask.sum(1)
        if torch.jit.is_tracing() or torch.compiler.is_compiling():
            groups = [torch.arange(b, device=x.device)]  # static shapes: the whole batch
            sizes: list[int | None] = [None]  # N
        else:  # scenes by size, each group padded to its own largest: fewer padded pairs
            groups = [g for g in torch.argsort(counts, stable=True).tensor_split(
                min(self.groups, b)) if g.numel()]
            sizes = [int(counts.index_select(0, g).max()) for g in groups]
            groups, sizes = _merged(groups, sizes)
        static = torch.jit.is_tracing() or torch.compiler.is_compiling()
        src, pad = (qkv, anchor, valid), 0  # eager: a padded slot reads row 0 (below)
        if static:  # one zero row (index M) stands in for every padded slot
            src = tuple(torch.cat([s, s.new_zeros(1, *s.shape[1:])]) for s in src)
            pad = m
        first = torch.cumsum(counts, 0) - counts  # each scene's first compact row
        rows, reals = [], []
        for sel, size in zip(groups, sizes, strict=True):
            size = n if size is None else size
            cnt = counts.index_select(0, sel)
            slot = torch.arange(size, device=x.device)
            real = slot[None, :] < cnt[:, None]  # (g, S)
            rows.append(torch.where(real, first.index_select(0, sel)[:, None] + slot, pad
                                    ).reshape(-1))
            reals.append(real)
        if not rows:  # no agent in any scene
            return self._added(x, qkv.new_zeros(m, t, c))
        # every group's rows in one gather and one scatter back: per group, each would
        # fill and add a gradient of the whole (M, T, 3C) in the backward. A padded slot
        # reading a real row costs nothing: it is never a key of a real row, and its own
        # output is not read back, so every gradient through it is exactly 0.
        at = torch.cat(rows)
        parts = [r.numel() for r in reals]
        a = torch.cat([self._attend(*args, real) for *args, real in zip(
            *(s.index_select(0, at).split(parts) for s in src), reals, strict=True)])
        real_at = torch.cat([r.reshape(-1) for r in reals])
        back = torch.empty(m, dtype=torch.long, device=x.device).index_put_(
            (at[real_at],), torch.arange(at.numel(), device=x.device)[real_at])
        return self._added(x, a.index_select(0, back))  # each real row's place in ``a``

    def _attend(self, qkv: Tensor, pos: Tensor, valid: Tensor, real: Tensor) -> Tensor:
        """Attention within g scenes of S slots: qkv (g * S, T, 3C), pos (g * S, 2), valid
        (g * S, T), real (g, S). Returns (g * S, T, C)."""
        g, size = real.shape
        t = valid.shape[1]
        p = pos.view(g, size, 2)
        rel = (p[:, None, :, :] - p[:, :, None, :]) / self.position_scale  # (g, S_q, S_k, 2)
        bias = self.bias(torch.cat([rel, rel.norm(dim=-1, keepdim=True)], -1))  # (g, S, S, H)
        # keys: real agents observed at the step (the operator adds the diagonal, so no row
        # attends to nobody: a padded row would be NaN, and NaN reaches the bias MLP's
        # gradient even from rows that are not read back)
        keys = valid.view(g, size, t).transpose(1, 2) & real[:, None, :]  # (g, T, S)
        a = self.ops.attend(qkv.view(g, size, t, -1), bias, keys, self.heads, self.scale)
        return a.reshape(g * size, t, -1)


def _merged(groups: list[Tensor], sizes: list[int]) -> tuple[list[Tensor], list[int]]:
    """Neighbouring groups of the same padded size as one (one call instead of several:
    the one-scene path's turns are scenes of one size), empty groups dropped (a group of
    empty scenes has nothing to attend)."""
    out_g: list[Tensor] = []
    out_s: list[int] = []
    for g, k in zip(groups, sizes, strict=True):
        if not k:
            continue
        if out_s and out_s[-1] == k:
            out_g[-1] = torch.cat([out_g[-1], g])
        else:
            out_g.append(g)
            out_s.append(k)
    return out_g, out_s

