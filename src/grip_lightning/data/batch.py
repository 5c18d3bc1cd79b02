"""The batch every model and metric consumes: padded scenes as plain tensors.

One home for the padded layout, so models, metrics and plots agree on it. Positions are
relative to each scene's origin (the mean of its agents at the last observed step), which
keeps float32 exact to well under a millimetre; ``origin`` (float64) restores world
coordinates, after undoing ``rotation`` when augmentation rotated the scene.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from grip_lightning.data.contract import (
    BRAKING_RATIO,
    LAT_KEEP,
    LAT_LEFT,
    LAT_RIGHT,
    LON_BRAKING,
    LON_NORMAL,
    UNKNOWN,
    label_steps,
)
from grip_lightning.data.graph import GraphConfig
from grip_lightning.util.rotation import turn_xy


def rotate(pos: Tensor, angle: Tensor, inverse: bool = False) -> Tensor:
    """Points ``pos`` (B, ..., 2) turned about the origin by ``angle`` (B,) radians, one angle
    per scene: R(angle) p, counter-clockwise (x, y) -> (c x - s y, s x + c y); ``inverse``:
    R(-angle) p, which undoes it. The one rotation of ``grip_lightning.data``: the collator's
    augmentation, :meth:`SceneBatch.to_world` and :meth:`SceneBatch.split_labels`. cos and
    sin are taken in float64 (the result is float64 for float32 or float64 ``pos``)."""
    shape = (*angle.shape, *(1,) * (pos.dim() - 2))
    c = torch.cos(angle.double()).reshape(shape)
    s = torch.sin(angle.double()).reshape(shape)
    if inverse:
        s = -s
    return torch.stack(turn_xy(pos[..., 0], pos[..., 1], c, s), dim=-1)


def maneuver_labels_t(
    lane: Tensor, y: Tensor, valid: Tensor, history: int, dt_seconds: float
) -> tuple[Tensor, Tensor]:
    """:func:`grip_lightning.data.contract.maneuver_labels` on tensors of any leading shape
    (``(..., T)`` in, ``(...)`` int64 out), on their device: the same rule, step for step."""
    t = valid.shape[-1]
    steps = torch.arange(t, device=valid.device)
    unknown = torch.full(valid.shape[:-1], UNKNOWN, dtype=torch.int64, device=valid.device)
    if history < 1 or t == 0:
        return unknown, unknown.clone()
    k_lat, k_hist, k_fut = label_steps(dt_seconds)
    lane = lane.long()
    t0 = torch.where(valid[..., :history], steps[:history], -1).amax(-1)
    seen = t0 >= 0
    t0c = t0.clamp_min(0)
    rel = steps - t0c[..., None]
    known = valid & (lane >= 1)

    def at(v: Tensor, i: Tensor) -> Tensor:
        return torch.gather(v, -1, i[..., None]).squeeze(-1)

    def last_in(ok: Tensor) -> tuple[Tensor, Tensor]:
        i = torch.where(ok, steps, -1).amax(-1)
        return i.clamp_min(0), i >= 0

    def first_in(ok: Tensor) -> tuple[Tensor, Tensor]:
        i = torch.where(ok, steps, t).amin(-1)
        return i.clamp_max(t - 1), i < t

    lane0 = at(lane, t0c)
    later, has_later = last_in(known & (rel > 0) & (rel <= k_lat))
    earlier, has_earlier = first_in(known & (rel < 0) & (rel >= -k_lat))
    l_later, l_earlier = at(lane, later), at(lane, earlier)
    right = (has_later & (l_later > lane0)) | (has_earlier & (l_earlier < lane0))
    left = (has_later & (l_later < lane0)) | (has_earlier & (l_earlier > lane0))
    ok_lat = seen & (lane0 >= 1) & (has_later | has_earlier)
    lat = torch.where(right, LAT_RIGHT, torch.where(left, LAT_LEFT, LAT_KEEP))
    lat = torch.where(ok_lat, lat, unknown)

    fut, has_fut = last_in(valid & (rel > 0) & (rel <= k_fut))
    past, has_past = first_in(valid & (rel < 0) & (rel >= -k_hist))
    yy = y.double()
    y0 = at(yy, t0c)
    v_fut = (at(yy, fut) - y0) / (fut - t0c).clamp_min(1)
    v_hist = (y0 - at(yy, past)) / (t0c - past).clamp_min(1)
    ok_lon = seen & has_fut & has_past & (v_hist > 0)
    lon = torch.where(v_fut < BRAKING_RATIO * v_hist, LON_BRAKING, LON_NORMAL)
    return lat, torch.where(ok_lon, lon, unknown)


@dataclass
class SceneBatch:
    """A batch of B scenes padded to N agent slots and T = history + future steps.

    pos:        (B, N, T, 2) float32 metres, scene frame (relative to origin, rotated); 0
                where invalid
    valid:      (B, N, T) bool, agent observed at that step
    agent_mask: (B, N) bool, slot holds a real agent (False = padding)
    scored:     (B, N) bool, agent present at the last observed step (official scoring set)
    agent_type: (B, N) int64, ApolloScape type 1..5 (0 for padding)
    agent_id:   (B, N) int64, original object id (-1 for padding)
    adjacency:  (B, K, N, N) float32, normalised fixed graph, K = hops + 1 (A0 = self)
    origin:     (B, 2) float64 world coordinates of the scene frame's origin
    rotation:   (B,) float32 radians the scene was rotated by (0 without augmentation)
    mirrored:   (B,) bool, the scene's x negated after the rotation (the mirror
                augmentation, ``mirror_p``); None: none was
    scene_id:   (B,) int64
    history:    number of observed steps (the rest of T is future)
    graph:      the settings ``adjacency`` was built with (re-splits rebuild it the same way)
    heading:    (B, N, T) float32 radians in the scene frame (rotation added), 0 where
                invalid; None when the data has no heading
    agent_size: (B, N, 2) float32 length and width in metres (ApolloScape's object sizes),
                0 where unknown and in padding; None when the data has no sizes
    lane:       (B, N, T) int64 lane index (1 = leftmost), -1 where invalid, unknown or
                padding; None when the data has no lanes (only NGSIM has them)
    lat_maneuver: (B, N) int64 at each agent's last observed step: 0 keep lane, 1 left,
                2 right lane change, -1 unknown or padding; None without lanes
    lon_maneuver: (B, N) int64: 0 normal, 1 braking, -1 unknown or padding; None without
                lanes. Labels are world facts: a rotated scene keeps them; a re-split at
                another history recomputes the maneuvers there (:meth:`split_labels`)
    dt_seconds: the time step (the maneuver horizons are in seconds); None if not given
    """

    pos: Tensor
    valid: Tensor
    agent_mask: Tensor
    scored: Tensor
    agent_type: Tensor
    agent_id: Tensor
    adjacency: Tensor
    origin: Tensor
    rotation: Tensor
    scene_id: Tensor
    history: int
    graph: GraphConfig | None = None
    heading: Tensor | None = None
    agent_size: Tensor | None = None
    lane: Tensor | None = None
    lat_maneuver: Tensor | None = None
    lon_maneuver: Tensor | None = None
    dt_seconds: float | None = None
    mirrored: Tensor | None = None

    @property
    def future(self) -> int:
        return self.pos.shape[2] - self.history

    @property
    def hist_pos(self) -> Tensor:
        return self.pos[:, :, : self.history]

    @property
    def hist_valid(self) -> Tensor:
        return self.valid[:, :, : self.history]

    @property
    def hist_heading(self) -> Tensor | None:
        return None if self.heading is None else self.heading[:, :, : self.history]

    def net_inputs(self, names: tuple[str, ...] | list[str]) -> dict[str, Tensor]:
        """The extra inputs a net declares (its ``extra_inputs``), by batch attribute name."""
        out = {}
        for name in names:
            value = getattr(self, name, None)
            if value is None:
                raise ValueError(
                    f"the model reads {name!r} but this data has none "
                    "(a heading input needs a `heading` column in the prepared data, a size "
                    "input the `length` and `width` columns (`grip prepare apolloscape`); lane "
                    "and maneuver inputs need NGSIM's labels from `grip prepare ngsim`)"
                )
            out[name] = value
        return out

    @property
    def fut_pos(self) -> Tensor:
        return self.pos[:, :, self.history :]

    @property
    def fut_valid(self) -> Tensor:
        return self.valid[:, :, self.history :]

    def split_labels(self, history: int) -> dict[str, Tensor | None]:
        """``lane`` / ``lat_maneuver`` / ``lon_maneuver`` of this batch re-split at
        ``history`` observed steps with the same future length (the view of the training
        split views: steps ``:history + future``, padded as unobserved past the window's end):
        lanes cut and padded with -1, maneuvers recomputed at the new last observed step.
        All None when the batch has no lanes; pass them to ``dataclasses.replace``."""
        if self.lane is None:
            return {"lane": None, "lat_maneuver": None, "lon_maneuver": None}
        if self.dt_seconds is None:
            raise ValueError("re-splitting maneuver labels needs the batch's dt_seconds")
        steps = self.pos.shape[2]
        end = history + self.future
        pad = max(end - steps, 0)
        lane = torch.nn.functional.pad(self.lane[:, :, :end], (0, pad), value=UNKNOWN)
        valid = torch.nn.functional.pad(self.valid[:, :, :end], (0, pad))
        pos = self.pos[:, :, :end].double()
        # along the road = world y: undo the scene rotation (differences only, no origin)
        y = torch.nn.functional.pad(rotate(pos, self.rotation, inverse=True)[..., 1], (0, pad))
        lat, lon = maneuver_labels_t(lane, y, valid & self.agent_mask[:, :, None], history,
                                     self.dt_seconds)
        pad_slot = ~self.agent_mask
        return {"lane": lane, "lat_maneuver": lat.masked_fill(pad_slot, UNKNOWN),
                "lon_maneuver": lon.masked_fill(pad_slot, UNKNOWN)}

    def to(self, device: torch.device | str) -> SceneBatch:
        """Move every tensor (Lightning calls this through ``transfer_batch_to_device``)."""
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v.to(device) if isinstance(v, Tensor) else v
        return SceneBatch(**kw)

    def to_world(self, pos: Tensor) -> Tensor:
        """Scene-frame positions (B, N, S, 2) -> world coordinates, float64."""
        p = pos.double()
        if self.mirrored is not None:  # undo the mirror first: it came after the turn
            sign = torch.where(self.mirrored, -1.0, 1.0).double()[:, None, None]
            p = torch.stack([sign * p[..., 0], p[..., 1]], dim=-1)
        # undo rotation R(theta): world = R(-theta) p + origin
        return rotate(p, self.rotation, inverse=True) + self.origin[:, None, None, :]
