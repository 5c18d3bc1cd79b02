"""Segmentation of long trajectory tables into fixed windows, and the Parquet scene contract.

Contract: one row per (scene, agent), sorted by scene_id then slot; agents of a scene are
scored-first, then by agent_id (the trainable graph is indexed by slot). Columns:
scene_id int64, source string, start_frame int64, agent_id int64, agent_type int8,
scored bool (present at the last observed step), x, y: fixed-size float64 lists of
history + future steps, heading: the same in float32 (NaN where absent), valid: fixed-size
bool list. Metres (radians), world frame.
Optional: length, width float32 (metres, NaN where unknown): each agent's size at its latest
observed step, else its first step seen; written when the long table has them (ApolloScape).
Optional: center bool (the scene's centre agent, e.g. NGSIM's one vehicle per scene; written
only by datasets that have one, which then put it in slot 0: it is always scored).
Optional labels (NGSIM only, :func:`with_labels`): lane, a fixed-size int8 list of history +
future steps (lane index, 1 = leftmost, -1 where not observed or unknown); lat_maneuver int8
(0 keep lane, 1 left, 2 right lane change, -1 unknown) and lon_maneuver int8 (0 normal,
1 braking, -1 unknown), per agent at its last observed step
(:func:`grip_lightning.data.contract.maneuver_labels`).
No padding on disk: padding is a batching concern.

Why float64 positions (schema 3): world coordinates of UTM size (x ~ 4.4e6 m) lost up to
0.25 m in float32, and a forecast moved by metres. Storing the raw float64 values is exact
and was the cheaper of the two fixes measured on the real ApolloScape data (the four splits
prepared; read = ``pq.read_table`` + the x / y arrays, best of 15): float32 2.38 MB, 38 ms;
float64 2.95 MB (+24 %), 45 ms; float32 offsets from a float64 per-scene origin 4.73 MB
(+99 %: the offsets' low bits compress worse than the raw 3-decimal values), 48 ms, and not
exact (7.6e-6 m off the raw values). A second sitting gave 50 / 57 / 59 ms; the whole
``load_split`` of the four splits took 0.27 s either way, and the train split's positions
in memory grow from 8.5 to 17.0 MB. Headings stay float32 (radians, nothing large).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa

from grip_lightning.data.contract import SIZE_COLUMNS

#: 2: the optional lane / lat_maneuver / lon_maneuver columns (older folders are rebuilt);
#: 3: x and y in float64 (were float32: UTM-sized coordinates lost up to 0.25 m);
#: 4: the optional length / width columns (ApolloScape's object sizes).
SCHEMA_VERSION = 4
#: The optional label columns, in the manifest's ``labels``.
LABELS = ("lane", "lat_maneuver", "lon_maneuver")
#: Class names of the maneuver columns by value (the manifest's per-split counts).
MANEUVER_CLASSES = {
    "lat_maneuver": {0: "keep", 1: "left", 2: "right", -1: "unknown"},
    "lon_maneuver": {0: "normal", 1: "braking", -1: "unknown"},
}

#: Columns a long table must have for :func:`segment`.
LONG_COLUMNS = ("source", "frame", "agent_id", "agent_type", "x", "y", "heading")


def segment(
    rows: pl.DataFrame,
    windows: pl.DataFrame,
    steps: int,
    history: int,
    filled: int | None = None,
    members: pl.DataFrame | None = None,
) -> pa.Table:
    """Cut ``rows`` into the scenes listed in ``windows`` and return a contract table.

    rows: LONG_COLUMNS, one row per (source, frame, agent); frame ids step by 1 per time
    step. windows: source, start_frame, scene_id; a scene covers frames
    start_frame .. start_frame + steps - 1. An agent belongs to a scene when it is present
    in any of its frames. ``filled`` < steps takes rows for the first ``filled`` steps only
    (the official test input: observed frames only, however close the next sequence is).

    ``members`` (scene_id, agent_id, optionally center): the agents of each scene chosen by
    the caller instead (several scenes may then share a window). With a ``center`` column
    the table gets the optional ``center`` column and each scene's centre comes first.
    """
    offsets = pl.DataFrame({"t": np.arange(steps if filled is None else filled, dtype=np.int64)})
    windows = windows.select("source", "start_frame", "scene_id")
    if members is None:
        hits = (
            rows.join(offsets, how="cross")
            .with_columns((pl.col("frame") - pl.col("t")).alias("start_frame"))
            .join(windows, on=["source", "start_frame"], how="inner")
        )
    else:  # members x steps, then look the rows up: no rows x steps cross join
        hits = (
            members.select("scene_id", "agent_id")
            .join(windows, on="scene_id", how="inner")
            .join(offsets, how="cross")
            .with_columns((pl.col("start_frame") + pl.col("t")).alias("frame"))
            .join(rows, on=["source", "frame", "agent_id"], how="inner")
        )
    last_obs = history - 1
    sized = [c for c in SIZE_COLUMNS if c in rows.columns]
    agents = hits.group_by("scene_id", "agent_id").agg(
        pl.col("source").first(),
        pl.col("start_frame").first(),
        (pl.col("t") == last_obs).any().alias("scored"),
        # type (and size) at the latest observed step if any, else at the first step seen
        *(pl.col(c).sort_by(pl.when(pl.col("t") <= last_obs).then(-pl.col("t"))
                            .otherwise(pl.col("t"))).first() for c in ("agent_type", *sized)),
    )
    with_center = members is not None and "center" in members.columns
    if with_center:
        agents = agents.join(
            members.select("scene_id", "agent_id", pl.col("center").cast(pl.Boolean)),
            on=["scene_id", "agent_id"], how="left",
        ).with_columns(pl.col("center").fill_null(False))
        order = ["scene_id", pl.col("center").not_(), pl.col("scored").not_(), "agent_id"]
    else:
        order = ["scene_id", pl.col("scored").not_(), "agent_id"]
    agents = agents.sort(order).with_row_index("row")
    n = agents.height
    placed = hits.join(agents.select("scene_id", "agent_id", "row"), on=["scene_id", "agent_id"])
    row = placed["row"].to_numpy().astype(np.int64)
    t = placed["t"].to_numpy()
    arrays = {}
    for name, dtype in (("x", np.float64), ("y", np.float64), ("heading", np.float32)):
        a = np.full((n, steps), np.nan, dtype=dtype)
        a[row, t] = placed[name].to_numpy().astype(dtype)
        arrays[name] = a
    valid = np.zeros((n, steps), dtype=bool)
    valid[row, t] = True
    return contract_table(
        scene_id=agents["scene_id"].to_numpy(),
        source=agents["source"].to_list(),
        start_frame=agents["start_frame"].to_numpy(),
        agent_id=agents["agent_id"].to_numpy(),
        agent_type=agents["agent_type"].to_numpy(),
        scored=agents["scored"].to_numpy(),
        x=arrays["x"],
        y=arrays["y"],
        heading=arrays["heading"],
        valid=valid,
        center=agents["center"].to_numpy() if with_center else None,
        size=(np.stack([agents[c].to_numpy() for c in SIZE_COLUMNS], axis=1)
              if len(sized) == len(SIZE_COLUMNS) else None),
    )


def _fixed(a: np.ndarray, typ: pa.DataType) -> pa.FixedSizeListArray:
    return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1), type=typ), a.shape[1])


def contract_table(
    *,
    scene_id: np.ndarray,
    source: list[str],
    start_frame: np.ndarray,
    agent_id: np.ndarray,
    agent_type: np.ndarray,
    scored: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    valid: np.ndarray,
    center: np.ndarray | None = None,
    size: np.ndarray | None = None,
) -> pa.Table:
    """Assemble the contract's Arrow table (types fixed here, in one place).

    ``center`` (optional): the scene's centre agent; the column is written only when given.
    ``size`` (optional, (A, 2) metres): the length and width columns, likewise.
    """
    columns = {
        "scene_id": pa.array(np.asarray(scene_id, dtype=np.int64)),
        "source": pa.array(source, type=pa.string()).dictionary_encode(),
        "start_frame": pa.array(np.asarray(start_frame, dtype=np.int64)),
        "agent_id": pa.array(np.asarray(agent_id, dtype=np.int64)),
        "agent_type": pa.array(np.asarray(agent_type, dtype=np.int8)),
        "scored": pa.array(np.asarray(scored, dtype=bool)),
        "x": _fixed(np.asarray(x, dtype=np.float64), pa.float64()),
        "y": _fixed(np.asarray(y, dtype=np.float64), pa.float64()),
        "heading": _fixed(heading, pa.float32()),
        "valid": _fixed(valid, pa.bool_()),
    }
    if center is not None:
        columns["center"] = pa.array(np.asarray(center, dtype=bool))
    if size is not None:
        for j, name in enumerate(SIZE_COLUMNS):
            columns[name] = pa.array(np.asarray(size, dtype=np.float32)[:, j])
    return pa.table(columns)


def with_labels(
    table: pa.Table, lane: np.ndarray, lat_maneuver: np.ndarray, lon_maneuver: np.ndarray
) -> pa.Table:
    """``table`` with the optional label columns: lane (A, T), the maneuvers (A,)."""
    lane = np.asarray(lane)
    if lane.shape[0] != table.num_rows or (lane.size and (lane.min() < -1 or lane.max() > 127)):
        raise ValueError("lane: expected one row per agent, values -1..127")
    return (table.append_column("lane", _fixed(lane.astype(np.int8), pa.int8()))
            .append_column("lat_maneuver", pa.array(np.asarray(lat_maneuver, dtype=np.int8)))
            .append_column("lon_maneuver", pa.array(np.asarray(lon_maneuver, dtype=np.int8))))


def split_counts(table: pa.Table) -> dict[str, Any]:
    """Scenes, agents and scored agents of a contract table (for the manifest); with labels,
    the agents per maneuver class (``{"lat_maneuver": {"keep": n, ...}, ...}``)."""
    scored = table.column("scored").to_numpy(zero_copy_only=False)
    _, per_scene = np.unique(table.column("scene_id").to_numpy(), return_counts=True)
    out: dict[str, Any] = {
        "scenes": len(per_scene),
        "agents": table.num_rows,
        "scored_agents": int(scored.sum()),
        "max_agents_per_scene": int(per_scene.max(initial=0)),
    }
    for name, classes in MANEUVER_CLASSES.items():
        if name in table.column_names:
            v = table.column(name).to_numpy(zero_copy_only=False)
            out[name] = {word: int((v == k).sum()) for k, word in classes.items()}
    return out
