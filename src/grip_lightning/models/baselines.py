"""Parameter-free reference predictors with the same forward signature as ``GripPP``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from grip_lightning.models.config import NetConfig, check_at_least, configured_by, setting
from grip_lightning.models.grip_pp import last_observed_position


@dataclass(frozen=True)
class ConstantVelocityConfig(NetConfig):
    """The constant-velocity baseline's settings (it has no parameters)."""

    history: int = setting(6, "observed steps (nominal)")
    future: int = setting(6, "extrapolated steps")

    def __post_init__(self) -> None:
        check_at_least(self, 1, "history", "future")


@configured_by(ConstantVelocityConfig)
class ConstantVelocity(nn.Module):
    """Extrapolate the last observed velocity from the last observed position.

    Velocity = p[Th-1] - p[Th-2] when both steps are valid, else 0 (the same definition as
    GRIP++'s decoder start). The anchor is the position at the latest valid history step.
    It has no parameters, so "training" it is a no-op; the empty buffer only lets ``.to()``
    and Lightning's device bookkeeping treat it like any other model.
    """

    def __init__(self, config: ConstantVelocityConfig | None = None, /,
                 **settings: Any) -> None:
        super().__init__()
        cfg = self.config = ConstantVelocityConfig.build(config, **settings)
        self.init_args = cfg.as_dict()  # plain data: checkpoints rebuild the net from it
        self.history = cfg.history
        self.future = cfg.future
        self.register_buffer("_device_anchor", torch.zeros(0), persistent=False)

    def forward(
        self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor, agent_mask: Tensor,
        need: Tensor | None = None,
    ) -> Tensor:
        """(B, N, Th, 2), (B, N, Th), (B, K, N, N) unused, (B, N) -> (B, N, Tf, 2).

        ``need`` is accepted for ``GripPP``'s signature; extrapolating every agent is cheap.
        """
        anchor = last_observed_position(hist_pos, hist_valid)
        if hist_pos.shape[2] >= 2:
            both = (hist_valid[:, :, -1] & hist_valid[:, :, -2]).to(hist_pos.dtype)
            vel = (hist_pos[:, :, -1] - hist_pos[:, :, -2]) * both.unsqueeze(-1)
        else:
            vel = torch.zeros_like(anchor)
        steps = torch.arange(1, self.future + 1, dtype=hist_pos.dtype, device=hist_pos.device)
        out = anchor.unsqueeze(2) + steps[None, None, :, None] * vel.unsqueeze(2)
        return out * agent_mask.to(out.dtype)[:, :, None, None]
