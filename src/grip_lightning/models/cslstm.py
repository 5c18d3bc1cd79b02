"""CS-LSTM: LSTM encoder-decoder with convolutional social pooling (Deo & Trivedi, CVPR-W 2018).

1. Encoders: the target's track and each neighbour's track, both relative to the target's
   last observed position, go through one shared embedding + LSTM (``TrackEncoder``).
2. Social tensor: neighbour encodings are placed on a 13 x 3 grid around the target (13
   longitudinal cells of 15 ft covering +-90 ft, 3 lanes: left, own, right), zeros where no
   vehicle is (``grid_cells``).
3. Convolutional social pooling: conv 3x3 -> conv 3x1 -> max-pool 2x1 (LeakyReLU between),
   flattened and concatenated with the target's dynamics embedding.
4. Decoder: an LSTM fed that context at every future step emits a bivariate Gaussian per step.
   With ``maneuvers`` (CS-LSTM(M)): softmax lateral (keep / left / right) and longitudinal
   (normal / braking) heads on the context, and the decoder also gets the one-hot maneuver.

Every agent observed at the last history step is a target with its own grid (one batched
pass: the pairs (target, neighbour-in-grid) are gathered once), so all agents get a real
forecast. Slot 0, the scene's centre vehicle, sees its full +-90 ft neighbourhood; the other
agents' grids are cut at the scene's edge (vehicles beyond the centre's +-90 ft are not in
the scene), so ``--data.score_on center`` gives the paper's comparison.

Frame: the grid assumes the road runs along +y with x growing to the right (NGSIM's
Local_X / Local_Y, ``rotate_p: 0``); a rotated scene would put neighbours in wrong cells.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from grip_lightning.models.config import (
    NetConfig,
    check_at_least,
    check_choice,
    check_positive,
    configured_by,
    setting,
)
from grip_lightning.models.lstm_parts import (
    CELL_LENGTH,
    GRID_LAT,
    GRID_LON,
    GRID_REACH,
    LANE_WIDTH,
    LAT_CLASSES,
    LON_CLASSES,
    GaussianDecoder,
    LossKind,
    TrackEncoder,
    masked_gaussian_loss,
    padded_gaussian,
    relative_track,
    target_slots,
    to_scene_frame,
)

GridLanes = Literal["offset", "lane_id"]


def grid_cells(pos: Tensor, present: Tensor, lane: Tensor | None = None) -> Tensor:
    """(B, N, N) int64: ``[b, i, j]`` = cell of agent j in agent i's grid, -1 if not in it.

    pos (B, N, 2) and present (B, N) at the last observed step; lane (B, N) lane ids there
    (1 = leftmost, < 1 unknown) or None. Cell = lon * 3 + lat. lon = round(dy / 15 ft) + 6
    for |dy| <= 90 ft (inclusive, as the NGSIM scenes are: a vehicle exactly 90 ft away is
    in the edge cell 0 or 12). lat = 0 left, 1 own, 2 right lane: from the lane ids when
    both are known, else from the lateral offset in 12 ft lane widths (round(dx / 12 ft),
    x grows to the right). The agent itself and agents not present are never in the grid.
    """
    n = pos.shape[1]
    d = pos.unsqueeze(1) - pos.unsqueeze(2)  # [b, i, j] = pos_j - pos_i
    lon = torch.floor(d[..., 1] / CELL_LENGTH + 0.5).long() + GRID_LON // 2
    lat = torch.floor(d[..., 0] / LANE_WIDTH + 0.5).long()
    if lane is not None:
        li, lj = lane.unsqueeze(2), lane.unsqueeze(1)
        lat = torch.where((li >= 1) & (lj >= 1), lj - li, lat)
    eye = torch.eye(n, dtype=torch.bool, device=pos.device)
    ok = (present.unsqueeze(2) & present.unsqueeze(1) & ~eye
          & (d[..., 1].abs() <= GRID_REACH + 1e-4) & (lat.abs() <= GRID_LAT // 2))
    cell = lon.clamp(0, GRID_LON - 1) * GRID_LAT + lat + GRID_LAT // 2
    return torch.where(ok, cell, -1)


def _check_labels(name: str, value: Tensor, classes: int, shape: torch.Size) -> Tensor:
    if value.shape != shape:
        raise ValueError(f"{name} must have shape {tuple(shape)} (B, N), got {tuple(value.shape)}")
    if value.dtype.is_floating_point or value.dtype == torch.bool:
        raise ValueError(f"{name} must be an integer tensor, got {value.dtype}")
    if bool(((value < -1) | (value >= classes)).any()):
        raise ValueError(f"{name} must be -1 (unknown) or 0..{classes - 1}, "
                         f"got values {sorted(set(value.unique().tolist()))}")
    return value.long()


@dataclass(frozen=True)
class CSLSTMConfig(NetConfig):
    """CS-LSTM's settings; the defaults are the paper's sizes (NGSIM, 5 Hz)."""

    history: int = setting(15, "observed steps (nominal: any Th works)")
    future: int = setting(25, "decoded steps")
    maneuvers: bool = setting(False, "CS-LSTM(M): decode per maneuver class")
    grid_lanes: GridLanes = setting(
        "offset", "offset: neighbours placed in lanes by lateral offset (12 ft lanes); "
        "lane_id: by the batch's lane ids, the offset where one is unknown")
    embedding: int = setting(32, "track embedding width")
    encoder_hidden: int = setting(64, "encoder LSTM width")
    dyn_embedding: int = setting(32, "dynamics embedding width")
    soc_conv: int = setting(64, "channels of the first social convolution")
    conv_3x1: int = setting(16, "channels of the 3x1 social convolution")
    decoder_hidden: int = setting(128, "decoder LSTM width")
    position_scale: float = setting(10.0, "metres: relative positions are divided by it")

    def __post_init__(self) -> None:
        check_choice(self, "grid_lanes", ("offset", "lane_id"))
        check_at_least(self, 1, "history", "future", "embedding", "encoder_hidden",
                       "dyn_embedding", "soc_conv", "conv_3x1", "decoder_hidden")
        check_positive(self, "position_scale")


@configured_by(CSLSTMConfig)
class CSLSTM(nn.Module):
    """CS-LSTM; ``maneuvers=True`` is CS-LSTM(M). Defaults are the paper's sizes: embedding
    32, encoder 64, dynamics embedding 32, social conv 64 -> 16 channels, decoder 128.

    ``grid_lanes``: ``offset`` places neighbours in lanes by their lateral offset (12 ft
    lanes); ``lane_id`` reads the batch's ``lane`` (B, N, T) at the last observed step
    (``extra_inputs``) and falls back to the offset for a pair where either id is unknown.

    Maneuvers: ``forward`` (and ``gaussian``) decode the most probable combination (argmax
    lateral, argmax longitudinal), the paper's RMSE protocol; ``gaussian_all`` gives all 6
    (index lon * 3 + lat). ``training_loss`` decodes the true maneuver (the batch's
    ``lat_maneuver`` / ``lon_maneuver``, written by ``grip prepare ngsim``: the rule has one
    home, ``data.contract.maneuver_labels``) and, in the NLL phase, adds
    the classifiers' cross-entropy; an agent with an unknown (-1) label gets no
    classification term and is decoded at its most probable maneuver.
    """

    def __init__(self, config: CSLSTMConfig | None = None, /, **settings: Any) -> None:
        super().__init__()
        cfg = self.config = CSLSTMConfig.build(config, **settings)
        self.init_args = cfg.as_dict()  # plain data: checkpoints rebuild the net from it
        maneuvers, grid_lanes = cfg.maneuvers, cfg.grid_lanes
        embedding, encoder_hidden, dyn_embedding = (cfg.embedding, cfg.encoder_hidden,
                                                    cfg.dyn_embedding)
        soc_conv, conv_3x1, decoder_hidden = cfg.soc_conv, cfg.conv_3x1, cfg.decoder_hidden
        self.history = cfg.history
        self.future = cfg.future
        self.maneuvers = maneuvers
        self.grid_lanes = grid_lanes
        self.position_scale = cfg.position_scale
        # batch fields forward() reads beyond the shared four / training_loss may read
        self.extra_inputs: tuple[str, ...] = ("lane",) if grid_lanes == "lane_id" else ()
        self.train_inputs: tuple[str, ...] = (
            ("lat_maneuver", "lon_maneuver") if maneuvers else ())
        act = nn.LeakyReLU(0.1)
        self.encoder = TrackEncoder(3, embedding, encoder_hidden)
        self.dyn = nn.Sequential(nn.Linear(encoder_hidden, dyn_embedding), act)
        self.social = nn.Sequential(  # (M, C, 13, 3) -> (M, conv_3x1, 5, 1)
            nn.Conv2d(encoder_hidden, soc_conv, 3), act,
            nn.Conv2d(soc_conv, conv_3x1, (3, 1)), act,
            nn.MaxPool2d((2, 1), padding=(1, 0)),
        )
        context = conv_3x1 * ((GRID_LON - 4) // 2 + 1) + dyn_embedding
        self.context_channels = context
        if maneuvers:
            self.lat_head = nn.Linear(context, LAT_CLASSES)
            self.lon_head = nn.Linear(context, LON_CLASSES)
        self.decoder = GaussianDecoder(
            context + (LAT_CLASSES + LON_CLASSES if maneuvers else 0), decoder_hidden)

    # -- encoding ----------------------------------------------------------------------------
    def _lane_now(self, lane: Tensor | None, shape: torch.Size) -> Tensor | None:
        """The lane ids (B, N) at the last observed step, checked; None in ``offset`` mode."""
        if self.grid_lanes == "offset":
            return None
        if lane is None:
            raise ValueError("grid_lanes='lane_id': forward needs the `lane` input (B, N, T); "
                             "use grid_lanes='offset' for data without lane ids")
        b, n, th = shape
        if lane.dim() != 3 or lane.shape[:2] != (b, n) or lane.shape[2] < th:
            raise ValueError(f"lane must be (B, N, T >= {th}) = ({b}, {n}, ...), "
                             f"got {tuple(lane.shape)}")
        if lane.dtype.is_floating_point or lane.dtype == torch.bool:
            raise ValueError(f"lane must be integer lane ids, got {lane.dtype}")
        return lane[:, :, th - 1]

    def _encode(self, hist_pos: Tensor, hist_valid: Tensor, agent_mask: Tensor,
                lane: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """Targets' flat slots idx (M,), anchors (M, 2) and context vectors (M, C)."""
        b, n, th, _ = hist_pos.shape
        lane_now = self._lane_now(lane, hist_valid.shape)
        idx = target_slots(hist_valid, agent_mask)
        m = idx.numel()
        if m == 0:  # nothing to forecast (no agent at the last step): no rows to run
            return idx, hist_pos.new_zeros(0, 2), hist_pos.new_zeros(0, self.context_channels)
        pos = hist_pos.reshape(b * n, th, 2)
        valid = hist_valid.reshape(b * n, th)
        anchor = pos[:, -1]
        present = agent_mask & hist_valid[:, :, -1]
        cells = grid_cells(hist_pos[:, :, -1], present, lane_now)
        pb, pi, pj = (cells >= 0).nonzero(as_tuple=True)
        tgt, nbr = pb * n + pi, pb * n + pj
        tracks = torch.cat([
            relative_track(pos[idx], valid[idx], anchor[idx], self.position_scale),
            relative_track(pos[nbr], valid[nbr], anchor[tgt], self.position_scale),
        ])
        enc = self.encoder(tracks)
        own, social = enc[:m], enc[m:]
        row_of = torch.full((b * n,), -1, dtype=torch.long, device=idx.device)
        row_of[idx] = torch.arange(m, device=idx.device)
        flat = row_of[tgt] * (GRID_LON * GRID_LAT) + cells[pb, pi, pj]
        cells_total = m * GRID_LON * GRID_LAT
        grid = enc.new_zeros(cells_total, enc.shape[1]).index_add_(0, flat, social)
        ones = torch.ones_like(flat, dtype=enc.dtype)
        count = enc.new_zeros(cells_total).index_add_(0, flat, ones)
        grid = grid / count.clamp_min(1).unsqueeze(1)  # two vehicles in one cell: their mean
        grid = grid.view(m, GRID_LON, GRID_LAT, -1).permute(0, 3, 1, 2)
        context = torch.cat([self.social(grid).flatten(1), self.dyn(own)], dim=-1)
        return idx, anchor[idx], context

    def _decode(self, context: Tensor, anchor: Tensor, lat: Tensor | None = None,
                lon: Tensor | None = None) -> Tensor:
        """Scene-frame Gaussians (M, Tf, 5), conditioned on maneuver classes (M,) if any."""
        if self.maneuvers:
            assert lat is not None and lon is not None
            context = torch.cat([context, F.one_hot(lat, LAT_CLASSES).to(context.dtype),
                                 F.one_hot(lon, LON_CLASSES).to(context.dtype)], dim=-1)
        params = self.decoder(context, self.future)
        return to_scene_frame(params, anchor, self.position_scale)

    def _logits(self, context: Tensor) -> tuple[Tensor, Tensor]:
        return self.lat_head(context), self.lon_head(context)

    # -- outputs -----------------------------------------------------------------------------
    def gaussian(self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor,
                 agent_mask: Tensor, lane: Tensor | None = None) -> Tensor:
        """(B, N, Tf, 5) scene-frame (mu_x, mu_y, sigma_x, sigma_y, rho) in metres; with
        maneuvers: of the most probable one. Non-targets: held, sigma 1, rho 0."""
        idx, anchor, context = self._encode(hist_pos, hist_valid, agent_mask, lane)
        if self.maneuvers:
            lat_logits, lon_logits = self._logits(context)
            params = self._decode(context, anchor, lat_logits.argmax(-1), lon_logits.argmax(-1))
        else:
            params = self._decode(context, anchor)
        return padded_gaussian(params, idx, hist_pos, hist_valid, agent_mask, self.future)

    def gaussian_all(self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor,
                     agent_mask: Tensor, lane: Tensor | None = None) -> Tensor:
        """(B, N, 6, Tf, 5): the Gaussians of all maneuver combinations (index lon * 3 + lat);
        CS-LSTM(M) only."""
        if not self.maneuvers:
            raise ValueError("gaussian_all needs maneuvers=True (CS-LSTM(M))")
        idx, anchor, context = self._encode(hist_pos, hist_valid, agent_mask, lane)
        m = idx.numel()
        combos = torch.arange(LAT_CLASSES * LON_CLASSES, device=idx.device)
        lat = (combos % LAT_CLASSES).repeat(m)
        lon = (combos // LAT_CLASSES).repeat(m)
        k = combos.numel()
        params = self._decode(context.repeat_interleave(k, 0), anchor.repeat_interleave(k, 0),
                              lat, lon).view(m, k * self.future, 5)
        out = padded_gaussian(params, idx, hist_pos, hist_valid, agent_mask, k * self.future)
        return out.view(*agent_mask.shape, k, self.future, 5)

    def maneuver_probs(self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor,
                       agent_mask: Tensor, lane: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Softmax lateral (B, N, 3) and longitudinal (B, N, 2) probabilities; 0 for
        agents that are not forecast. CS-LSTM(M) only."""
        if not self.maneuvers:
            raise ValueError("maneuver_probs needs maneuvers=True (CS-LSTM(M))")
        idx, _, context = self._encode(hist_pos, hist_valid, agent_mask, lane)
        b, n = agent_mask.shape
        out = []
        for logits in self._logits(context):
            full = logits.new_zeros(b * n, logits.shape[1]).index_copy(0, idx, logits.softmax(-1))
            out.append(full.view(b, n, -1))
        return out[0], out[1]

    def forward(self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor,
                agent_mask: Tensor, lane: Tensor | None = None) -> Tensor:
        """(B, N, Th, 2), (B, N, Th), (B, K, N, N) unused, (B, N) -> (B, N, Tf, 2) means
        (CS-LSTM(M): of the most probable maneuver). ``lane``: with ``grid_lanes='lane_id'``."""
        return self.gaussian(hist_pos, hist_valid, adjacency, agent_mask, lane)[..., :2]

    def training_loss(self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor,
                      agent_mask: Tensor, *, fut_pos: Tensor, fut_mask: Tensor,
                      kind: LossKind = "nll", lane: Tensor | None = None,
                      lat_maneuver: Tensor | None = None,
                      lon_maneuver: Tensor | None = None) -> Tensor:
        """Masked mean NLL (``nll``) or squared error (``mse``) over ``fut_mask`` (B, N, Tf);
        with maneuvers the decoder gets the true maneuver and ``nll`` adds the lateral and
        longitudinal cross-entropies (the paper: none while pre-training with MSE)."""
        idx, anchor, context = self._encode(hist_pos, hist_valid, agent_mask, lane)
        if idx.numel() == 0:  # a batch without targets: a zero that still has a graph
            return sum(p.sum() for p in self.parameters()) * 0.0
        present = agent_mask & hist_valid[:, :, -1]
        mask = fut_mask & present.unsqueeze(-1)
        if not self.maneuvers:
            params = self._decode(context, anchor)
            full = padded_gaussian(params, idx, hist_pos, hist_valid, agent_mask, self.future)
            return masked_gaussian_loss(full, fut_pos, mask, kind)
        shape = agent_mask.shape
        if lat_maneuver is None or lon_maneuver is None:
            raise ValueError("CS-LSTM(M) trains on maneuver labels (lat_maneuver, "
                             "lon_maneuver) and this data has none: prepare it with "
                             "`grip prepare ngsim` (they are computed there)")
        lat_t = _check_labels("lat_maneuver", lat_maneuver, LAT_CLASSES, shape).reshape(-1)[idx]
        lon_t = _check_labels("lon_maneuver", lon_maneuver, LON_CLASSES, shape).reshape(-1)[idx]
        lat_logits, lon_logits = self._logits(context)
        lat_use = torch.where(lat_t >= 0, lat_t, lat_logits.detach().argmax(-1))
        lon_use = torch.where(lon_t >= 0, lon_t, lon_logits.detach().argmax(-1))
        params = self._decode(context, anchor, lat_use, lon_use)
        full = padded_gaussian(params, idx, hist_pos, hist_valid, agent_mask, self.future)
        loss = masked_gaussian_loss(full, fut_pos, mask, kind)
        if kind == "nll":
            for logits, target in ((lat_logits, lat_t), (lon_logits, lon_t)):
                known = target >= 0
                if bool(known.any()):
                    loss = loss + F.cross_entropy(logits[known], target[known])
        return loss
