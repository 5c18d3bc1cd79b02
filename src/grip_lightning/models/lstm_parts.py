"""Shared parts of the LSTM baselines (``VLSTM``, ``CSLSTM``; Deo & Trivedi, CVPR-W 2018).

The pieces the paper's two LSTM models have in common: a track encoder (per-step input
embedding -> LSTM), a decoder that emits a bivariate Gaussian per future step, the masked
Gaussian NLL / MSE losses and the fallback maneuver labels. Positions enter relative to the
target's last observed position and divided by ``position_scale``, so the encoders see the
same numbers wherever the scene origin lies.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor, nn

from grip_lightning.models.grip_pp import last_observed_position

LossKind = Literal["nll", "mse"]

#: NGSIM geometry (the paper's grid): 12 ft lanes, 15 ft grid cells, +-90 ft around the target
FOOT = 0.3048
LANE_WIDTH = 12 * FOOT
CELL_LENGTH = 15 * FOOT
GRID_REACH = 90 * FOOT
GRID_LON = 13
GRID_LAT = 3
#: maneuver classes: lateral keep / left / right, longitudinal normal / braking
LAT_CLASSES = 3
LON_CLASSES = 2


def relative_track(hist_pos: Tensor, hist_valid: Tensor, ref: Tensor, scale: float) -> Tensor:
    """Encoder input (M, Th, 3): (p - ref) / scale and the validity mask, 0 where invalid.

    ``ref`` (M, 2) is the target's last observed position (for a neighbour too: the paper
    encodes neighbour tracks in the target's frame). The mask channel keeps a missing step
    from looking like a vehicle at the target's position.
    """
    mask = hist_valid.to(hist_pos.dtype).unsqueeze(-1)
    rel = (hist_pos - ref.unsqueeze(1)) / scale * mask
    return torch.cat([rel, mask], dim=-1)


class TrackEncoder(nn.Module):
    """Input embedding (Linear + LeakyReLU(0.1)) -> LSTM; returns the last hidden state.

    Shared by the target and (in CS-LSTM) its neighbours, as in the paper.
    """

    def __init__(self, in_channels: int = 3, embedding: int = 32, hidden: int = 64) -> None:
        super().__init__()
        self.embed = nn.Linear(in_channels, embedding)
        self.lstm = nn.LSTM(embedding, hidden, batch_first=True)
        self.act = nn.LeakyReLU(0.1)

    def forward(self, x: Tensor) -> Tensor:  # (M, Th, C) -> (M, hidden)
        _, (h, _) = self.lstm(self.act(self.embed(x)))
        return h[-1]


class GaussianDecoder(nn.Module):
    """LSTM decoder fed the context vector at every future step (the paper's decoder) and a
    linear head to the 5 bivariate Gaussian parameters per step.

    Output (M, Tf, 5): mu_x, mu_y (scaled, relative to the target), sigma_x, sigma_y (> 0,
    scaled) and rho in (-1, 1). ``log_sigma`` is clamped and rho kept 1e-3 away from +-1 so
    the NLL stays finite early in training.
    """

    def __init__(self, in_channels: int, hidden: int = 128) -> None:
        super().__init__()
        self.lstm = nn.LSTM(in_channels, hidden, batch_first=True)
        self.head = nn.Linear(hidden, 5)

    def forward(self, context: Tensor, future: int) -> Tensor:
        h, _ = self.lstm(context.unsqueeze(1).expand(-1, future, -1))
        raw = self.head(h)
        sigma = raw[..., 2:4].clamp(-8.0, 8.0).exp()
        rho = torch.tanh(raw[..., 4:5]) * (1 - 1e-3)
        return torch.cat([raw[..., :2], sigma, rho], dim=-1)


def to_scene_frame(params: Tensor, anchor: Tensor, scale: float) -> Tensor:
    """Decoder output (M, Tf, 5) -> the same Gaussian in scene-frame metres."""
    mu = anchor.unsqueeze(1) + params[..., :2] * scale
    return torch.cat([mu, params[..., 2:4] * scale, params[..., 4:5]], dim=-1)


def bivariate_nll(params: Tensor, target: Tensor) -> Tensor:
    """Negative log-likelihood (...,) of ``target`` (..., 2) under (..., 5) = (mu_x, mu_y,
    sigma_x, sigma_y, rho): log 2pi + log sx sy sqrt(1-rho^2) + z / (2 (1-rho^2))."""
    dx = (target[..., 0] - params[..., 0]) / params[..., 2]
    dy = (target[..., 1] - params[..., 1]) / params[..., 3]
    rho = params[..., 4]
    one_m = 1 - rho * rho
    z = dx * dx + dy * dy - 2 * rho * dx * dy
    return (math.log(2 * math.pi) + params[..., 2].log() + params[..., 3].log()
            + 0.5 * one_m.log() + z / (2 * one_m))


def masked_gaussian_loss(params: Tensor, target: Tensor, mask: Tensor,
                         kind: LossKind) -> Tensor:
    """Mean NLL (``nll``) or squared error of the mean (``mse``, the paper's pre-training)
    over the (agent, step) pairs in ``mask``; 0 when the mask is empty."""
    if kind == "nll":
        per = bivariate_nll(params, target)
    elif kind == "mse":
        per = (params[..., :2] - target).square().sum(-1)
    else:
        raise ValueError(f"loss kind must be 'nll' or 'mse', got {kind!r}")
    # where, not a product: a masked-out entry may be inf (an untrained sigma) and 0 * inf
    return torch.where(mask, per, 0.0).sum() / mask.sum().clamp_min(1)


def target_slots(hist_valid: Tensor, agent_mask: Tensor) -> Tensor:
    """Flat (B*N) indices of the agents the LSTM models forecast: real slots observed at
    the last history step (the scored set). The others have no current position to predict
    from and are held where last seen, as in ``GripPP``."""
    return (agent_mask & hist_valid[:, :, -1]).reshape(-1).nonzero().squeeze(1)


def padded_gaussian(params: Tensor, idx: Tensor, hist_pos: Tensor, hist_valid: Tensor,
                    agent_mask: Tensor, future: int) -> Tensor:
    """(M, Tf, 5) scene-frame Gaussians of the slots ``idx`` -> (B, N, Tf, 5): the other
    slots get mean = last observed position (0 in padding), sigma 1 m, rho 0."""
    b, n = agent_mask.shape
    held = last_observed_position(hist_pos, hist_valid) * agent_mask.unsqueeze(-1)
    out = torch.cat([held, torch.ones_like(held), torch.zeros_like(held[..., :1])], dim=-1)
    out = out.reshape(b * n, 1, 5).expand(b * n, future, 5)
    out = out.index_copy(0, idx, params.to(out.dtype))
    return out.view(b, n, future, 5)
