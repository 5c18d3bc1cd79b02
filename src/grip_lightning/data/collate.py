"""SceneCollator: scene indices of a split -> a padded SceneBatch with the fixed graph.

Its own module (no Lightning import) so prediction and evaluation start fast; the
DataModule wraps it for training.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
import torch
from torch import Tensor

from grip_lightning.data.batch import SceneBatch, rotate
from grip_lightning.data.contract import UNKNOWN, SceneArrays, maneuver_labels
from grip_lightning.data.graph import GraphConfig

Rotation = Literal["uniform", "quarter"]
ROTATIONS = get_args(Rotation)


class SceneCollator:
    """Builds a SceneBatch from scene indices of one split.

    ``graph``: slots per scene (``max_agents``) and the fixed graph's settings; ``rotate_p``:
    probability of a random rotation of each scene about its origin (training only), by any
    angle (``rotation="uniform"``) or by 90, 180 or 270 degrees (``"quarter"``);
    ``mirror_p``: probability of mirroring a scene (x -> -x about its origin, after its
    rotation; headings theta -> pi - theta), so the scenes a net learns from also come
    reflected. Not for data with lane labels (NGSIM): left and right would swap.
    """

    def __init__(
        self, arrays: SceneArrays, graph: GraphConfig | None = None, rotate_p: float = 0.0,
        rotation: Rotation = "uniform", mirror_p: float = 0.0,
    ) -> None:
        for name, p in (("rotate_p", rotate_p), ("mirror_p", mirror_p)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {p}")
        if mirror_p > 0 and arrays.lane is not None:
            raise ValueError("mirror_p: this data has lane labels (NGSIM), whose left and "
                             "right a mirror would swap; use mirror_p 0")
        if rotation not in ROTATIONS:
            raise ValueError(f"rotation must be one of {ROTATIONS}, got {rotation!r}")
        self.rotation = rotation
        self.a = arrays
        self.graph = graph or GraphConfig()
        self.rotate_p = rotate_p
        self.mirror_p = mirror_p

    def __call__(self, indices: list[int] | np.ndarray, seed: int | None = None,
                 history: int | None = None) -> SceneBatch:
        """Collate scenes ``indices``; ``seed`` fixes this batch's augmentation draws.

        ``history``: re-split each window at this many observed steps (the authors' split
        points, 1 .. T-1) instead of the prepared one; the future keeps its length, padded
        as unobserved past the window's end, and the graph, the origin and the scored set
        are taken at the new last observed step.

        Labels (NGSIM): ``lane`` -1 where invalid and in padding, maneuvers -1 in padding; a
        re-split recomputes the maneuvers at its last observed step; rotation leaves them be.

        The steps: :meth:`_gather` the scenes' agents into padded slots, :func:`_resplit`
        them at ``history``, centre them on :func:`scene_origin`, :meth:`_augment` (turn,
        mirror), then the fixed graph at the last observed step.
        """
        a = self.a
        steps = a.pos.shape[1]
        h = a.history if history is None else int(history)
        if not 1 <= h < steps:
            raise ValueError(f"history {h}: a split point must be in 1..{steps - 1}")
        idx = np.asarray(indices, dtype=np.int64)
        s = self._gather(idx)
        if h != a.history:
            _resplit(s, h, a.history, a.dt_seconds)
        last = s.valid[:, :, h - 1]
        origin = scene_origin(s.pos, s.valid, h)
        rel = (s.pos - origin[:, None, None, :]) * s.valid[..., None]
        rel, heading, rotation, mirrored = self._augment(rel, s.heading, s.valid, seed)
        rel = rel.float()
        mask_t = torch.from_numpy(s.mask)
        adjacency = self.graph.adjacency(rel[:, :, h - 1], last, real=mask_t)
        return SceneBatch(
            pos=rel,
            valid=s.valid,
            agent_mask=mask_t,
            scored=s.scored,
            agent_type=torch.from_numpy(np.where(s.mask, a.agent_type[s.src], 0)),
            agent_id=torch.from_numpy(np.where(s.mask, a.agent_id[s.src], -1)),
            adjacency=adjacency,
            origin=origin,
            rotation=rotation,
            mirrored=mirrored,
            scene_id=torch.from_numpy(a.scene_id[idx]),
            history=h,
            graph=self.graph,
            heading=heading,
            agent_size=None if a.agent_size is None else torch.from_numpy(
                np.where(s.mask[..., None], a.agent_size[s.src], 0.0).astype(np.float32)),
            lane=s.lane,
            lat_maneuver=s.lat,
            lon_maneuver=s.lon,
            dt_seconds=a.dt_seconds,
        )

    def _gather(self, idx: np.ndarray) -> _Slots:
        """The agents of scenes ``idx`` in padded slots (at most ``graph.max_agents`` each),
        as the split stores them."""
        a = self.a
        start = a.offsets[idx]
        n = a.offsets[idx + 1] - start
        if self.graph.max_agents is not None:
            # scored agents come first on disk, so a cap drops unscored neighbours only
            n = np.minimum(n, self.graph.max_agents)
        width = max(int(n.max(initial=0)), 1)
        slot = np.arange(width)
        mask = slot[None, :] < n[:, None]
        src = np.where(mask, start[:, None] + slot[None, :], 0)

        valid = torch.from_numpy(a.valid[src] & mask[:, :, None])
        # world metres in float64 (load_split's): the origin and the centring stay in
        # float64, and only the centred positions become float32 (UTM-sized x ~ 4.4e6 m
        # would lose up to 0.25 m as float32 before the centring)
        pos = torch.from_numpy(a.pos[src]).double()
        scored = torch.from_numpy(a.scored[src] & mask)
        heading = None if a.heading is None else torch.from_numpy(a.heading[src]) * valid
        lane = None if a.lane is None else \
            torch.from_numpy(a.lane[src].astype(np.int64)).masked_fill(~valid, UNKNOWN)
        lat, lon = (None if v is None else
                    torch.from_numpy(np.where(mask, v[src], UNKNOWN).astype(np.int64))
                    for v in (a.lat_maneuver, a.lon_maneuver))
        return _Slots(mask, src, valid, pos, scored, heading, lane, lat, lon)

    def _augment(
        self, rel: Tensor, heading: Tensor | None, valid: Tensor, seed: int | None
    ) -> tuple[Tensor, Tensor | None, Tensor, Tensor | None]:
        """The random turn (``rotate_p``), then the mirror (``mirror_p``), of each centred
        scene: (rel, heading, rotation, mirrored). One generator draws both, the turns
        first, so runs without a mirror draw as before it existed."""
        b = rel.shape[0]
        rotation = torch.zeros(b, dtype=torch.float32)
        g = None
        if self.rotate_p > 0 or self.mirror_p > 0:  # one generator for both draws
            g = torch.Generator()
            if seed is None:
                g.seed()
            else:
                g.manual_seed(seed)
        if self.rotate_p > 0:
            on = torch.rand(b, generator=g) < self.rotate_p  # drawn before the angles
            rotation = torch.where(on, self._draw_angles(b, g), rotation)
            rel = rotate(rel, rotation)
            if heading is not None:  # a heading turns with the scene
                heading = (heading + rotation[:, None, None]) * valid
        mirrored = None
        if self.mirror_p > 0:  # drawn after the turns: runs without it draw as before
            mirrored = torch.rand(b, generator=g) < self.mirror_p
            flip = mirrored[:, None, None]
            # after the turn: the batch's ``to_world`` undoes the mirror, then the turn
            rel = torch.stack([torch.where(flip, -rel[..., 0], rel[..., 0]), rel[..., 1]], -1)
            if heading is not None:
                heading = torch.where(flip, math.pi - heading, heading) * valid
        return rel, heading, rotation, mirrored

    def _draw_angles(self, b: int, g: torch.Generator | None) -> Tensor:
        """A turn for each of ``b`` scenes (float32 radians): any angle, or 90/180/270
        degrees (``rotation="quarter"``)."""
        if self.rotation == "quarter":
            turns = torch.randint(1, 4, (b,), generator=g).float()
            return turns * (math.pi / 2)
        return torch.rand(b, generator=g) * (2 * math.pi)


@dataclass
class _Slots:
    """A batch's agents in padded slots (B scenes x N slots), before centring: ``mask``
    real agents, ``src`` their rows in the split; positions in world metres (float64)."""

    mask: np.ndarray
    src: np.ndarray
    valid: Tensor
    pos: Tensor
    scored: Tensor
    heading: Tensor | None
    lane: Tensor | None
    lat: Tensor | None
    lon: Tensor | None


def _resplit(s: _Slots, h: int, history: int, dt_seconds: float | None) -> None:
    """Re-split the windows of ``s`` (prepared at ``history`` observed steps) at ``h``:
    steps ``:h + future``, padded as unobserved past the window's end; the scored set and
    the maneuver labels taken at the new last observed step (in place)."""
    steps = s.pos.shape[2]
    end = h + steps - history
    pad = max(end - steps, 0)
    s.valid = torch.nn.functional.pad(s.valid[:, :, :end], (0, pad))
    s.pos = torch.nn.functional.pad(s.pos[:, :, :end], (0, 0, 0, pad))
    s.scored = s.valid[:, :, h - 1].clone()
    if s.heading is not None:
        s.heading = torch.nn.functional.pad(s.heading[:, :, :end], (0, pad))
    s.lat = s.lon = None  # labels of the prepared split point do not hold here
    if s.lane is not None:  # world y, before any rotation: along the road
        s.lane = torch.nn.functional.pad(s.lane[:, :, :end], (0, pad), value=UNKNOWN)
        t = s.lane.shape[-1]
        lat_np, lon_np = maneuver_labels(
            s.lane.numpy().reshape(-1, t), s.pos[..., 1].numpy().reshape(-1, t),
            s.valid.numpy().reshape(-1, t), h, dt_seconds)
        s.lat = torch.from_numpy(lat_np.astype(np.int64)).reshape(s.mask.shape)
        s.lon = torch.from_numpy(lon_np.astype(np.int64)).reshape(s.mask.shape)


def scene_origin(pos: Tensor, valid: Tensor, h: int) -> Tensor:
    """(B, 2) float64: each scene's origin, the mean of its agents seen at the last observed
    step ``h - 1``, else (none seen there) of all its valid points."""
    w_last = valid[:, :, h - 1].double()
    w_any = valid.double()
    sum_last = (pos[:, :, h - 1] * w_last[..., None]).sum(1)
    sum_any = (pos * w_any[..., None]).sum((1, 2))
    cnt_last = w_last.sum(1, keepdim=True)
    cnt_any = w_any.sum((1, 2))[:, None]
    return torch.where(
        cnt_last > 0, sum_last / cnt_last.clamp_min(1), sum_any / cnt_any.clamp_min(1)
    )
