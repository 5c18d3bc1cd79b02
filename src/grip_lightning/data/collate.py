"""SceneCollator: scene indices of a split -> a padded SceneBatch with the fixed graph.

Its own module (no Lightning import) so prediction and evaluation start fast; the
DataModule wraps it for training.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from grip_lightning.data.batch import SceneBatch
from grip_lightning.data.contract import SceneArrays
from grip_lightning.data.graph import GraphConfig


class SceneCollator:
    """Builds a SceneBatch from scene indices of one split.

    ``graph``: slots per scene (``max_agents``) and the fixed graph's settings; ``rotate_p``:
    probability of a random rotation of each scene about its origin (training only).
    """

    def __init__(
        self, arrays: SceneArrays, graph: GraphConfig | None = None, rotate_p: float = 0.0
    ) -> None:
        if not 0.0 <= rotate_p <= 1.0:
            raise ValueError(f"rotate_p must be a probability in [0, 1], got {rotate_p}")
        self.a = arrays
        self.graph = graph or GraphConfig()
        self.rotate_p = rotate_p

    def __call__(self, indices: list[int] | np.ndarray, seed: int | None = None) -> SceneBatch:
        """Collate scenes ``indices``; ``seed`` fixes this batch's augmentation draws."""
        a = self.a
        idx = np.asarray(indices, dtype=np.int64)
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
        pos = torch.from_numpy(a.pos[src]).double()
        h = a.history
        last = valid[:, :, h - 1]
        # origin: mean of agents seen at the last observed step (else of all valid points)
        w_last = last.double()
        w_any = valid.double()
        sum_last = (pos[:, :, h - 1] * w_last[..., None]).sum(1)
        sum_any = (pos * w_any[..., None]).sum((1, 2))
        cnt_last = w_last.sum(1, keepdim=True)
        cnt_any = w_any.sum((1, 2))[:, None]
        origin = torch.where(
            cnt_last > 0, sum_last / cnt_last.clamp_min(1), sum_any / cnt_any.clamp_min(1)
        )
        rel = (pos - origin[:, None, None, :]) * valid[..., None]
        b = len(idx)
        rotation = torch.zeros(b, dtype=torch.float32)
        if self.rotate_p > 0:
            g = torch.Generator()
            if seed is None:
                g.seed()
            else:
                g.manual_seed(seed)
            on = torch.rand(b, generator=g) < self.rotate_p
            rotation = torch.where(on, torch.rand(b, generator=g) * (2 * math.pi), rotation)
            c = torch.cos(rotation.double())[:, None, None]
            s = torch.sin(rotation.double())[:, None, None]
            x, y = rel[..., 0], rel[..., 1]
            rel = torch.stack([c * x - s * y, s * x + c * y], dim=-1)
        rel = rel.float()
        mask_t = torch.from_numpy(mask)
        adjacency = self.graph.adjacency(rel[:, :, h - 1], last, real=mask_t)
        return SceneBatch(
            pos=rel,
            valid=valid,
            agent_mask=mask_t,
            scored=torch.from_numpy(a.scored[src] & mask),
            agent_type=torch.from_numpy(np.where(mask, a.agent_type[src], 0)),
            agent_id=torch.from_numpy(np.where(mask, a.agent_id[src], -1)),
            adjacency=adjacency,
            origin=origin,
            rotation=rotation,
            scene_id=torch.from_numpy(a.scene_id[idx]),
            history=h,
            graph=self.graph,
        )
