"""The fixed interaction graph of GRIP++, built for a whole padded batch at once.

A_0 = I (each agent's own temporal edge), A_k[i, j] = 1 when the shortest path from i to j in
the "closer than D_close at the last observed step" graph has k edges (k = 1..hops). Agents
absent at that step, and padded slots, get no edges but their own A_0 entry (padding: none).
Normalisation: ``paper`` = Λ^-1/2 A Λ^-1/2 with Λ_ii = Σ_k A_ik + α, each hop on its own;
``authors`` = the authors' code: the column degrees of the combined I + A_1 + ... + A_hops
divide every hop's matrix (one normalisation, then split per hop); ``column_per_hop`` =
A_k · diag(1 / column degree of A_k), each hop on its own (0 for empty columns). The old
name ``column`` means ``column_per_hop`` (it was never the authors' rule).

``GraphConfig`` is the one home of these settings: the DataModule, the collator, the
Predictor and the export metadata all take theirs from it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

GraphNorm = Literal["paper", "authors", "column_per_hop", "column"]
GRAPH_NORMS = ("paper", "authors", "column_per_hop", "column")


@dataclass(frozen=True)
class GraphConfig:
    """How a scene becomes the model's graph input: which agents get slots, and the fixed
    graph over them. What a model was trained with travels with its checkpoint (the
    DataModule's hyper-parameters) and its exported file, so prediction rebuilds the same.

    Args:
        d_close: neighbour threshold in metres at the last observed step (0: no neighbours).
        hops: graph hops; the model sees K = hops + 1 matrices (paper 1, authors' code 2).
        graph_norm: ``paper`` (Λ^-1/2 A Λ^-1/2 with α), ``authors`` (column degrees of the
            combined hops) or ``column_per_hop`` (``column``: its old name).
        alpha: the paper's α in Λ_ii = Σ_k A_ik + α (keeps isolated agents finite).
        max_agents: slots kept per scene, scored agents first (the trainable graph's size);
            None keeps every agent.
        history_only: drop agents never observed in the history (invisible to the model).
    """

    d_close: float = 10.0
    hops: int = 1
    graph_norm: GraphNorm = "paper"
    alpha: float = 0.001
    max_agents: int | None = 120
    history_only: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.d_close) and self.d_close >= 0):
            raise ValueError(f"d_close must be a distance >= 0 in metres, got {self.d_close}")
        if isinstance(self.hops, bool) or not isinstance(self.hops, int) or self.hops < 0:
            raise ValueError(f"hops must be an integer >= 0, got {self.hops!r}")
        if self.graph_norm not in GRAPH_NORMS:
            raise ValueError(f"graph_norm must be one of {', '.join(GRAPH_NORMS)}, got "
                             f"{self.graph_norm!r}")
        if not (math.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"alpha must be > 0, got {self.alpha}")
        if self.max_agents is not None and self.max_agents < 1:
            raise ValueError(f"max_agents must be >= 1 (or None), got {self.max_agents}")

    @property
    def k(self) -> int:
        """Number of graph matrices (A_0 = self, A_1 .. A_hops)."""
        return self.hops + 1

    @classmethod
    def from_hparams(cls, hp: dict[str, Any] | None) -> GraphConfig:
        """Pick the graph keys out of a dict (``ScenesDataModule`` hyper-parameters, export
        metadata); missing keys keep their defaults."""
        hp = hp or {}
        return cls(**{f.name: hp[f.name] for f in fields(cls) if f.name in hp})

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def adjacency(self, pos: Tensor, present: Tensor, real: Tensor | None = None) -> Tensor:
        """``fixed_adjacency`` with these settings (B, K, N, N)."""
        return fixed_adjacency(pos, present, self.d_close, self.hops, self.graph_norm,
                               self.alpha, real=real)

    def scene_adjacency(self, pos: np.ndarray, present: np.ndarray,
                        real: np.ndarray) -> np.ndarray:
        """``scene_adjacency`` (numpy, (B, K, N, N)) with these settings."""
        return scene_adjacency(pos, present, real, self.d_close, self.hops, self.graph_norm,
                               self.alpha)


def hop_distance(
    pos: Tensor, present: Tensor, d_close: float, hops: int, real: Tensor | None = None
) -> Tensor:
    """Shortest hop count between agents, (B, N, N) int64; ``hops + 1`` means unreachable.

    pos: (B, N, 2) positions at the last observed step; present: (B, N) bool, seen at that
    step (only those get neighbours); real: (B, N) bool, non-padding slots (they keep their
    self edge); defaults to ``present``. The hop layers of :func:`adjacency_layers`, counted.
    """
    real = present if real is None else real
    layers = adjacency_layers(pos.cpu().numpy(), present.cpu().numpy(), real.cpu().numpy(),
                              d_close, hops)
    hop = np.full(layers.shape[:1] + layers.shape[2:], hops + 1, dtype=np.int64)
    for k in range(hops, -1, -1):
        hop[layers[:, k]] = k
    return torch.from_numpy(hop).to(pos.device)


def adjacency_layers(pos: np.ndarray, present: np.ndarray, real: np.ndarray, d_close: float,
                     hops: int) -> np.ndarray:
    """(B, hops + 1, N, N) bool: A_k[v, w] = "w is k hops from v" (A_0: the real slots'
    self edges), in numpy: a scene is a few dozen agents, where a torch op's dispatch costs
    more than its arithmetic (the one-scene path builds its graph here too). Distances in
    float64; a hop beyond the first is a float32 product in torch, not numpy's BLAS (its
    own thread pool would contend with torch's)."""
    b, n, _ = pos.shape
    p = pos.astype(np.float64)
    dx = p[:, :, None, 0] - p[:, None, :, 0]
    dy = p[:, :, None, 1] - p[:, None, :, 1]
    direct = (np.sqrt(dx * dx + dy * dy) < d_close) & present[:, :, None] & present[:, None, :]
    layers = np.zeros((b, hops + 1, n, n), dtype=bool)
    diag = np.arange(n)
    layers[:, 0, diag, diag] = real
    reach = layers[:, 0]  # reachable within k hops (including self)
    step = torch.from_numpy(direct.astype(np.float32)) if hops > 1 else None
    for k in range(1, hops + 1):
        if k == 1:  # reach is the real slots' identity: its product is direct's real rows
            more = direct & real[:, :, None]
        else:
            more = (torch.from_numpy(reach.astype(np.float32)) @ step).numpy() > 0
        reach_next = reach | more
        layers[:, k] = reach_next & ~reach
        reach = reach_next
    return layers


def normalise(adj: np.ndarray, norm: GraphNorm, alpha: float = 0.001) -> np.ndarray:
    """Normalise stacked 0/1 adjacencies (B, K, N, N) float32, in float32."""
    if norm == "paper":
        inv = np.float32(1.0) / np.sqrt(adj.sum(-1) + np.float32(alpha))  # Λ_ii = Σ_k A_ik + α
        return inv[..., :, None] * adj * inv[..., None, :]
    if norm in ("column_per_hop", "column"):
        col = adj.sum(-2)  # (B, K, N): each hop's own column degrees
    elif norm == "authors":
        col = adj.sum((-3, -2))[..., None, :]  # (B, 1, N): of I + A_1 + ... + A_hops
    else:
        raise ValueError(f"graph norm must be one of {', '.join(GRAPH_NORMS)}, got {norm!r}")
    inv = np.where(col > 0, np.float32(1.0) / np.maximum(col, np.float32(1e-12)),
                   np.float32(0.0))
    return adj * inv[..., None, :]


def scene_adjacency(pos: np.ndarray, present: np.ndarray, real: np.ndarray, d_close: float,
                    hops: int = 1, norm: GraphNorm = "paper", alpha: float = 0.001
                    ) -> np.ndarray:
    """The normalised fixed graph (B, hops + 1, N, N) float32 of numpy inputs: the one
    implementation (:func:`fixed_adjacency` is its torch face)."""
    if hops < 0:
        raise ValueError(f"hops must be >= 0, got {hops}")
    if norm not in GRAPH_NORMS:
        raise ValueError(f"graph norm must be one of {', '.join(GRAPH_NORMS)}, got {norm!r}")
    layers = adjacency_layers(pos, present, real, d_close, hops)
    return np.ascontiguousarray(normalise(layers.astype(np.float32), norm, alpha),
                                dtype=np.float32)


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
    ``d_close`` in metres; 0 gives the paper's "no neighbours" case (only A_0). Built on the
    CPU (:func:`scene_adjacency`), returned on ``pos``'s device.
    """
    real = present if real is None else real
    adj = scene_adjacency(pos.detach().cpu().numpy(), present.cpu().numpy(),
                          real.cpu().numpy(), d_close, hops, norm, alpha)
    return torch.from_numpy(adj).to(pos.device)
