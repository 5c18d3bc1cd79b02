"""Prepared scenes -> batches: the contract reader, the fixed graph, the DataModule."""

from grip_lightning.data.batch import SceneBatch
from grip_lightning.data.contract import ContractError, SceneArrays, load_split
from grip_lightning.data.collate import SceneCollator
from grip_lightning.data.graph import fixed_adjacency


def __getattr__(name: str):  # noqa: ANN202 - lazy: the DataModule imports Lightning (slow)
    if name == "ScenesDataModule":
        from grip_lightning.data.datamodule import ScenesDataModule

        return ScenesDataModule
    raise AttributeError(name)


__all__ = [
    "ContractError",
    "SceneArrays",
    "SceneBatch",
    "SceneCollator",
    "ScenesDataModule",
    "fixed_adjacency",
    "load_split",
]
