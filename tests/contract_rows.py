"""A plain reading of a prepared split for tests: columns as lists, steps as arrays.

Deliberately independent of ``grip_lightning.data.contract`` (it checks that reader too).
"""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq


def load_contract_rows(folder: Path, split: str) -> dict:
    """``{column: list}`` for the per-agent columns, ``{x, y, heading, valid}: (A, T)`` arrays,
    ``center``: list or None."""
    t = pq.read_table(folder / f"{split}.parquet")
    n = t.num_rows

    def steps(name):
        col = t.column(name).combine_chunks()
        return col.flatten().to_numpy(zero_copy_only=False).reshape(n, col.type.list_size)

    c = {k: t.column(k).to_pylist() for k in
         ("scene_id", "source", "start_frame", "agent_id", "agent_type", "scored")}
    c["center"] = t.column("center").to_pylist() if "center" in t.column_names else None
    for k in ("x", "y", "heading", "valid"):
        c[k] = steps(k)
    return c
