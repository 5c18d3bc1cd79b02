"""Self-attention over each agent's observed steps, an option beside GRIP++'s temporal convs.

Beyond the paper, in the spirit of S2TNet (the ApolloScape leaderboard's best published
model, whose abstract describes a temporal Transformer for the sequences): the blocks' 1-D
temporal convolutions see ``temporal_kernel`` neighbouring steps; attention lets every step
of an agent's history read every other step it was observed at, weighed by what it holds.
A learned bias per head from the time offset between the two steps stands in for a
position encoding (so no maximum history length is built in). A pre-norm Transformer layer
(attention, then a feed-forward net, each added to its input), so a layer whose output
weights are 0 is the identity.

It runs on the net's compact (M, T, C) rows of real agents: each row attends within
itself, so padded slots never take part. Keys are the steps the agent was observed at, and
the step itself (so a step never attends to nothing).
"""

from __future__ import annotations

import torch
from torch import Tensor

from grip_lightning.models.prenorm_attention import PreNormAttention


class TimeAttention(PreNormAttention):
    """One pre-norm Transformer layer over each agent's steps.

    channels: the features' width C; heads: attention heads (C % heads == 0);
    offset_scale: steps the time offset is divided by before the bias MLP.
    """

    def __init__(self, channels: int, heads: int = 4, offset_scale: float = 10.0,
                 dropout: float = 0.0) -> None:
        # the bias MLP reads (key step - query step) / offset_scale
        super().__init__(channels, heads, 1, dropout)
        self.offset_scale = offset_scale

    def forward(self, x: Tensor, valid: Tensor) -> Tensor:
        """x: (M, T, C) rows; valid: (M, T) whether each row was observed at each step.
        Returns (M, T, C)."""
        m, t, c = x.shape
        h, d = self.heads, c // self.heads
        q, k, v = self.qkv(self.norm1(x)).view(m, t, 3, h, d).permute(2, 0, 3, 1, 4).unbind(0)
        steps = torch.arange(t, device=x.device, dtype=x.dtype)
        offset = (steps[None, :] - steps[:, None]) / self.offset_scale  # (T_q, T_k)
        bias = self.bias(offset[..., None]).permute(2, 0, 1)  # (H, T_q, T_k)
        eye = torch.eye(t, dtype=torch.bool, device=x.device)
        allowed = valid.bool()[:, None, :] | eye  # (M, T_q, T_k)
        logits = torch.matmul(q, k.transpose(-1, -2)) * self.scale + bias  # (M, H, Tq, Tk)
        logits = logits.masked_fill(~allowed[:, None], float("-inf"))
        a = torch.matmul(torch.softmax(logits, dim=-1), v)  # (M, H, T, d)
        return self._added(x, a.transpose(1, 2).reshape(m, t, c))
