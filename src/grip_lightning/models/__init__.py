"""Trajectory predictors: GRIP++ and its baselines, all with one forward signature.

``forward(hist_pos, hist_valid, adjacency, agent_mask) -> (B, N, future, 2)`` positions in
the scene frame (see ``grip_lightning.data.batch.SceneBatch``). Nets with a Gaussian output
(``VLSTM``, ``CSLSTM``) also have ``training_loss``, which ``GripModule`` calls for
``loss: nll``.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from grip_lightning.models.authors_grip import AuthorsGRIP, AuthorsGRIPConfig
from grip_lightning.models.baselines import ConstantVelocity, ConstantVelocityConfig
from grip_lightning.models.cslstm import CSLSTM, CSLSTMConfig
from grip_lightning.models.grip_pp import GripPP, GripPPConfig, build_features
from grip_lightning.models.registry import MODELS, build_net, net_config, net_from_checkpoint
from grip_lightning.models.vlstm import VLSTM, VLSTMConfig


def build_model(name: str, **kwargs: Any) -> nn.Module:
    """Instantiate a model by registry name with its constructor keyword arguments."""
    try:
        cls = MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}") from None
    return cls(**kwargs)


__all__ = ["CSLSTM", "MODELS", "VLSTM", "AuthorsGRIP", "AuthorsGRIPConfig", "CSLSTMConfig",
           "ConstantVelocity", "ConstantVelocityConfig", "GripPP", "GripPPConfig",
           "VLSTMConfig", "build_features", "build_model", "build_net", "net_config",
           "net_from_checkpoint"]
