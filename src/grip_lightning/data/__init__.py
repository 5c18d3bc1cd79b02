"""Prepared scenes -> batches: the contract reader, the fixed graph, the DataModule."""

from grip_lightning.data.batch import SceneBatch
from grip_lightning.data.contract import ContractError, SceneArrays, load_split
from grip_lightning.data.datamodule import SceneCollator, ScenesDataModule
from grip_lightning.data.graph import fixed_adjacency

__all__ = [
    "ContractError",
    "SceneArrays",
    "SceneBatch",
    "SceneCollator",
    "ScenesDataModule",
    "fixed_adjacency",
    "load_split",
]
