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

from grip_lightning.data.graph import GraphConfig


@dataclass
class SceneBatch:
    """A batch of B scenes padded to N agent slots and T = history + future steps.

    pos:        (B, N, T, 2) float32 metres, scene frame (relative to origin, rotated); 0 where invalid
    valid:      (B, N, T) bool, agent observed at that step
    agent_mask: (B, N) bool, slot holds a real agent (False = padding)
    scored:     (B, N) bool, agent present at the last observed step (official scoring set)
    agent_type: (B, N) int64, ApolloScape type 1..5 (0 for padding)
    agent_id:   (B, N) int64, original object id (-1 for padding)
    adjacency:  (B, K, N, N) float32, normalised fixed graph, K = hops + 1 (A0 = self)
    origin:     (B, 2) float64 world coordinates of the scene frame's origin
    rotation:   (B,) float32 radians the scene was rotated by (0 without augmentation)
    scene_id:   (B,) int64
    history:    number of observed steps (the rest of T is future)
    graph:      the settings ``adjacency`` was built with (re-splits rebuild it the same way)
    heading:    (B, N, T) float32 radians in the scene frame (rotation added), 0 where
                invalid; None when the data has no heading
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
                    "(a heading input needs a `heading` column in the prepared data)"
                )
            out[name] = value
        return out

    @property
    def fut_pos(self) -> Tensor:
        return self.pos[:, :, self.history :]

    @property
    def fut_valid(self) -> Tensor:
        return self.valid[:, :, self.history :]

    def to(self, device: torch.device | str) -> SceneBatch:
        """Move every tensor (Lightning calls this through ``transfer_batch_to_device``)."""
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v.to(device) if isinstance(v, Tensor) else v
        return SceneBatch(**kw)

    def to_world(self, pos: Tensor) -> Tensor:
        """Scene-frame positions (B, N, S, 2) -> world coordinates, float64."""
        c, s = torch.cos(self.rotation.double()), torch.sin(self.rotation.double())
        p = pos.double()
        # undo rotation R(theta): world = R(-theta) p + origin
        x = c[:, None, None] * p[..., 0] + s[:, None, None] * p[..., 1]
        y = -s[:, None, None] * p[..., 0] + c[:, None, None] * p[..., 1]
        return torch.stack([x, y], dim=-1) + self.origin[:, None, None, :]
