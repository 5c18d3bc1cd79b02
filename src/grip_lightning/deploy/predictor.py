"""Predictor: a trained network plus the graph options it was trained with, outside Lightning.

One path from "model + scenes" to "future positions", shared by ``grip predict``,
``grip evaluate --ckpt``, the plots and on-line use: the checkpoint carries both the network
config (``hyper_parameters``) and the data module's graph options
(``datamodule_hyper_parameters``), so a prediction uses exactly the graph of training.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch
from torch import Tensor, nn

from grip_lightning.data.batch import SceneBatch
from grip_lightning.data.collate import SceneCollator
from grip_lightning.data.contract import SceneArrays
from grip_lightning.data.graph import GraphConfig
from grip_lightning.models import MODELS, build_model


@dataclass
class SplitPrediction:
    """Predictions for the scenes ``indices`` of a split, in the batch's scene frame."""

    indices: np.ndarray  # (B,) scene indices into the SceneArrays
    batch: SceneBatch
    pred: Tensor  # (B, N, future, 2)


class Predictor:
    """Runs a trajectory network on scenes: eval mode, no gradients, the training graph.

    Args:
        net: any network with the shared forward signature (``grip_lightning.models``).
        graph: graph options; take them from the checkpoint to match training.
        name: a label for tables and plot legends.
    """

    def __init__(self, net: nn.Module, graph: GraphConfig | None = None, name: str = "model"):
        self.net = net.eval()
        self.graph = graph or GraphConfig()
        self.name = name

    @classmethod
    def from_checkpoint(cls, path: str | Path, map_location: str = "cpu") -> Predictor:
        """Load a ``grip fit`` checkpoint (weights-only: nothing but tensors and plain data).

        ``path`` may also be a run folder: its best checkpoint is used.
        """
        from grip_lightning.train.module import GripModule

        path = best_checkpoint(Path(path)) if Path(path).is_dir() else Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: checkpoint not found")
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
        module = GripModule.from_checkpoint_dict(ckpt)
        graph = GraphConfig.from_hparams(ckpt.get("datamodule_hyper_parameters"))
        run = path.parent.parent.name if path.parent.name == "checkpoints" else path.stem
        return cls(module.net, graph, name=run)

    @classmethod
    def from_exported(cls, path: str | Path) -> Predictor:
        """An ONNX (.onnx) or TorchScript file written by ``grip export``."""
        from grip_lightning.deploy.exported import graph_from_meta, load_exported

        net, meta = load_exported(path)
        return cls(net, graph_from_meta(meta), name=meta.get("name") or Path(path).stem)

    @classmethod
    def from_model(
        cls, name: str, history: int, future: int, graph: GraphConfig | None = None
    ) -> Predictor:
        """A parameter-free model by registry name (``constant_velocity``)."""
        if name not in MODELS:
            raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}")
        kwargs = {"history": history, "future": future}
        return cls(build_model(name, **kwargs), graph, name=name)

    @classmethod
    def load(cls, spec: str, history: int = 6, future: int = 6) -> Predictor:
        """A checkpoint path or run folder, an exported file, or a model name."""
        if spec in MODELS:
            return cls.from_model(spec, history, future)
        if Path(spec).suffix in (".onnx", ".ts", ".pt"):
            return cls.from_exported(spec)
        return cls.from_checkpoint(spec)

    @property
    def future(self) -> int | None:
        return getattr(self.net, "future", None)

    def layout(self, arrays: SceneArrays) -> SceneArrays:
        """The split with the agent layout of training (scene-level arrays unchanged)."""
        return arrays.with_history_only() if self.graph.history_only else arrays

    def collator(self, arrays: SceneArrays) -> SceneCollator:
        return SceneCollator(arrays, self.graph)

    def predict_batch(self, batch: SceneBatch) -> Tensor:
        """(B, N, future, 2) positions in the batch's scene frame."""
        with torch.inference_mode():  # cheaper dispatch than no_grad
            extra = batch.net_inputs(getattr(self.net, "extra_inputs", ()))
            out = self.net(batch.hist_pos, batch.hist_valid, batch.adjacency, batch.agent_mask,
                           **extra)
        return out.clone()  # a normal tensor: callers may use it with autograd code

    def iter_split(self, arrays: SceneArrays, batch_size: int = 128) -> Iterator[SplitPrediction]:
        """Every scene of ``arrays`` in order, ``batch_size`` scenes at a time."""
        self._check_horizon(arrays)
        laid = self.layout(arrays)
        cap = self.graph.max_agents
        if cap is not None and len(laid.scored):
            scored = np.add.reduceat(laid.scored.astype(np.int64), laid.offsets[:-1])
            if (scored > cap).any():
                s = int(np.argmax(scored))
                raise ValueError(f"scene {laid.scene_id[s]} has {scored[s]} agents to predict but "
                                 f"the model takes max_agents={cap}: they would be dropped")
        collate = self.collator(laid)
        for lo in range(0, arrays.num_scenes, batch_size):
            idx = np.arange(lo, min(lo + batch_size, arrays.num_scenes))
            batch = collate(idx)
            yield SplitPrediction(idx, batch, self.predict_batch(batch))

    def _check_horizon(self, arrays: SceneArrays) -> None:
        hist = getattr(self.net, "history", None)
        if hist is not None and hist != arrays.history:
            raise ValueError(
                f"{self.name} observes {hist} steps but the data has history {arrays.history}"
            )

    def predict(self, history: Any, frame_step: int = 1) -> pl.DataFrame:
        """On-line use: one scene's last observed rows in, each present agent's future out.

        ``history``: agent_id, frame, x, y (world metres), optional agent_type; a Polars or
        pandas frame or a dict of arrays. Returns agent_id, agent_type, step (1..F),
        frame (last + step * frame_step), x, y in world coordinates. The graph is built
        inside, with the options the model was trained with.
        """
        hist = int(getattr(self.net, "history", 6))
        fut = int(self.future or 6)
        arrays = scene_arrays(history, hist + fut, hist, frame_step=frame_step)
        rows = self.predict_split(arrays)
        last = int(arrays.start_frame[0]) + (hist - 1) * frame_step
        return rows.select(
            "agent_id", "agent_type", "step",
            (last + pl.col("step").cast(pl.Int64) * frame_step).alias("frame"), "x", "y",
        )

    def predict_split(self, arrays: SceneArrays, batch_size: int = 128) -> pl.DataFrame:
        """World-coordinate predictions of every scored agent, one row per (agent, step).

        Columns: scene_id, source, frame_id (last observed frame + step), step (1..F),
        agent_id, agent_type, x, y (float64, metres). Rows are ordered by scene, then step,
        then agent slot: the order of an ApolloScape submission.
        """
        parts = [prediction_rows(arrays, p) for p in self.iter_split(arrays, batch_size)]
        if not parts:
            return empty_predictions()
        return pl.concat(parts)


def best_checkpoint(run_dir: Path) -> Path:
    """The ``best-*.ckpt`` of a run folder (the newest, should there be several); a run
    trained without validation (``make submit``) has only ``last.ckpt``, its final model."""
    found = sorted((run_dir / "checkpoints").glob("best-*.ckpt"), key=lambda p: p.stat().st_mtime)
    if found:
        return found[-1]
    last = run_dir / "checkpoints" / "last.ckpt"
    if last.is_file() and _trained_without_validation(run_dir):
        return last
    raise FileNotFoundError(f"{run_dir}: no checkpoints/best-*.ckpt or last.ckpt (not a trained "
                            "run?)")


def _trained_without_validation(run_dir: Path) -> bool:
    """Whether the run's saved config turned validation off (``limit_val_batches: 0``):
    then its final weights are its model; a run with validation but no best checkpoint is
    not silently served by its last one."""
    import yaml

    try:
        cfg = yaml.safe_load((run_dir / "config.yaml").read_text()) or {}
    except (OSError, yaml.YAMLError):
        return False
    trainer = cfg.get("trainer") if isinstance(cfg, dict) else None
    return isinstance(trainer, dict) and trainer.get("limit_val_batches") in (0, 0.0)


def scene_arrays(history: Any, steps: int, history_len: int, dt_seconds: float = 0.5,
                 frame_step: int = 1) -> SceneArrays:
    """One scene's observed rows -> SceneArrays (future steps empty).

    ``history``: a Polars/pandas frame or a dict of arrays with columns ``agent_id``,
    ``frame``, ``x``, ``y`` and optionally ``agent_type`` (default 1) and ``heading``
    (radians, for models with a heading input). The last
    ``history_len`` frames (by frame id, ``frame_step`` apart) are used; agents seen at the
    last frame come first (they are the ones predicted), then by id.
    """
    df = history if isinstance(history, pl.DataFrame) else pl.DataFrame(
        history if isinstance(history, dict) else history.to_dict(orient="list")
        if hasattr(history, "to_dict") else history
    )
    need = {"agent_id", "frame", "x", "y"}
    missing = sorted(need - set(df.columns))
    if missing:
        raise ValueError(f"history is missing columns {missing} (expected agent_id, frame, x, "
                         "y and optionally agent_type)")
    if df.height == 0:
        raise ValueError("history has no rows")
    if "agent_type" not in df.columns:
        df = df.with_columns(pl.lit(1).alias("agent_type"))
    has_heading = "heading" in df.columns
    df = df.select(pl.col("agent_id").cast(pl.Int64), pl.col("frame").cast(pl.Int64),
                   pl.col("agent_type").cast(pl.Int64), pl.col("x").cast(pl.Float64),
                   pl.col("y").cast(pl.Float64),
                   *([pl.col("heading").cast(pl.Float64)] if has_heading else []))
    if not np.isfinite(df.select("x", "y").to_numpy()).all():
        raise ValueError("history has NaN or infinite positions")
    if has_heading and not np.isfinite(df["heading"].to_numpy()).all():
        raise ValueError("history has NaN or infinite headings")
    if df.select(pl.struct("agent_id", "frame").is_duplicated().any()).item():
        raise ValueError("history lists an agent twice in one frame")
    last = int(df["frame"].max())
    first = last - (history_len - 1) * frame_step
    df = df.filter((pl.col("frame") >= first) & ((pl.col("frame") - first) % frame_step == 0))
    t = ((df["frame"] - first) // frame_step).to_numpy()
    present = df.filter(pl.col("frame") == last)["agent_id"].to_list()
    ids = sorted(set(df["agent_id"].to_list()), key=lambda i: (i not in present, i))
    slot = {a: k for k, a in enumerate(ids)}
    rows = np.array([slot[a] for a in df["agent_id"].to_list()], dtype=np.int64)
    pos = np.zeros((len(ids), steps, 2), dtype=np.float32)
    valid = np.zeros((len(ids), steps), dtype=bool)
    pos[rows, t] = df.select("x", "y").to_numpy().astype(np.float32)
    valid[rows, t] = True
    heading = None
    if has_heading:
        heading = np.zeros((len(ids), steps), dtype=np.float32)
        heading[rows, t] = df["heading"].to_numpy().astype(np.float32)
    types = dict(zip(df["agent_id"].to_list(), df["agent_type"].to_list(), strict=True))
    return SceneArrays(
        pos=pos, valid=valid, agent_type=np.array([types[a] for a in ids], dtype=np.int64),
        agent_id=np.array(ids, dtype=np.int64), scored=valid[:, history_len - 1].copy(),
        offsets=np.array([0, len(ids)], dtype=np.int64), scene_id=np.zeros(1, np.int64),
        start_frame=np.array([first], np.int64), source=["online"], history=history_len,
        dt_seconds=dt_seconds, heading=heading,
    )


PREDICTION_SCHEMA: dict[str, Any] = {
    "scene_id": pl.Int64, "source": pl.String, "frame_id": pl.Int64, "step": pl.Int32,
    "agent_id": pl.Int64, "agent_type": pl.Int8, "x": pl.Float64, "y": pl.Float64,
}


def empty_predictions() -> pl.DataFrame:
    return pl.DataFrame(schema=PREDICTION_SCHEMA)


def prediction_rows(arrays: SceneArrays, p: SplitPrediction) -> pl.DataFrame:
    """One batch of predictions as long rows (see :meth:`Predictor.predict_split`)."""
    batch = p.batch
    world = batch.to_world(p.pred).cpu().numpy()  # (B, N, F, 2)
    scored = batch.scored.cpu().numpy()
    b_idx, slot = np.nonzero(scored)
    steps = world.shape[2]
    b_rep = np.repeat(b_idx, steps)
    slot_rep = np.repeat(slot, steps)
    step_rep = np.tile(np.arange(steps), len(b_idx))
    order = np.lexsort((slot_rep, step_rep, b_rep))  # scene -> step -> slot
    scene_rep, slot_rep, step_rep = b_rep[order], slot_rep[order], step_rep[order]
    scenes = p.indices[scene_rep]
    last_frame = arrays.start_frame[scenes] + arrays.history - 1
    xy = world[scene_rep, slot_rep, step_rep]
    return pl.DataFrame(
        {
            "scene_id": arrays.scene_id[scenes],
            "source": [arrays.source[s] for s in scenes],
            "frame_id": last_frame + step_rep + 1,
            "step": (step_rep + 1).astype(np.int32),
            "agent_id": batch.agent_id.cpu().numpy()[scene_rep, slot_rep],
            "agent_type": batch.agent_type.cpu().numpy()[scene_rep, slot_rep].astype(np.int8),
            "x": xy[:, 0],
            "y": xy[:, 1],
        },
        schema=PREDICTION_SCHEMA,
    )
