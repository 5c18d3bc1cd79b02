"""The fixed interaction graph of GRIP++, built for a whole padded batch at once.

A_0 = I (each agent's own temporal edge), A_k[i, j] = 1 when the shortest path from i to j in
the "closer than D_close at the last observed step" graph has k edges (k = 1..hops). Agents
absent at that step, and padded slots, get no edges but their own A_0 entry (padding: none).
Normalisation: ``paper`` = Λ^-1/2 A Λ^-1/2 with Λ_ii = Σ_k A_ik + α; ``column`` = the authors'
A · diag(1 / column degree) (0 for empty columns).
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

GraphNorm = Literal["paper", "column"]


def hop_distance(
    pos: Tensor, present: Tensor, d_close: float, hops: int, real: Tensor | None = None
) -> Tensor:
    """Shortest hop count between agents, (B, N, N) int64; ``hops + 1`` means unreachable.

    pos: (B, N, 2) positions at the last observed step; present: (B, N) bool, seen at that
    step (only those get neighbours); real: (B, N) bool, non-padding slots (they keep their
    self edge); defaults to ``present``.
    """
    real = present if real is None else real
    b, n, _ = pos.shape
    far = hops + 1
    both = present[:, :, None] & present[:, None, :]
    dist = torch.cdist(pos.double(), pos.double())
    direct = (dist < d_close) & both
    eye = torch.eye(n, dtype=torch.bool, device=pos.device).expand(b, n, n)
    hop = torch.full((b, n, n), far, dtype=torch.int64, device=pos.device)
    self_edge = eye & real[:, :, None]
    hop[self_edge] = 0
    reach = self_edge  # reachable within k hops (including self)
    step = direct.to(torch.float32)
    for k in range(1, hops + 1):
        reach_next = reach | (torch.bmm(reach.to(torch.float32), step) > 0)
        hop[reach_next & ~reach] = k
        reach = reach_next
    return hop


def normalise(adj: Tensor, norm: GraphNorm, alpha: float = 0.001) -> Tensor:
    """Normalise stacked adjacencies (B, K, N, N)."""
    if norm == "paper":
        deg = adj.sum(dim=-1) + alpha  # Λ_ii = Σ_k A_ik + α
        inv = deg.rsqrt()
        return inv[..., :, None] * adj * inv[..., None, :]
    if norm == "column":
        col = adj.sum(dim=-2)
        inv = torch.where(col > 0, 1.0 / col.clamp_min(1e-12), torch.zeros_like(col))
        return adj * inv[..., None, :]
    raise ValueError(f"graph norm must be 'paper' or 'column', got {norm!r}")


def fixed_adjacency(
    pos: Tensor,
    present: Tensor,
    d_close: float,
    hops: int = 1,
    norm: GraphNorm = "paper",
    alpha: float = 0.001,
    real: Tensor | None = None,
) -> Tensor:
    """Normalised fixed graph (B, hops + 1, N, N) float32 from last-observed positions.

    pos: (B, N, 2); present: (B, N) bool (agent seen at the last observed step); real: (B, N)
    bool non-padding slots, which keep A_0 even when absent at that step (default: present).
    ``d_close`` in metres; 0 gives the paper's "no neighbours" case (only A_0).
    """
    if hops < 0:
        raise ValueError(f"hops must be >= 0, got {hops}")
    hop = hop_distance(pos, present, d_close, hops, real)
    ks = torch.arange(hops + 1, device=pos.device)
    adj = (hop[:, None, :, :] == ks[None, :, None, None]).to(torch.float32)
    return normalise(adj, norm, alpha).to(torch.float32)
