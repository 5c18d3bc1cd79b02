"""V-LSTM: the LSTM encoder-decoder on the target's own track (Deo & Trivedi's baseline).

Every agent observed at the last history step is forecast from its own history alone
(no interaction), which costs one encoder row per agent, so all of them get a forecast the
metrics can score (the scene's centre vehicle is slot 0; others are no different to it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from grip_lightning.models.config import (
    NetConfig,
    check_at_least,
    check_positive,
    configured_by,
    setting,
)
from grip_lightning.models.lstm_parts import (
    GaussianDecoder,
    LossKind,
    TrackEncoder,
    masked_gaussian_loss,
    padded_gaussian,
    relative_track,
    target_slots,
    to_scene_frame,
)


@dataclass(frozen=True)
class VLSTMConfig(NetConfig):
    """V-LSTM's settings; the defaults are the paper's sizes (NGSIM, 5 Hz)."""

    history: int = setting(15, "observed steps (nominal: any Th works)")
    future: int = setting(25, "decoded steps")
    embedding: int = setting(32, "track embedding width")
    encoder_hidden: int = setting(64, "encoder LSTM width")
    dyn_embedding: int = setting(32, "dynamics embedding width")
    decoder_hidden: int = setting(128, "decoder LSTM width")
    position_scale: float = setting(10.0, "metres: relative positions are divided by it")

    def __post_init__(self) -> None:
        check_at_least(self, 1, "history", "future", "embedding", "encoder_hidden",
                       "dyn_embedding", "decoder_hidden")
        check_positive(self, "position_scale")


@configured_by(VLSTMConfig)
class VLSTM(nn.Module):
    """Track -> embedding (32) -> LSTM encoder (64) -> dynamics embedding (32) -> LSTM
    decoder (128) -> a bivariate Gaussian per future step (the paper's sizes).

    Inputs are positions relative to the target's last observed position, over
    ``position_scale`` metres (plus the validity mask, so track gaps are no jumps).
    ``forward`` returns the Gaussian means; ``gaussian`` the full (mu, sigma, rho);
    ``training_loss`` the NLL / MSE ``GripModule`` minimises with ``loss: nll``.
    """

    def __init__(self, config: VLSTMConfig | None = None, /, **settings: Any) -> None:
        super().__init__()
        cfg = self.config = VLSTMConfig.build(config, **settings)
        self.init_args = cfg.as_dict()  # plain data: checkpoints rebuild the net from it
        self.history = cfg.history
        self.future = cfg.future
        self.position_scale = cfg.position_scale
        self.extra_inputs: tuple[str, ...] = ()
        self.encoder = TrackEncoder(3, cfg.embedding, cfg.encoder_hidden)
        self.dyn = nn.Sequential(nn.Linear(cfg.encoder_hidden, cfg.dyn_embedding),
                                 nn.LeakyReLU(0.1))
        self.decoder = GaussianDecoder(cfg.dyn_embedding, cfg.decoder_hidden)

    def gaussian(self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor,
                 agent_mask: Tensor) -> Tensor:
        """(B, N, Tf, 5) scene-frame (mu_x, mu_y, sigma_x, sigma_y, rho), metres.

        Agents not observed at the last history step (and padding) are held where last
        seen (0 in padding) with sigma 1, rho 0; the loss masks skip them.
        """
        b, n, th, _ = hist_pos.shape
        idx = target_slots(hist_valid, agent_mask)
        if idx.numel() == 0:  # nothing to forecast: every slot held (an LSTM wants rows)
            return padded_gaussian(hist_pos.new_zeros(0, self.future, 5), idx, hist_pos,
                                   hist_valid, agent_mask, self.future)
        pos = hist_pos.reshape(b * n, th, 2).index_select(0, idx)
        valid = hist_valid.reshape(b * n, th).index_select(0, idx)
        anchor = pos[:, -1]
        enc = self.encoder(relative_track(pos, valid, anchor, self.position_scale))
        params = self.decoder(self.dyn(enc), self.future)
        params = to_scene_frame(params, anchor, self.position_scale)
        return padded_gaussian(params, idx, hist_pos, hist_valid, agent_mask, self.future)

    def forward(self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor,
                agent_mask: Tensor) -> Tensor:
        """(B, N, Th, 2), (B, N, Th), (B, K, N, N) unused, (B, N) -> (B, N, Tf, 2) means."""
        return self.gaussian(hist_pos, hist_valid, adjacency, agent_mask)[..., :2]

    def training_loss(self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor,
                      agent_mask: Tensor, *, fut_pos: Tensor, fut_mask: Tensor,
                      kind: LossKind = "nll") -> Tensor:
        """Masked mean Gaussian NLL (``nll``) or squared error (``mse``) over ``fut_mask``
        (B, N, Tf): the hook ``GripModule`` calls for ``loss: nll``."""
        params = self.gaussian(hist_pos, hist_valid, adjacency, agent_mask)
        mask = fut_mask & (agent_mask & hist_valid[:, :, -1]).unsqueeze(-1)
        return masked_gaussian_loss(params, fut_pos, mask, kind)
