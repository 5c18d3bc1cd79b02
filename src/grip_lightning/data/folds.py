"""K folds over recordings: a larger validation than one held-out split, test untouched.

The validation split of a by-file preparation is a few recordings, so a choice made on it
can hinge on which recordings they are. ``data.folds: K`` pools the train and val splits,
cuts the pool into K folds of whole recordings (no window of a recording is on both sides)
and serves fold ``data.fold`` as validation, the rest as training. The test split is never
in the pool. The folds depend only on the recordings and K, never on the run's seed, so the
K runs of one config and of another see the same folds.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np


def assign_folds(sources: list[str], folds: int) -> dict[str, int]:
    """Recording -> fold, balanced by windows: the largest recording first, each to the
    fold holding the fewest windows so far (ties: the lower fold; then by name)."""
    counts = Counter(sources)
    if folds < 2:
        raise ValueError(f"folds: expected >= 2, got {folds}")
    if len(counts) < folds:
        raise ValueError(f"folds {folds}: only {len(counts)} recordings to cut into folds")
    load = [0] * folds
    out: dict[str, int] = {}
    for name, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])):
        f = min(range(folds), key=lambda i: (load[i], i))
        out[name] = f
        load[f] += n
    return out


def fold_mask(sources: list[str], folds: int, fold: int) -> np.ndarray:
    """(S,) bool: the scenes whose recording is in ``fold`` of ``folds``."""
    if not 0 <= fold < folds:
        raise ValueError(f"fold {fold}: expected 0..{folds - 1} (folds {folds})")
    of = assign_folds(sources, folds)
    return np.array([of[s] == fold for s in sources], dtype=bool)


def check_folds(folder: str | Path, splits: list[str], folds: int) -> None:
    """``ValueError`` now, not at the first epoch, when the pooled splits of ``folder``
    hold fewer recordings than ``folds`` (splits that are not there are left to the
    loader's own error)."""
    from grip_lightning.data.contract import read_table

    names: set[str] = set()
    for split in splits:
        path = Path(folder) / f"{split}.parquet"
        if not path.is_file():
            return
        names.update(read_table(path, columns=["source"]).column("source").unique()
                     .to_pylist())
    if len(names) < folds:
        raise ValueError(f"folds {folds}: {folder} has only {len(names)} recordings in "
                         f"{'+'.join(splits)} to cut into folds (expected >= {folds})")
