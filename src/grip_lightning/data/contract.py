"""Reading the Parquet scene contract (written by ``grip_lightning.prep``) into contiguous arrays.

A split is read once into CSR-style arrays: all agents of all scenes stacked, with per-scene
offsets, so batching is pure indexing with no per-item Parquet reads.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from grip_lightning.data.errors import ContractError

REQUIRED = ("scene_id", "source", "start_frame", "agent_id", "agent_type", "scored", "x", "y",
            "valid")


@dataclass
class SceneArrays:
    """One split: A agents of S scenes, T steps. ``pos`` is world metres, 0 where invalid."""

    pos: np.ndarray  # (A, T, 2) float32
    valid: np.ndarray  # (A, T) bool
    agent_type: np.ndarray  # (A,) int64
    agent_id: np.ndarray  # (A,) int64
    scored: np.ndarray  # (A,) bool
    offsets: np.ndarray  # (S + 1,) int64: agents of scene s are offsets[s]:offsets[s+1]
    scene_id: np.ndarray  # (S,) int64
    start_frame: np.ndarray  # (S,) int64
    source: list[str]  # (S,)
    history: int
    dt_seconds: float
    center: np.ndarray | None = None  # (A,) bool: the scene's centre agent (NGSIM), if known
    heading: np.ndarray | None = None  # (A, T) float32 world radians, 0 where invalid; if given

    @property
    def num_scenes(self) -> int:
        return len(self.scene_id)

    @property
    def steps(self) -> int:
        return self.pos.shape[1]

    @property
    def sizes(self) -> np.ndarray:
        """Agents per scene, (S,)."""
        return np.diff(self.offsets)

    def with_history_only(self) -> SceneArrays:
        """Drop agents with no observed step (present only in the future part).

        The model cannot see them (no features, no edges), they are never scored, and they
        would only widen the padding; scored agents keep their slots (they come first).
        """
        keep = self.valid[:, : self.history].any(axis=1)
        if keep.all():
            return self
        scene_of = np.repeat(np.arange(self.num_scenes), self.sizes)
        counts = np.bincount(scene_of[keep], minlength=self.num_scenes)
        return SceneArrays(
            pos=self.pos[keep], valid=self.valid[keep], agent_type=self.agent_type[keep],
            agent_id=self.agent_id[keep], scored=self.scored[keep],
            offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            scene_id=self.scene_id, start_frame=self.start_frame, source=self.source,
            history=self.history, dt_seconds=self.dt_seconds,
            center=None if self.center is None else self.center[keep],
            heading=None if self.heading is None else self.heading[keep],
        )


def score_centers(arrays: SceneArrays) -> SceneArrays:
    """Score only each scene's centre agent (the paper's comparison with single-target models)."""
    if arrays.center is None:
        raise ContractError("this dataset has no centre agents (no `center` column)")
    return replace(arrays, scored=arrays.center & arrays.valid[:, arrays.history - 1])


def read_manifest(folder: str | Path) -> dict[str, Any]:
    path = Path(folder) / "manifest.json"
    if not path.is_file():
        raise ContractError(
            f"{path}: not found (expected a prepared dataset folder; run `grip prepare` first)"
        )
    return json.loads(path.read_text())


def _fixed_list(table: Any, name: str, dtype: type) -> np.ndarray:
    col = table.column(name).combine_chunks()
    width = col.type.list_size
    flat = col.values.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
    return flat.reshape(len(col), width)


def load_split(folder: str | Path, split: str) -> SceneArrays:
    """Load ``folder/{split}.parquet`` (contract v1) into :class:`SceneArrays`."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    path = folder / f"{split}.parquet"
    if not path.is_file():
        have = sorted(p.stem for p in folder.glob("*.parquet"))
        raise ContractError(f"{path}: split {split!r} not found (this folder has {have})")
    table = pq.read_table(path)
    missing = [c for c in REQUIRED if c not in table.column_names]
    if missing:
        raise ContractError(f"{path}: missing contract columns {missing}")
    x = _fixed_list(table, "x", np.float32)
    y = _fixed_list(table, "y", np.float32)
    valid = _fixed_list(table, "valid", bool)
    pos = np.stack([x, y], axis=-1)
    pos[~valid] = 0.0
    if not np.isfinite(pos).all():
        raise ContractError(f"{path}: non-finite positions at valid steps")
    heading = None
    if "heading" in table.column_names:  # NaN where absent (NGSIM has none at all)
        heading = _fixed_list(table, "heading", np.float32).copy()
        known = np.isfinite(heading) & valid
        if not known.any():
            heading = None
        elif not known[valid].all():
            raise ContractError(f"{path}: heading is NaN at some valid steps and not others; "
                                "give it at every valid step or at none")
        else:
            heading[~valid] = 0.0
    scene = table.column("scene_id").to_numpy()
    if len(scene) and (np.diff(scene) < 0).any():
        raise ContractError(f"{path}: rows not sorted by scene_id")
    change = np.flatnonzero(np.diff(scene)) + 1 if len(scene) else np.array([], dtype=np.int64)
    starts = np.concatenate([[0], change]).astype(np.int64) if len(scene) else np.zeros(0, np.int64)
    offsets = np.concatenate([starts, [len(scene)]]).astype(np.int64)
    source = table.column("source").to_pylist()
    return SceneArrays(
        pos=pos,
        valid=valid,
        agent_type=table.column("agent_type").to_numpy().astype(np.int64),
        agent_id=table.column("agent_id").to_numpy().astype(np.int64),
        scored=table.column("scored").to_numpy(zero_copy_only=False).astype(bool),
        offsets=offsets,
        scene_id=scene[starts] if len(scene) else scene,
        start_frame=table.column("start_frame").to_numpy()[starts] if len(scene) else scene,
        source=[source[i] for i in starts],
        history=int(manifest["history"]),
        dt_seconds=float(manifest["dt_seconds"]),
        center=(table.column("center").to_numpy(zero_copy_only=False).astype(bool)
                if "center" in table.column_names else None),
        heading=heading,
    )


def concat_arrays(parts: list[SceneArrays]) -> SceneArrays:
    """Stack splits with the same steps into one (scene ids kept; offsets rebased)."""
    first = parts[0]
    if any(p.steps != first.steps or p.history != first.history for p in parts):
        raise ContractError("cannot stack splits with different history/future lengths")
    sizes = np.concatenate([p.sizes for p in parts])
    centers = [p.center for p in parts]
    headings = [p.heading for p in parts]
    return SceneArrays(
        pos=np.concatenate([p.pos for p in parts]),
        valid=np.concatenate([p.valid for p in parts]),
        agent_type=np.concatenate([p.agent_type for p in parts]),
        agent_id=np.concatenate([p.agent_id for p in parts]),
        scored=np.concatenate([p.scored for p in parts]),
        offsets=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        scene_id=np.concatenate([p.scene_id for p in parts]),
        start_frame=np.concatenate([p.start_frame for p in parts]),
        source=[s for p in parts for s in p.source],
        history=first.history,
        dt_seconds=first.dt_seconds,
        center=None if any(c is None for c in centers) else np.concatenate(centers),
        heading=None if any(h is None for h in headings) else np.concatenate(headings),
    )


def observed_as_windows(arrays: SceneArrays, history: int) -> SceneArrays:
    """Re-split scenes whose future is unknown (a test input) into trainable windows.

    The ``arrays.history`` observed steps become ``history`` steps of history (placed at the
    end of the history slots, earlier slots invalid) and the remaining observed steps the
    first future steps: the transductive use of a test input's observed frames. Scored
    agents are those present at the new last observed step; other agents keep their order.
    """
    h = arrays.history
    if not 1 <= history < h:
        raise ValueError(f"history must be in 1..{h - 1}, got {history}")
    shift = h - history
    pos = np.zeros_like(arrays.pos)
    valid = np.zeros_like(arrays.valid)
    pos[:, shift : shift + h] = arrays.pos[:, :h]
    valid[:, shift : shift + h] = arrays.valid[:, :h]
    heading = None
    if arrays.heading is not None:
        heading = np.zeros_like(arrays.heading)
        heading[:, shift : shift + h] = arrays.heading[:, :h]
    return SceneArrays(
        pos=pos, valid=valid, agent_type=arrays.agent_type, agent_id=arrays.agent_id,
        scored=valid[:, h - 1].copy(), offsets=arrays.offsets, scene_id=arrays.scene_id,
        start_frame=arrays.start_frame - shift, source=arrays.source, history=h,
        dt_seconds=arrays.dt_seconds, center=arrays.center, heading=heading,
    )
