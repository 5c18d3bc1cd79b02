"""The parts a pre-norm Transformer layer of the net shares, over agents or over time.

``AgentAttention`` and ``TimeAttention`` differ in what they attend over and in what their
learned logit bias reads (relative positions; time offsets); the normalisations, the
q / k / v and output products, the feed-forward net and the two residual additions are
these. Built in one order, so a seed gives the same weights as before this class existed.
"""

from __future__ import annotations

import math

from torch import Tensor, nn


class PreNormAttention(nn.Module):
    """LayerNorm -> q, k, v -> (the subclass's attention) -> out, added to the input; then
    LayerNorm -> feed-forward, added. ``bias_inputs``: the width of what the subclass's
    per-head bias MLP reads. A layer whose ``out`` and last ``ffn`` weights are 0 is the
    identity."""

    def __init__(self, channels: int, heads: int, bias_inputs: int, dropout: float = 0.0
                 ) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"attention_heads ({heads}) must divide hidden_channels "
                             f"({channels})")
        self.heads = heads
        self.scale = 1.0 / math.sqrt(channels // heads)
        self.norm1 = nn.LayerNorm(channels)
        self.qkv = nn.Linear(channels, 3 * channels)
        self.out = nn.Linear(channels, channels)
        # what the subclass's bias reads -> one logit bias per head
        self.bias = nn.Sequential(nn.Linear(bias_inputs, 16), nn.ReLU(), nn.Linear(16, heads))
        self.norm2 = nn.LayerNorm(channels)
        self.ffn = nn.Sequential(nn.Linear(channels, 2 * channels), nn.ReLU(),
                                 nn.Linear(2 * channels, channels))
        self.dropout = nn.Dropout(dropout)

    def _added(self, x: Tensor, attended: Tensor) -> Tensor:
        """The attention's output (``attended``, (M, T, C) before ``out``) added to ``x``,
        then the feed-forward net's."""
        x = x + self.dropout(self.out(attended))
        return x + self.dropout(self.ffn(self.norm2(x)))
