"""Predictor: a trained network plus the graph options it was trained with, outside Lightning.

One path from "model + scenes" to "future positions", shared by ``grip predict``,
``grip evaluate --ckpt``, the plots and on-line use: the checkpoint carries both the network
config (``hyper_parameters``) and the data module's graph options
(``datamodule_hyper_parameters``), so a prediction uses exactly the graph of training.
"""

from __future__ import annotations

import contextlib
import pickle
from collections.abc import Collection, Iterator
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
from grip_lightning.data.online import scene_arrays
from grip_lightning.deploy.errors import HistoryError, ModelError, first_line
from grip_lightning.models import MODELS, build_model, net_from_checkpoint
from grip_lightning.models.fast.lean import LeanGripPP, scene_graph
from grip_lightning.models.grip_pp import last_observed_position
from grip_lightning.models.registry import NETS
from grip_lightning.pretrained import resolve as resolve_released
from grip_lightning.util.device import PRECISION_CHOICES, PRECISION_WORDS, net_device


@dataclass
class SplitPrediction:
    """Predictions for the scenes ``indices`` of a split, in the batch's scene frame."""

    indices: np.ndarray  # (B,) scene indices into the SceneArrays
    batch: SceneBatch
    pred: Tensor  # (B, N, future, 2)


#: ``Predictor.precision``: the forward in float32, or under autocast to bfloat16 / float16
PRECISIONS = dict(zip(PRECISION_CHOICES, (None, torch.bfloat16, torch.float16), strict=True))

#: suffixes ``Predictor.load`` reads as files of ``grip export`` (.pt: older TorchScript)
EXPORTED_SUFFIXES = (".onnx", ".pt2", ".ts", ".pt")


#: a net's extra input -> the SceneArrays field it comes from and the history columns
#: that give it (``Predictor.predict`` names them when they are missing)
_HISTORY_COLUMNS = {"hist_heading": ("heading", "a `heading` column (radians)"),
                    "agent_size": ("agent_size", "`length` and `width` columns (metres)")}


class Predictor:
    """Runs a trajectory network on scenes: eval mode, no gradients, the training graph.

    Args:
        net: any network with the shared forward signature (``grip_lightning.models``).
        graph: graph options; take them from the checkpoint to match training.
        name: a label for tables and plot legends.
        source: the file the model came from (what error messages name); default ``name``.
        device: where the network runs (see :meth:`to`); default where its weights are
            (the CPU for a net without any).
        precision: ``"32"`` (default), or ``"bf16"`` / ``"16"``: the forward under
            ``torch.autocast`` to that type (matrix products in it, forecasts float32).
    """

    def __init__(self, net: nn.Module, graph: GraphConfig | None = None, name: str = "model",
                 source: str | None = None, device: torch.device | str | None = None,
                 precision: str = "32"):
        self.net = net.eval()
        self.graph = graph or GraphConfig()
        self.name = name
        self.source = source or name
        self._lean: LeanGripPP | None = None  # the one-scene path's constants (``lean``)
        self.device = net_device(net)
        self.precision = precision
        if device is not None:
            self.to(device)

    #: a checkpoint's folds / fold (``grip fit --folds``; folds 0: the prepared split);
    #: None where it is not known (exported files, baselines)
    trained_on: dict[str, int] | None = None

    @property
    def precision(self) -> str:
        """``"32"``, ``"bf16"`` or ``"16"`` (see the class); a mixed precision runs every
        scene through the batch path (the one-scene path is float32)."""
        return self._precision

    @precision.setter
    def precision(self, value: str) -> None:
        value = str(value)
        if value not in PRECISIONS:
            raise ValueError(f"precision {value!r}: expected one of {', '.join(PRECISIONS)}")
        if value != "32" and getattr(self.net, "cpu_only", False):
            raise ModelError(f"{self.source}: an exported file runs in its own precision; "
                             f"use the checkpoint for --precision {PRECISION_WORDS[value]}")
        self._precision = value

    def to(self, device: torch.device | str) -> Predictor:
        """Run the network on ``device`` (``cuda``: a GPU). Scenes are still collated on the
        CPU; each batch goes to the device for the forward and its forecast comes back, so
        everything downstream (metrics, files) is unchanged. An exported file runs where its
        runtime does (ONNX Runtime's CPU provider, a CPU-traced program): ``ModelError``
        for another device."""
        device = torch.device(device)
        if device.type != "cpu" and getattr(self.net, "cpu_only", False):
            raise ModelError(f"{self.source}: an exported file runs on the CPU here; use the "
                             f"checkpoint to run on {device}")
        self.net.to(device)
        self.device = device
        return self

    def __getstate__(self) -> dict[str, Any]:
        """Pickle / deepcopy without the one-scene path's constants: a cache, rebuilt on
        use, that holds kernel function pointers."""
        return {**self.__dict__, "_lean": None}

    @classmethod
    def from_checkpoint(cls, path: str | Path, map_location: str = "cpu",
                        device: torch.device | str | None = None) -> Predictor:
        """Load a ``grip fit`` checkpoint (weights-only: nothing but tensors and plain data).

        ``path`` may also be a run folder: its best checkpoint is used. ``device``: where
        it runs (:meth:`to`); the weights are read onto ``map_location`` first.
        """
        path = resolve_released(path) or path  # "pretrained": the released model
        path = best_checkpoint(Path(path)) if Path(path).is_dir() else Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: checkpoint not found")
        ckpt = _read_checkpoint(path, map_location)
        try:
            net = net_from_checkpoint(ckpt)
            graph = GraphConfig.from_hparams(ckpt.get("datamodule_hyper_parameters"))
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as e:
            # wrong keys, shapes or options: a checkpoint of another code version or model
            raise ModelError(f"{path}: the checkpoint does not rebuild its model "
                             f"({first_line(e)})") from e
        run = path.parent.parent.name if path.parent.name == "checkpoints" else path.stem
        made = cls(net, graph, name=run, source=str(path), device=device)
        dm = ckpt.get("datamodule_hyper_parameters") or {}
        # which recordings it validated on: grip evaluate --folds scores a fold run only on
        # its own fold (any other holds its training windows)
        made.trained_on = {"folds": int(dm.get("folds") or 0), "fold": int(dm.get("fold") or 0)}
        return made

    @classmethod
    def from_exported(cls, path: str | Path) -> Predictor:
        """An ONNX (.onnx), torch.export (.pt2) or TorchScript (.ts) file of ``grip export``."""
        from grip_lightning.deploy.exported import graph_from_meta, load_exported

        net, meta = load_exported(path)
        return cls(net, graph_from_meta(meta, path), name=meta.get("name") or Path(path).stem,
                   source=str(path))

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
        if Path(spec).suffix in EXPORTED_SUFFIXES:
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
        """(B, N, future, 2) positions in the batch's scene frame, on the CPU (the batch
        is moved to the predictor's device for the forward)."""
        on_cpu = self.device.type == "cpu"
        if not on_cpu:
            batch = batch.to(self.device)
        dtype = PRECISIONS[self.precision]
        mixed = torch.autocast(self.device.type, dtype=dtype) if dtype is not None else \
            contextlib.nullcontext()
        with torch.inference_mode(), mixed:
            extra = batch.net_inputs(getattr(self.net, "extra_inputs", ()))
            out = self.net(batch.hist_pos, batch.hist_valid, batch.adjacency, batch.agent_mask,
                           **extra)
        # a normal float32 tensor (callers may use it with autograd code), in host memory
        return out.to("cpu", torch.float32, copy=True)

    def iter_split(self, arrays: SceneArrays, batch_size: int = 128) -> Iterator[SplitPrediction]:
        """Every scene of ``arrays`` once, ``batch_size`` scenes at a time, in batches of
        scenes of similar size (:func:`batches_by_size`; ``SplitPrediction.indices`` says
        which, ascending within a batch); at batch size 1, one scene at a time in order."""
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) \
                or batch_size < 1:
            raise ValueError(f"batch size {batch_size!r}: expected an integer >= 1")
        self.check_horizon(arrays)
        laid = self.layout(arrays)
        self._check_agent_cap(laid)
        collate = self.collator(laid)
        lean = self.lean() if batch_size == 1 and self.precision == "32" else None
        for idx in batches_by_size(np.diff(laid.offsets), batch_size):
            batch = collate(idx)
            pred = None if lean is None or self.device.type != "cpu" else \
                self._predict_lean_batch(lean, batch)
            if pred is None:
                pred = self.predict_batch(batch)
            bad = ~torch.isfinite(pred).all(-1).all(-1) & batch.agent_mask
            if bool(bad.any()):
                self._not_finite(arrays.scene_id[idx[int(bad.any(1).nonzero()[0])]])
            yield SplitPrediction(idx, batch, pred)

    def _predict_lean_batch(self, lean: LeanGripPP, batch: SceneBatch) -> Tensor | None:
        """``predict_batch`` of a one-scene batch on the one-scene path: the collated
        scene's own positions and graph in, (1, N, F, 2) in its frame out, agents not seen
        at the last step held there as the batch path holds them. None where its slots are
        not the path's layout (the agents seen at the last step first)."""
        valid = batch.hist_valid[0].numpy()
        n = int(batch.agent_mask[0].sum())
        last = valid[:n, -1]
        p = int(last.sum())
        if p == 0 or not last[:p].all() or n != batch.agent_mask.shape[1] or \
                (lean.max_agents is not None and n > lean.max_agents):
            return None
        pos = batch.hist_pos[0].numpy()
        adj = np.ascontiguousarray(batch.adjacency[0].numpy().transpose(2, 1, 0))
        agent_type = batch.agent_type[0].numpy() if batch.agent_type is not None else None
        size = batch.agent_size[0].numpy() if batch.agent_size is not None else None
        if lean.size_input and size is None:
            return None  # the batch path says what is missing
        with torch.inference_mode():
            fore = lean(np.ascontiguousarray(pos, dtype=np.float32), valid, adj, p,
                        int(self.net.eval_rotations), agent_type, size)
        out = last_observed_position(batch.hist_pos, batch.hist_valid)[:, :, None].expand(
            -1, -1, lean.future, -1).clone()
        out[0, :p] = torch.from_numpy(fore)
        return out

    def _not_finite(self, scene: Any) -> None:
        """A NaN / infinite forecast is the model's fault, not the data's (whose loaders
        refuse non-finite positions): say so before it reaches a file or a metric."""
        raise ModelError(f"{self.source}: the model's forecast is NaN or infinite (scene "
                         f"{scene}): its weights are broken (a diverged training or a "
                         "damaged checkpoint?)")

    def _check_agent_cap(self, laid: SceneArrays) -> None:
        cap = self.graph.max_agents
        if cap is not None and len(laid.scored):
            scored = np.add.reduceat(laid.scored.astype(np.int64), laid.offsets[:-1])
            if (scored > cap).any():
                s = int(np.argmax(scored))
                raise ValueError(f"scene {laid.scene_id[s]} has {scored[s]} agents to predict but "
                                 f"the model takes max_agents={cap}: they would be dropped")

    def check_horizon(self, arrays: SceneArrays) -> None:
        """Raise ``ModelError`` for data of other horizons than the model's (an NGSIM model
        on ApolloScape): it would fail deep in the batch code, or quietly read the wrong
        steps. ``iter_split`` checks; callers of ``predict_batch`` call it themselves."""
        hist, fut = getattr(self.net, "history", None), self.future
        if hist is not None and hist != arrays.history:
            raise ModelError(f"{self.source}: the model observes {hist} steps but the data has "
                             f"history {arrays.history} (a model of another dataset?)")
        if fut is not None and fut != arrays.steps - arrays.history:
            raise ModelError(f"{self.source}: the model predicts {fut} steps but the data has "
                             f"{arrays.steps - arrays.history} future steps (a model of another "
                             "dataset?)")

    def predict(self, history: Any, frame_step: int = 1,
                agent_types: Collection[int] | None = None) -> pl.DataFrame:
        """On-line use: one scene's last observed rows in, each present agent's future out.

        ``history``: agent_id, frame, x, y (world metres), optional agent_type; a Polars or
        pandas frame or a dict of arrays. Returns agent_id, agent_type, step (1..F),
        frame (last + step * frame_step), x, y in world coordinates. The graph is built
        inside, with the options the model was trained with. Rows the model cannot read as
        given raise ``HistoryError`` (see ``data.online.scene_arrays``; ``agent_types``: the types
        accepted, default ApolloScape's 1..5).

        A GRU GripPP runs on the one-scene path (``models.fast.lean``: no batch, all turns of
        ``eval_rotations`` in one pass), other nets through :meth:`predict_split`; both give
        the same rows, forecasts to float32 rounding.
        """
        hist = int(getattr(self.net, "history", 6))
        fut = int(self.future or 6)
        arrays = scene_arrays(history, hist + fut, hist, frame_step=frame_step,
                              agent_types=agent_types)
        for name in getattr(self.net, "extra_inputs", ()):
            attr, columns = _HISTORY_COLUMNS.get(name, (name, None))
            if columns is not None and getattr(arrays, attr) is None:
                raise HistoryError(f"the model reads {name}: history needs {columns}")
        last = int(arrays.start_frame[0]) + (hist - 1) * frame_step
        lean = self.lean() if self.precision == "32" else None
        found = None if lean is None else self._predict_lean(lean, arrays)
        if found is None:  # the batch path (other nets, and the scenes they refuse)
            rows = self.predict_split(arrays)
            return rows.select(
                "agent_id", "agent_type", "step",
                (last + pl.col("step").cast(pl.Int64) * frame_step).alias("frame"), "x", "y",
            )
        ids, types, world = found  # (P,), (P,), (P, F, 2) world metres
        p, f = world.shape[:2]
        step = np.repeat(np.arange(1, f + 1, dtype=np.int32), p)  # rows: step, then slot
        xy = np.ascontiguousarray(world.transpose(2, 1, 0), dtype=np.float64).reshape(2, f * p)
        columns = {"agent_id": np.tile(ids, f), "agent_type": np.tile(types, f), "step": step,
                   "frame": last + step.astype(np.int64) * frame_step, "x": xy[0], "y": xy[1]}
        # Series of numpy arrays already in the schema's dtypes (contiguous x and y): half
        # the cost of a dict with a schema, which casts and copies every column
        return pl.DataFrame([pl.Series(name, np.asarray(columns[name], dtype=_NUMPY[name]))
                             for name in ONLINE_SCHEMA])

    def lean(self) -> LeanGripPP | None:
        """The one-scene path's constants for the net's current weights (rebuilt when they
        change): the net's own ``for_inference()``, or None for nets without one and those
        it does not cover (``LeanGripPP.covers``)."""
        net = self.net
        if self._lean is not None and self._lean.current(net):
            return self._lean
        self._lean = None
        build = getattr(net, "for_inference", None)
        if callable(build):
            with torch.inference_mode():
                self._lean = build()
        return self._lean

    def _predict_lean(self, lean: LeanGripPP, arrays: SceneArrays
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``predict_split``'s forecasts of the one scene of ``scene_arrays``, without the
        batch: its collate (slots, origin, graph) for one scene in numpy, then the lean
        forward. None where the batch path must answer (it raises for those scenes)."""
        laid = self.layout(arrays)
        self._check_agent_cap(laid)
        cap = self.graph.max_agents
        n = len(laid.agent_id) if cap is None else min(len(laid.agent_id), cap)
        h = laid.history
        valid = laid.valid[:n, :h]
        last = valid[:, h - 1]
        p = int(last.sum())
        if (p == 0 or not last[:p].all() or (laid.scored[:n] != last).any()
                or (lean.max_agents is not None and n > lean.max_agents)):
            return None
        pos = laid.pos[:n, :h].astype(np.float64)  # world metres (float64: exact)
        origin = pos[:p, h - 1].sum(0) / p  # mean of the agents seen at the last step
        # centred in float64, then cast: float32 holds offsets from the scene, not UTM sizes
        rel = ((pos - origin) * valid[..., None]).astype(np.float32)
        adj = scene_graph(rel[:, h - 1], last, self.graph)
        with torch.inference_mode():
            pred = lean(rel, valid, adj, p, int(self.net.eval_rotations), laid.agent_type[:n],
                        None if laid.agent_size is None else laid.agent_size[:n])
        if not np.isfinite(pred).all():
            self._not_finite(laid.scene_id[0])
        return laid.agent_id[:p], laid.agent_type[:p], pred.astype(np.float64) + origin

    def predict_split(self, arrays: SceneArrays, batch_size: int = 128) -> pl.DataFrame:
        """World-coordinate predictions of every scored agent, one row per (agent, step).

        Columns: scene_id, source, frame_id (last observed frame + step), step (1..F),
        agent_id, agent_type, x, y (float64, metres). Rows are ordered by scene, then step,
        then agent slot: the order of an ApolloScape submission.
        """
        parts, scenes = [], []
        for p in self.iter_split(arrays, batch_size):
            rows, of = _rows_and_scenes(arrays, p)
            parts.append(rows)
            scenes.append(of)
        if not parts:
            return empty_predictions()
        # the batches hold scenes of similar size, not neighbours: rows back in scene order
        # (stable, so each scene's rows keep their step-then-slot order)
        return pl.concat(parts)[np.argsort(np.concatenate(scenes), kind="stable")]


def batches_by_size(agents: np.ndarray, batch_size: int) -> Iterator[np.ndarray]:
    """Scene indices in batches of ``batch_size`` by agent count (``agents``: each
    scene's), each batch's ascending: a batch pads every scene to its largest, and the
    graph op's product and buffers grow with that size squared, so splits in file order
    (the test split's 789 scenes of 1-44 agents, 128 a batch) padded 3.2x the pairs that
    are real, by size 1.4x. Batch size 1: every scene in order."""
    n = len(agents)
    order = np.arange(n) if batch_size == 1 else np.argsort(agents, kind="stable")
    for lo in range(0, n, batch_size):
        yield np.sort(order[lo:lo + batch_size])


def _read_checkpoint(path: Path, map_location: str) -> dict[str, Any]:
    """``torch.load`` weights-only (a pickle that asks for anything but tensors and plain
    data is refused, never run), with a one-line ``ModelError`` for what is not a checkpoint
    of ``grip fit``; the network's class must be one of ``grip_lightning.models``, since
    rebuilding it calls that class."""
    if path.stat().st_size == 0:
        raise ModelError(f"{path}: empty file (expected a checkpoint of grip fit)")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:  # random bytes, or objects weights-only refuses
        raise ModelError(f"{path}: not a checkpoint that loads weights-only (nothing in it was "
                         f"run): {_unpickler_reason(e)}") from None
    except Exception as e:  # noqa: BLE001 (truncated zip, OSError, EOFError, ...: all unreadable)
        raise ModelError(f"{path}: not a readable checkpoint (truncated, or not written by "
                         f"torch.save?): {first_line(e)}") from None
    hp = ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None
    net = hp.get("net") if isinstance(hp, dict) else None
    if not (isinstance(net, dict) and isinstance(ckpt.get("state_dict"), dict)):
        raise ModelError(f"{path}: not a checkpoint of grip fit (expected state_dict and "
                         "hyper_parameters.net in it)")
    if net.get("class_path") not in NETS:
        raise ModelError(f"{path}: network class {net.get('class_path')!r} is not one of "
                         "grip's nets (refused: rebuilding the net would call it)")
    return ckpt


def _unpickler_reason(e: BaseException) -> str:
    """The weights-only unpickler's own reason, without its advice to load unsafely."""
    text = str(e)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    else:
        boiler = ("Weights only load failed", "Please file an issue", "Check the documentation",
                  "Re-running", "In PyTorch", "(1)", "(2)")
        text = "\n".join(ln for ln in text.splitlines() if not ln.strip().startswith(boiler))
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        return "not a pickle of tensors and plain data"
    return lines[0].split(". ")[0].rstrip(".")  # not its "add_safe_globals if you trust it"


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


PREDICTION_SCHEMA: dict[str, Any] = {
    "scene_id": pl.Int64, "source": pl.String, "frame_id": pl.Int64, "step": pl.Int32,
    "agent_id": pl.Int64, "agent_type": pl.Int8, "x": pl.Float64, "y": pl.Float64,
}


#: the columns of ``Predictor.predict``
ONLINE_SCHEMA: dict[str, Any] = {
    "agent_id": pl.Int64, "agent_type": pl.Int8, "step": pl.Int32, "frame": pl.Int64,
    "x": pl.Float64, "y": pl.Float64,
}
#: the numpy dtype of each column of ONLINE_SCHEMA (what a Series of it holds)
_NUMPY = {name: pl.Series(dtype=dtype).to_numpy().dtype for name, dtype in ONLINE_SCHEMA.items()}


def empty_predictions() -> pl.DataFrame:
    return pl.DataFrame(schema=PREDICTION_SCHEMA)


def prediction_rows(arrays: SceneArrays, p: SplitPrediction) -> pl.DataFrame:
    """One batch of predictions as long rows (see :meth:`Predictor.predict_split`)."""
    return _rows_and_scenes(arrays, p)[0]


def _rows_and_scenes(arrays: SceneArrays, p: SplitPrediction
                     ) -> tuple[pl.DataFrame, np.ndarray]:
    """``prediction_rows`` and each row's scene index into ``arrays``."""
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
    rows = pl.DataFrame(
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
    return rows, scenes
