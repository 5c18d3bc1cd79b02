"""Self-attention over the agents of a scene, an option beside GRIP++'s graph convolution.

Beyond the paper, in the spirit of S2TNet (the ApolloScape leaderboard's best published
model, whose abstract describes a spatio-temporal Transformer for the interactions): at
every observed step each agent attends to the agents of its scene, with a learned bias per
head from where each one was last seen relative to it. The graph op sums its neighbours
within ``d_close`` with fixed weights; attention weighs every agent of the scene by what it
is doing and where it is. A pre-norm Transformer layer (attention, then a feed-forward
net, each added to its input), so a layer whose output weights are 0 is the identity.

Layout: the net's compact (M, T, C) rows of real agents are scattered to (B * T, N, C) for
one batched attention and gathered again, as the graph op does. Keys are the agents
observed at that step, and the agent itself (so a row never attends to nobody); padded
slots are neither keys nor read back.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class AgentAttention(nn.Module):
    """One pre-norm Transformer layer over each scene's agents, at every step.

    channels: the block features' width C; heads: attention heads (C % heads == 0);
    position_scale: metres the relative positions are divided by before the bias MLP.
    """

    def __init__(self, channels: int, heads: int = 4, position_scale: float = 10.0,
                 dropout: float = 0.0) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"attention_heads ({heads}) must divide hidden_channels "
                             f"({channels})")
        self.heads = heads
        self.position_scale = position_scale
        self.norm1 = nn.LayerNorm(channels)
        self.qkv = nn.Linear(channels, 3 * channels)
        self.out = nn.Linear(channels, channels)
        # (dx, dy, distance) / scale -> one logit bias per head
        self.bias = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, heads))
        self.norm2 = nn.LayerNorm(channels)
        self.ffn = nn.Sequential(nn.Linear(channels, 2 * channels), nn.ReLU(),
                                 nn.Linear(2 * channels, channels))
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor, anchor: Tensor, hist_valid: Tensor, agent_mask: Tensor,
                idx: Tensor) -> Tensor:
        """x: (M, T, C) compact rows; anchor: (M, 2) each agent's last observed position
        (metres, the net's frame); hist_valid: (B, N, T); agent_mask: (B, N); idx: (M,)
        flat real slots. Returns (M, T, C)."""
        m, t, c = x.shape
        b, n = agent_mask.shape
        h = self.heads
        # pairs: keys observed at the step (or the query itself), both real slots
        eye = torch.eye(n, dtype=torch.bool, device=x.device)
        real = agent_mask[:, None, :] & agent_mask[:, :, None]  # (B, N_q, N_k)
        key_ok = hist_valid.transpose(1, 2)[:, :, None, :]  # (B, T, 1, N_k)
        # the diagonal always: no row attends to nobody (padded rows would be NaN, and
        # NaN reaches the bias MLP's gradient even from rows that are not read back)
        allowed = (key_ok & real[:, None]) | eye
        pos = anchor.new_zeros(b * n, 2).index_copy(0, idx, anchor).view(b, n, 2)
        rel = (pos[:, None, :, :] - pos[:, :, None, :]) / self.position_scale  # (B, Nq, Nk, 2)
        feat = torch.cat([rel, rel.norm(dim=-1, keepdim=True)], dim=-1)
        bias = self.bias(feat).permute(0, 3, 1, 2)  # (B, H, Nq, Nk)
        logits_bias = bias[:, None].expand(b, t, h, n, n).reshape(b * t, h, n, n)
        mask = allowed.reshape(b * t, 1, n, n)
        attn_mask = logits_bias.masked_fill(~mask, float("-inf"))

        y = self.norm1(x)
        qkv = self.qkv(y)  # (M, T, 3C)
        full = qkv.new_zeros(b * n, t, 3 * c).index_copy(0, idx, qkv)
        full = full.view(b, n, t, 3, h, c // h).permute(3, 0, 2, 4, 1, 5)  # (3, B, T, H, N, d)
        q, k, v = (z.reshape(b * t, h, n, c // h) for z in full.unbind(0))
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)  # (B*T, H, N, d)
        a = a.view(b, t, h, n, c // h).permute(0, 3, 1, 2, 4).reshape(b * n, t, c)
        x = x + self.dropout(self.out(a.index_select(0, idx)))
        return x + self.dropout(self.ffn(self.norm2(x)))
