"""Prepared scenes -> batches: the contract reader, the fixed graph, the DataModule.

Every name is imported on first use (PEP 562): ``grip prepare`` and the file-based verbs
reach ``data.contract`` through this package and must not pay for torch / Lightning."""

from importlib import import_module
from typing import Any

_HOMES = {
    "ContractError": "contract",
    "SceneArrays": "contract",
    "load_split": "contract",
    "SceneBatch": "batch",
    "SceneCollator": "collate",
    "fixed_adjacency": "graph",
    "ScenesDataModule": "datamodule",
}


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        return getattr(import_module(f"grip_lightning.data.{_HOMES[name]}"), name)
    raise AttributeError(f"module 'grip_lightning.data' has no attribute {name!r}")


__all__ = sorted(_HOMES)
