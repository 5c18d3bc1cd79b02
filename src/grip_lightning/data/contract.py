"""Reading the Parquet scene contract (written by ``grip_lightning.prep``) into contiguous arrays.

A split is read once into CSR-style arrays: all agents of all scenes stacked, with per-scene
offsets, so batching is pure indexing with no per-item Parquet reads.

Lane and maneuver labels (NGSIM only; None for every other dataset): ``lane`` per (agent,
step), ``lat_maneuver`` / ``lon_maneuver`` per agent, at its last observed step, by
:func:`maneuver_labels` (Deo & Trivedi 2018's classes; docs/datasets.md). Anything that
moves the split point (:func:`observed_as_windows`, the collator's re-split, the training
views) recomputes the maneuvers with the same function at the new last observed step.

Positions are world metres in float64, on disk (contract schema 3) and in
:class:`SceneArrays`: UTM-sized coordinates (x ~ 4.4e6 m) keep their raw values exactly,
where float32 rounded them by up to 0.25 m. The models work in float32 on positions centred
on each scene, centred in float64 first (``collate.SceneCollator``, the one-scene path of
``deploy.predictor``), and forecasts go back to world coordinates in float64.

A file that cannot be read as the contract (a truncated or foreign Parquet file, a
manifest.json that is not grip's JSON) raises :class:`ContractError` naming the file and
what was expected; the ``grip`` entry point prints it as one ``grip: error:`` line.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from grip_lightning.data.errors import ContractError

REQUIRED = ("scene_id", "source", "start_frame", "agent_id", "agent_type", "scored", "x", "y",
            "valid")
#: ``agent_type`` codes: ApolloScape's object types (1 small vehicle, 2 big vehicle,
#: 3 pedestrian, 4 bicycle, 5 other), which ``grip prepare`` enforces and NGSIM's vehicle
#: classes map onto; the on-line reader (``data.online``) accepts these by default.
AGENT_TYPES = (1, 2, 3, 4, 5)

#: Lateral maneuver classes (``lat_maneuver``): keep lane, left / right lane change.
LAT_KEEP, LAT_LEFT, LAT_RIGHT = 0, 1, 2
#: Longitudinal maneuver classes (``lon_maneuver``): normal driving, braking.
LON_NORMAL, LON_BRAKING = 0, 1
#: A label (lane or maneuver) that is not known; also the padding value in batches.
UNKNOWN = -1
#: Deo & Trivedi's horizons: a lane change within 4 s either side of the last observed step;
#: braking = mean speed over the next 5 s below 0.8 x the mean speed over the last 3 s.
LAT_HORIZON_S = 4.0
LON_HISTORY_S = 3.0
LON_FUTURE_S = 5.0
BRAKING_RATIO = 0.8


def label_steps(dt_seconds: float) -> tuple[int, int, int]:
    """(lateral horizon, longitudinal history, longitudinal future) in steps of ``dt_seconds``
    (20, 15, 25 at NGSIM's 5 Hz)."""
    return tuple(max(1, round(s / dt_seconds))  # type: ignore[return-value]
                 for s in (LAT_HORIZON_S, LON_HISTORY_S, LON_FUTURE_S))


def maneuver_labels(
    lane: np.ndarray, y: np.ndarray, valid: np.ndarray, history: int, dt_seconds: float
) -> tuple[np.ndarray, np.ndarray]:
    """(lat_maneuver, lon_maneuver), (A,) int8, of A agents over a window of T steps.

    lane: (A, T) int, lane index (1 = leftmost; < 1 unknown); y: (A, T) longitudinal
    position (along the road), any value where invalid; valid: (A, T) bool; the first
    ``history`` steps are observed. Evaluated at each agent's last observed step t0 (an agent
    with none: -1, -1), on the window's steps only:

    - lateral: the lane at the last step with a known lane in (t0, t0 + 4 s] and at the first
      one in [t0 - 4 s, t0), against the lane at t0: a higher index later or a lower one
      earlier is a right change (2), else a lower one later or a higher one earlier a left
      change (1), else keep (0); -1 when the lane at t0 is unknown or neither step exists;
    - longitudinal: mean speed from t0 to the last valid step in (t0, t0 + 5 s] against the
      mean speed from the first valid step in [t0 - 3 s, t0) to t0: braking (1) when the
      future one is below 0.8 x the history one, else normal (0); -1 when either step is
      missing or the history speed is <= 0.
    """
    lane = np.asarray(lane)
    valid = np.asarray(valid, dtype=bool)
    n, t = valid.shape
    lat = np.full(n, UNKNOWN, dtype=np.int8)
    lon = np.full(n, UNKNOWN, dtype=np.int8)
    if n == 0 or history < 1:
        return lat, lon
    k_lat, k_hist, k_fut = label_steps(dt_seconds)
    steps = np.arange(t)
    t0 = np.where(valid[:, :history], steps[:history], -1).max(axis=1)
    seen = t0 >= 0
    t0c = np.maximum(t0, 0)
    rows = np.arange(n)
    rel = steps[None, :] - t0c[:, None]
    known = valid & (lane >= 1)

    def last_in(ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.where(ok, steps, -1).max(axis=1)
        return np.maximum(i, 0), i >= 0

    def first_in(ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.where(ok, steps, t).min(axis=1)
        return np.minimum(i, t - 1), i < t

    lane0 = lane[rows, t0c].astype(np.int64)
    later, has_later = last_in(known & (rel > 0) & (rel <= k_lat))
    earlier, has_earlier = first_in(known & (rel < 0) & (rel >= -k_lat))
    l_later = lane[rows, later].astype(np.int64)
    l_earlier = lane[rows, earlier].astype(np.int64)
    right = (has_later & (l_later > lane0)) | (has_earlier & (l_earlier < lane0))
    left = (has_later & (l_later < lane0)) | (has_earlier & (l_earlier > lane0))
    ok_lat = seen & (lane0 >= 1) & (has_later | has_earlier)
    lat[ok_lat] = np.where(right, LAT_RIGHT, np.where(left, LAT_LEFT, LAT_KEEP))[ok_lat]

    fut, has_fut = last_in(valid & (rel > 0) & (rel <= k_fut))
    past, has_past = first_in(valid & (rel < 0) & (rel >= -k_hist))
    yy = np.asarray(y, dtype=np.float64)
    y0 = yy[rows, t0c]
    with np.errstate(invalid="ignore", divide="ignore"):
        v_fut = (yy[rows, fut] - y0) / np.maximum(fut - t0c, 1)
        v_hist = (y0 - yy[rows, past]) / np.maximum(t0c - past, 1)
        ok_lon = seen & has_fut & has_past & (v_hist > 0)
        braking = v_fut < BRAKING_RATIO * v_hist
    lon[ok_lon] = np.where(braking, LON_BRAKING, LON_NORMAL)[ok_lon]
    return lat, lon


@dataclass
class SceneArrays:
    """One split: A agents of S scenes, T steps. ``pos`` is world metres, 0 where invalid
    (float64, as read by :func:`load_split`: world coordinates of any size stay exact)."""

    pos: np.ndarray  # (A, T, 2) float64 (float32 is accepted: the collator centres in float64)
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
    #: (A, 2) float32 length and width in metres, 0 where unknown; if the data give sizes
    agent_size: np.ndarray | None = None
    #: NGSIM's labels (None elsewhere): lane index per step, 1 = leftmost, -1 where invalid
    #: or unknown; maneuver classes per agent at its last observed step (see maneuver_labels)
    lane: np.ndarray | None = None  # (A, T) int16
    lat_maneuver: np.ndarray | None = None  # (A,) int8: 0 keep, 1 left, 2 right, -1 unknown
    lon_maneuver: np.ndarray | None = None  # (A,) int8: 0 normal, 1 braking, -1 unknown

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
        return self._take(keep, np.ones(self.num_scenes, dtype=bool))

    def select_scenes(self, keep: np.ndarray) -> SceneArrays:
        """The scenes where ``keep`` (S,) bool is true, in their order (folds of a split)."""
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (self.num_scenes,):
            raise ValueError(f"keep: expected shape ({self.num_scenes},), got {keep.shape}")
        return self._take(np.repeat(keep, self.sizes), keep)

    def _take(self, agents: np.ndarray, scenes: np.ndarray) -> SceneArrays:
        """The ``agents`` (A,) bool of the ``scenes`` (S,) bool (no kept agent may belong
        to a dropped scene), offsets recounted."""
        scene_of = np.repeat(np.arange(self.num_scenes), self.sizes)
        counts = np.bincount(scene_of[agents], minlength=self.num_scenes)[scenes]

        def pick(v: np.ndarray | None) -> np.ndarray | None:
            return None if v is None else v[agents]

        return SceneArrays(
            pos=self.pos[agents], valid=self.valid[agents], agent_type=self.agent_type[agents],
            agent_id=self.agent_id[agents], scored=self.scored[agents],
            offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            scene_id=self.scene_id[scenes], start_frame=self.start_frame[scenes],
            source=[s for s, k in zip(self.source, scenes, strict=True) if k],
            history=self.history, dt_seconds=self.dt_seconds,
            center=pick(self.center), heading=pick(self.heading),
            agent_size=pick(self.agent_size),
            **{k: pick(v) for k, v in self.labels().items()},
        )

    def labels(self) -> dict[str, np.ndarray | None]:
        """The per-agent label arrays by field name (each None when the data have none)."""
        return {"lane": self.lane, "lat_maneuver": self.lat_maneuver,
                "lon_maneuver": self.lon_maneuver}


def score_centers(arrays: SceneArrays) -> SceneArrays:
    """Score only each scene's centre agent (the paper's comparison with single-target models)."""
    if arrays.center is None:
        raise ContractError("this dataset has no centre agents (no `center` column)")
    return replace(arrays, scored=arrays.center & arrays.valid[:, arrays.history - 1])


#: Manifest keys every reader needs, with what each must be.
_MANIFEST_KEYS = {"history": "an integer >= 1", "future": "an integer >= 0",
                  "dt_seconds": "a number > 0"}


def read_manifest(folder: str | Path) -> dict[str, Any]:
    """``folder/manifest.json`` as written by ``grip prepare``; ``ContractError`` (naming the
    file and what was expected) when it is missing, unreadable, not JSON, not an object, or
    lacks a usable ``history`` / ``future`` / ``dt_seconds``."""
    path = Path(folder) / "manifest.json"
    if not path.is_file():
        raise ContractError(
            f"{path}: not found (expected a prepared dataset folder; run `grip prepare` first)"
        )
    expected = "expected the manifest.json that grip prepare writes; run it again"
    try:
        manifest = json.loads(path.read_bytes())
    except OSError as e:
        raise ContractError(f"{path}: cannot read ({e.strerror or e}); {expected}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ContractError(f"{path}: not valid JSON ({_first_line(e)}); {expected}") from None
    except RecursionError:
        raise ContractError(f"{path}: JSON nested too deeply; {expected}") from None
    if not isinstance(manifest, dict):
        raise ContractError(f"{path}: holds a JSON {type(manifest).__name__}, not an object; "
                            f"{expected}")
    for key, what in _MANIFEST_KEYS.items():
        v = manifest.get(key)
        number = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        ok = number and (v > 0 if key == "dt_seconds" else
                         float(v).is_integer() and v >= (1 if key == "history" else 0))
        if not ok:
            got = "nothing" if key not in manifest else json.dumps(v)[:40]
            raise ContractError(f"{path}: {key} is {got} (expected {what}); {expected}")
    return manifest


def _first_line(e: BaseException) -> str:
    """The first line of ``e``'s message, without pyarrow's repeat of the file's name."""
    text = re.sub(r"^Could not open Parquet input source '.*?': ", "", str(e).strip())
    return text.splitlines()[0][:160] if text else type(e).__name__


#: What a split file must be, in the errors that say it is not.
_PARQUET = "expected a Parquet file of the scene contract that grip prepare writes; run it again"


def read_table(path: str | Path, columns: list[str] | None = None) -> pa.Table:
    """``pq.read_table`` with ``ContractError`` for a file that is not readable Parquet
    (truncated, damaged, another format): one line naming the file."""
    path = Path(path)
    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError, ValueError) as e:  # ArrowInvalid, ArrowIOError, ...
        raise ContractError(f"{path}: not a readable Parquet file ({_first_line(e)}); "
                            f"{_PARQUET}") from None


def read_schema(path: str | Path) -> pa.Schema:
    """``pq.read_schema`` with :func:`read_table`'s one-line ``ContractError``."""
    path = Path(path)
    try:
        return pq.read_schema(path)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise ContractError(f"{path}: not a readable Parquet file ({_first_line(e)}); "
                            f"{_PARQUET}") from None


def _fixed_list(table: Any, name: str, dtype: type, path: Path | None = None) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if not pa.types.is_fixed_size_list(col.type):
        raise ContractError(f"{path}: column {name} has type {col.type} (expected a "
                            f"fixed-size list per agent); {_PARQUET}")
    width = col.type.list_size
    try:
        flat = col.values.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
    except (pa.ArrowException, ValueError, TypeError) as e:
        raise ContractError(f"{path}: column {name} holds {col.type.value_type} "
                            f"({_first_line(e)}); {_PARQUET}") from None
    return flat.reshape(len(col), width)


#: The per-agent columns of the contract and the Arrow type test each must pass.
_SCALAR_TYPES = {"scene_id": pa.types.is_integer, "start_frame": pa.types.is_integer,
                 "agent_id": pa.types.is_integer, "agent_type": pa.types.is_integer,
                 "scored": pa.types.is_boolean}


def _check_columns(table: pa.Table, path: Path) -> None:
    """The contract's columns present, of their types, without nulls (``ContractError``)."""
    missing = [c for c in REQUIRED if c not in table.column_names]
    if missing:
        raise ContractError(f"{path}: missing contract columns {missing}")
    for name, ok in _SCALAR_TYPES.items():
        typ = table.schema.field(name).type
        if not ok(typ):
            raise ContractError(f"{path}: column {name} has type {typ}; {_PARQUET}")
    for name in REQUIRED:
        if table.column(name).null_count:
            raise ContractError(f"{path}: column {name} has empty (null) rows; {_PARQUET}")


def load_split(folder: str | Path, split: str) -> SceneArrays:
    """Load ``folder/{split}.parquet`` (the scene contract) into :class:`SceneArrays`.

    Positions come back float64 (schema 3 stores them so; an older float32 file is widened
    as it was written)."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    path = folder / f"{split}.parquet"
    if not path.is_file():
        have = sorted(p.stem for p in folder.glob("*.parquet"))
        raise ContractError(f"{path}: split {split!r} not found (this folder has {have})")
    table = read_table(path)
    _check_columns(table, path)
    x = _fixed_list(table, "x", np.float64, path)
    y = _fixed_list(table, "y", np.float64, path)
    valid = _fixed_list(table, "valid", bool, path)
    if x.shape != y.shape or x.shape != valid.shape:
        raise ContractError(f"{path}: x, y and valid have {x.shape[1]}, {y.shape[1]} and "
                            f"{valid.shape[1]} steps (expected the same number)")
    history = int(manifest["history"])
    if len(valid) and history > valid.shape[1]:
        raise ContractError(f"{path}: {valid.shape[1]} steps per agent, fewer than the "
                            f"manifest's history {history}")
    pos = np.stack([x, y], axis=-1)
    pos[~valid] = 0.0
    if not np.isfinite(pos).all():
        raise ContractError(f"{path}: non-finite positions at valid steps")
    heading = None
    if "heading" in table.column_names:  # NaN where absent (NGSIM has none at all)
        heading = _fixed_list(table, "heading", np.float32, path).copy()
        known = np.isfinite(heading) & valid
        if not known.any():
            heading = None
        elif not known[valid].all():
            raise ContractError(f"{path}: heading is NaN at some valid steps and not others; "
                                "give it at every valid step or at none")
        else:
            heading[~valid] = 0.0
    agent_size = _agent_size(table, path)
    labels = _labels(table, valid, path)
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
        history=history,
        dt_seconds=float(manifest["dt_seconds"]),
        center=(table.column("center").to_numpy(zero_copy_only=False).astype(bool)
                if "center" in table.column_names else None),
        heading=heading,
        agent_size=agent_size,
        **labels,
    )


#: The optional per-agent size columns (metres): both or neither
SIZE_COLUMNS = ("length", "width")


def size_columns(names: Any) -> bool:
    """Whether ``names`` hold the size columns; ``ValueError`` naming the one missing when
    only one of them is there."""
    have = [c for c in SIZE_COLUMNS if c in names]
    if len(have) == 1:
        other = SIZE_COLUMNS[1 - SIZE_COLUMNS.index(have[0])]
        raise ValueError(f"has {have[0]} but not {other} (expected both size columns or "
                         "neither)")
    return bool(have)


def _agent_size(table: Any, path: Path) -> np.ndarray | None:
    """The optional length and width columns as (A, 2) float32 metres, NaN -> 0 (unknown);
    both or neither, of a float type, never negative."""
    try:
        if not size_columns(table.column_names):
            return None
    except ValueError as e:
        raise ContractError(f"{path}: {e}") from None
    cols = []
    for name in SIZE_COLUMNS:
        typ = table.schema.field(name).type
        if not pa.types.is_floating(typ):
            raise ContractError(f"{path}: column {name} has type {typ}; {_PARQUET}")
        v = table.column(name).to_numpy(zero_copy_only=False).astype(np.float32)
        if (v < 0).any() or np.isinf(v).any():
            raise ContractError(f"{path}: column {name} holds negative or infinite sizes "
                                "(expected metres >= 0, NaN where unknown)")
        cols.append(np.nan_to_num(v, nan=0.0))
    return np.stack(cols, axis=1)


#: label column -> the values it may hold
_LABEL_VALUES = {"lat_maneuver": (UNKNOWN, LAT_KEEP, LAT_LEFT, LAT_RIGHT),
                 "lon_maneuver": (UNKNOWN, LON_NORMAL, LON_BRAKING)}


def _labels(table: Any, valid: np.ndarray, path: Path) -> dict[str, np.ndarray | None]:
    """The optional ``lane`` (per step) and maneuver (per agent) columns, checked."""
    names = table.column_names
    out: dict[str, np.ndarray | None] = {"lane": None, "lat_maneuver": None,
                                         "lon_maneuver": None}
    if "lane" in names:
        lane = _fixed_list(table, "lane", np.int16, path).copy()
        if lane.shape != valid.shape:
            raise ContractError(f"{path}: lane has {lane.shape[1]} steps, x has "
                                f"{valid.shape[1]}")
        if (lane < UNKNOWN).any() or (lane == 0).any():
            raise ContractError(f"{path}: lane holds values below -1 or 0 (expected lane "
                                "indices >= 1, -1 where unknown)")
        lane[~valid] = UNKNOWN
        out["lane"] = lane
    for name, allowed in _LABEL_VALUES.items():
        if name in names:
            v = table.column(name).to_numpy(zero_copy_only=False).astype(np.int8)
            if not np.isin(v, allowed).all():
                raise ContractError(f"{path}: {name} holds values outside {list(allowed)}")
            out[name] = v
    return out


def concat_arrays(parts: list[SceneArrays]) -> SceneArrays:
    """Stack splits with the same steps into one (scene ids kept; offsets rebased)."""
    first = parts[0]
    if any(p.steps != first.steps or p.history != first.history for p in parts):
        raise ContractError("cannot stack splits with different history/future lengths")
    sizes = np.concatenate([p.sizes for p in parts])
    centers = [p.center for p in parts]
    headings = [p.heading for p in parts]
    sizes_m = [p.agent_size for p in parts]
    labels = {k: [p.labels()[k] for p in parts] for k in first.labels()}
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
        agent_size=None if any(z is None for z in sizes_m) else np.concatenate(sizes_m),
        # a label missing from one part is missing from the whole (like heading)
        **{k: None if any(v is None for v in vs) else np.concatenate(vs)
           for k, vs in labels.items()},
    )


def observed_as_windows(arrays: SceneArrays, history: int) -> SceneArrays:
    """Re-split scenes whose future is unknown (a test input) into trainable windows.

    The ``arrays.history`` observed steps become ``history`` steps of history (placed at the
    end of the history slots, earlier slots invalid) and the remaining observed steps the
    first future steps: the transductive use of a test input's observed frames. Scored
    agents are those present at the new last observed step; other agents keep their order.
    Lanes shift with the steps; maneuvers are recomputed at the new last observed step.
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
    lane = lat = lon = None
    if arrays.lane is not None:
        lane = np.full_like(arrays.lane, UNKNOWN)
        lane[:, shift : shift + h] = arrays.lane[:, :h]
        lat, lon = maneuver_labels(lane, pos[..., 1], valid, h, arrays.dt_seconds)
    return SceneArrays(
        pos=pos, valid=valid, agent_type=arrays.agent_type, agent_id=arrays.agent_id,
        scored=valid[:, h - 1].copy(), offsets=arrays.offsets, scene_id=arrays.scene_id,
        start_frame=arrays.start_frame - shift, source=arrays.source, history=h,
        dt_seconds=arrays.dt_seconds, center=arrays.center, heading=heading,
        agent_size=arrays.agent_size, lane=lane, lat_maneuver=lat, lon_maneuver=lon,
    )
