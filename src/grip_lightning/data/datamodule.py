"""ScenesDataModule: prepared Parquet scenes -> padded SceneBatch with the fixed graph.

Batches are cut by index arithmetic on the contiguous split arrays (no per-item Python), the
graph is built for the whole batch in one vectorised call, and a whole batch is one dataset
item, so worker processes hand over finished batches.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import lightning as L
import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, Sampler

from grip_lightning.data.batch import SceneBatch
from grip_lightning.data.collate import ROTATIONS, Rotation, SceneCollator
from grip_lightning.data.contract import (
    SceneArrays,
    concat_arrays,
    load_split,
    observed_as_windows,
    read_manifest,
    read_schema,
    score_centers,
)
from grip_lightning.data.errors import ContractError
from grip_lightning.data.folds import check_folds, fold_mask
from grip_lightning.data.graph import GraphConfig, GraphNorm


class SceneBatches(Dataset):
    """Dataset whose item is a whole batch: ``ds[(batch_seed, scene_indices)] -> SceneBatch``."""

    def __init__(self, collator: SceneCollator) -> None:
        self.collator = collator

    def __len__(self) -> int:
        return self.collator.a.num_scenes

    def __getitem__(self, item: tuple[int, list[int], int | None]) -> SceneBatch:
        seed, indices, history = item
        return self.collator(indices, seed=seed, history=history)


class SceneBatchSampler(Sampler[tuple[int, list[int], int | None]]):
    """(batch seed, scene indices, split point) per batch; shuffled from (seed, epoch),
    sharded by rank. With ``splits`` each batch comes once per split point (history
    length), one after the other, with the same seed (the same rotation): the authors'
    schedule, one optimiser step per split point; else the split point is None (the
    prepared history).

    Why not RandomSampler + DistributedSampler: the order and each batch's augmentation
    seed must depend only on (seed, epoch, batch number), so a run resumed from a checkpoint
    replays exactly what an uninterrupted run sees, whatever the worker count. A whole batch
    is one dataset item. Under DDP each rank takes every world-th batch; training drops the
    remainder so every rank steps the same number of times.
    """

    def __init__(
        self,
        num_scenes: int,
        batch_size: int,
        shuffle: bool,
        seed: int = 0,
        sizes: np.ndarray | None = None,
        bucket_batches: int = 0,
        splits: list[int] | None = None,
    ) -> None:
        self.splits = splits
        self.num_scenes = num_scenes
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.seed = seed
        self.sizes = sizes
        self.bucket_batches = bucket_batches
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _shard(self) -> tuple[int, int]:
        if dist.is_available() and dist.is_initialized():
            return dist.get_rank(), dist.get_world_size()
        return 0, 1

    def _batches(self) -> list[tuple[int, list[int], int | None]]:
        epoch_seed = self.seed * 100_003 + self.epoch
        g = torch.Generator().manual_seed(epoch_seed)
        if self.shuffle:
            order = torch.randperm(self.num_scenes, generator=g).numpy()
        else:
            order = np.arange(self.num_scenes)
        bs = self.batch_size
        bucketed = self.shuffle and self.bucket_batches > 1 and self.sizes is not None
        if bucketed:
            # size buckets: within each chunk of `bucket_batches` batches, sort by agent
            # count so a batch pads to similar sizes (dense graph cost ~ B·N²), then shuffle
            # the batch order again
            chunk = bs * self.bucket_batches
            parts = []
            for i in range(0, len(order), chunk):
                c = order[i : i + chunk]
                parts.append(c[np.argsort(self.sizes[c], kind="stable")])
            order = np.concatenate(parts)
        cuts = [order[i : i + bs].tolist() for i in range(0, len(order), bs)]
        if bucketed:
            perm = torch.randperm(len(cuts), generator=g).tolist()
            cuts = [cuts[j] for j in perm]
        batches = [(epoch_seed * 1_000_003 + k, c) for k, c in enumerate(cuts)]
        rank, world = self._shard()
        if world > 1:
            if self.shuffle:
                batches = batches[: len(batches) - len(batches) % world]
            batches = batches[rank::world]
        splits = self.splits or [None]
        return [(seed, cut, h) for seed, cut in batches for h in splits]

    def __iter__(self):
        # a generator: the order is drawn at the first next(), after Lightning's set_epoch
        # (on resume Lightning creates the iterator before it sets the epoch)
        yield from self._batches()

    def __len__(self) -> int:
        return len(self._batches())


def _collate_identity(batch: SceneBatch) -> SceneBatch:
    return batch


def _extra_parts(spec: str) -> tuple[str, list[str]]:
    """``FOLDER`` or ``FOLDER:split+split`` -> the folder and its splits (default train)."""
    folder, _, splits = spec.partition(":")
    return folder, (splits or "train").split("+")


def _check_extra(spec: str, data_dir: Path) -> None:
    """An ``extra_train`` entry must be a prepared folder on ``data_dir``'s time grid, with
    the splits it names: refused when the data module is made, before any training."""
    folder, names = _extra_parts(spec)
    mine, theirs = read_manifest(data_dir), read_manifest(folder)
    for key in ("history", "future", "dt_seconds"):
        if theirs.get(key) != mine.get(key):
            raise ContractError(
                f"{folder}/manifest.json: extra_train needs {key} {mine.get(key)} as "
                f"{data_dir} has, got {theirs.get(key)} (grip prepare table --history/"
                "--future, --resample_dt for another frame rate)")
    for n in names:
        if not (Path(folder) / f"{n}.parquet").is_file():
            raise ContractError(f"{Path(folder) / n}.parquet: not found (extra_train "
                                f"{spec!r} names split {n!r})")


def _refuse_lanes(folder: Path, splits: list[str]) -> None:
    """``mirror_p`` on data with lane labels: one error at start-up (the collator would
    refuse it at the first batch), from the files' schema alone."""
    for split in splits:
        path = folder / f"{split}.parquet"
        if path.is_file() and "lane" in read_schema(path).names:
            raise ValueError(f"mirror_p: {path} has lane labels (NGSIM), whose left and "
                             "right a mirror would swap; use mirror_p 0")


class ScenesDataModule(L.LightningDataModule):
    """Serves a prepared dataset folder (``grip prepare`` output) as padded scene batches.

    Args:
        data_dir: prepared folder holding ``{split}.parquet`` + ``manifest.json``.
        d_close, hops, graph_norm, alpha, max_agents, history_only: the scene layout and
            fixed graph, see ``grip_lightning.data.graph.GraphConfig`` (their one home;
            ``hops`` and ``max_agents`` also size the model: the CLI links them there, as it
            links the manifest's history and future).
        rotate_p: probability of a random rotation of a training scene about its centre.
        rotation: ``uniform`` (any angle, the authors') or ``quarter`` (90, 180 or 270
            degrees: keeps roads on a grid-aligned map on the grid).
        mirror_p: beyond the paper: probability of mirroring a training scene (x -> -x
            after its rotation), so the net also learns from reflected scenes; not for data
            with lane labels (NGSIM).
        bucket_batches: training batches are drawn from size-sorted chunks of this many
            batches (0/1: plain shuffle); cuts the padding, and so the graph cost, ~5x.
        transductive: also train on the observed frames of ``transductive_split`` (the
            official test input; its future is unknown): each of its scenes is re-split into
            ``transductive_history`` steps of history and the rest of its observed steps as
            future (see ``observed_as_windows``); a list (the authors: 1..5) adds one copy
            per history length. The paper's "data augmentation" includes
            this; off by default, as it trains on the test input.
        split_points: the authors' schedule: every training batch also at each split point
            of its window (history ``split_min_history`` .. T-1, the rest as future, the
            graph rebuilt at the new last observed step), each its own optimiser step.
            Multiplies the steps per epoch by the number of split points.
        split_min_history: the shortest history of ``split_points`` (the authors': 1).
        extra_train: beyond the paper: other prepared folders whose scenes join training
            (``FOLDER`` takes its train split, ``FOLDER:train+val+test`` the splits named),
            e.g. ETH/UCY pedestrians prepared at ApolloScape's 0.5 s (``grip prepare table
            --resample_dt 0.5``). They need the same history, future and seconds per step;
            validation, test and the folds stay on ``data_dir``.
        train_split (and the others): a split name, or several joined by ``+``
            (``train+val+test``: every labelled recording, for a final submission model).
        folds, fold: K-fold validation over recordings (0: off, the prepared val split).
            With ``folds`` K >= 2 the ``train_split`` and ``val_split`` recordings are
            pooled and cut into K folds of whole recordings (``grip_lightning.data.folds``);
            fold ``fold`` validates, the other K - 1 train; the test split is untouched.
            ``grip fit ... --folds K`` trains one run per fold.
        score_on: ``scored`` (every agent present at the last observed step) or ``center``
            (only each scene's centre vehicle, NGSIM): which agents the val/test metrics
            count. Training always uses every scored agent.
    """

    def __init__(
        self,
        data_dir: str = "data/processed/apolloscape",
        batch_size: int = 64,
        eval_batch_size: int = 128,
        num_workers: int = 0,
        d_close: float = 10.0,
        hops: int = 1,
        graph_norm: GraphNorm = "paper",
        alpha: float = 0.001,
        max_agents: int = 120,
        rotate_p: float = 0.0,
        rotation: Rotation = "uniform",
        mirror_p: float = 0.0,
        seed: int = 0,
        bucket_batches: int = 20,
        history_only: bool = True,
        train_split: str = "train",
        val_split: str = "val",
        test_split: str = "test",
        predict_split: str = "test",
        transductive: bool = False,
        transductive_split: str = "submit",
        transductive_history: int | list[int] = 3,
        score_on: Literal["scored", "center"] = "scored",
        split_points: bool = False,
        split_min_history: int = 1,
        folds: int = 0,
        fold: int = 0,
        extra_train: list[str] | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(logger=False)  # the full config is logged (train/dashboards)
        self.graph = GraphConfig(d_close=d_close, hops=hops, graph_norm=graph_norm, alpha=alpha,
                                 max_agents=max_agents, history_only=history_only)
        if batch_size < 1 or eval_batch_size < 1:
            raise ValueError(f"batch sizes must be >= 1, got batch_size={batch_size}, "
                             f"eval_batch_size={eval_batch_size}")
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0 (0: load in the main process), got "
                             f"{num_workers}")
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        for name, p in (("rotate_p", rotate_p), ("mirror_p", mirror_p)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {p}")
        if rotation not in ROTATIONS:
            raise ValueError(f"rotation must be one of {ROTATIONS}, got {rotation!r}")
        if folds:
            if folds < 2 or not 0 <= fold < folds:
                raise ValueError(f"folds {folds}, fold {fold}: expected folds >= 2 and fold in "
                                 f"0..folds-1 (folds 0: the prepared val split)")
            shared = set(train_split.split("+")) & set(val_split.split("+"))
            if shared:
                raise ValueError(f"folds: train_split {train_split!r} and val_split "
                                 f"{val_split!r} share {sorted(shared)} (expected apart)")
            pool = [*train_split.split("+"), *val_split.split("+")]
            inside = set(test_split.split("+")) & set(pool)
            if inside:
                raise ValueError(f"folds: test_split {test_split!r} shares {sorted(inside)} "
                                 "with the folds' pool (train_split + val_split); the test "
                                 "split must stay out of it")
            check_folds(data_dir, pool, folds)
        elif fold:
            raise ValueError(f"fold {fold} needs folds >= 2")
        self.data_dir = Path(data_dir)
        if mirror_p > 0:
            _refuse_lanes(self.data_dir, train_split.split("+"))
        for spec in extra_train or []:
            _check_extra(spec, self.data_dir)
        self._arrays: dict[str, SceneArrays] = {}
        self._pool: SceneArrays | None = None  # the folds' train + val, loaded once

    @property
    def dt_seconds(self) -> float:
        """Seconds per step (manifest), for horizons in seconds (RMSE at 1..5 s)."""
        return float(read_manifest(self.data_dir)["dt_seconds"])

    @property
    def history(self) -> int:
        """Observed steps per window (manifest): the model's ``history``."""
        return int(read_manifest(self.data_dir)["history"])

    @property
    def future(self) -> int:
        """Predicted steps per window (manifest): the model's ``future``."""
        return int(read_manifest(self.data_dir)["future"])

    def arrays(self, split: str) -> SceneArrays:
        """The split's arrays, loaded once."""
        if split not in self._arrays:
            hp = self.hparams
            if hp.folds and split in (hp.train_split, hp.val_split):
                a = self._fold_part(validation=split == hp.val_split)
            else:
                a = self._load(split)
            if hp.extra_train and split == hp.train_split:
                a = concat_arrays([a, *(self._extra(spec) for spec in hp.extra_train)])
            if hp.transductive and split == hp.train_split:
                observed = load_split(self.data_dir, hp.transductive_split)
                hs = hp.transductive_history
                hs = [hs] if isinstance(hs, int) else list(hs)
                if not hs:
                    raise ValueError("transductive_history: give at least one history length")
                a = concat_arrays([a, *(observed_as_windows(observed, h) for h in hs)])
            # history_only is against the prepared history; split points re-split the train
            # windows later, where an agent first seen after it is observed (the collator
            # scores each view at its own last observed step)
            resplit = hp.split_points and split == hp.train_split
            a = a.with_history_only() if self.graph.history_only and not resplit else a
            if hp.score_on == "center" and split != hp.train_split:
                a = score_centers(a)
            self._arrays[split] = a
        return self._arrays[split]

    def _load(self, split: str) -> SceneArrays:
        names = split.split("+")
        if len(names) == 1:
            return load_split(self.data_dir, names[0])
        return concat_arrays([load_split(self.data_dir, n) for n in names])

    def _extra(self, spec: str) -> SceneArrays:
        """One ``extra_train`` entry's scenes (checked at construction)."""
        folder, names = _extra_parts(spec)
        return concat_arrays([load_split(folder, n) for n in names])

    def _fold_part(self, validation: bool) -> SceneArrays:
        """Fold ``fold`` of the pooled train + val recordings, or the other folds."""
        hp = self.hparams
        if self._pool is None:
            self._pool = self._load(f"{hp.train_split}+{hp.val_split}")
        in_fold = fold_mask(self._pool.source, hp.folds, hp.fold)
        return self._pool.select_scenes(in_fold if validation else ~in_fold)

    def collator(self, split: str, train: bool = False) -> SceneCollator:
        hp = self.hparams
        return SceneCollator(self.arrays(split), self.graph, hp.rotate_p if train else 0.0,
                             hp.rotation, mirror_p=hp.mirror_p if train else 0.0)

    def split_histories(self, split: str) -> list[int] | None:
        """The split points a training batch of ``split`` is trained at (None: its own)."""
        if not self.hparams.split_points:
            return None
        steps = self.arrays(split).pos.shape[1]
        lo = self.hparams.split_min_history
        if not 1 <= lo < steps:
            raise ValueError(f"split_min_history {lo}: must be in 1..{steps - 1}")
        return list(range(lo, steps))

    def _loader(self, split: str, train: bool) -> DataLoader:
        hp = self.hparams
        ds = SceneBatches(self.collator(split, train))
        batches = SceneBatchSampler(
            len(ds), hp.batch_size if train else hp.eval_batch_size, shuffle=train, seed=hp.seed,
            sizes=ds.collator.a.sizes, bucket_batches=hp.bucket_batches,
            splits=self.split_histories(split) if train else None,
        )
        return DataLoader(
            ds,
            sampler=batches,
            batch_size=None,
            collate_fn=_collate_identity,
            num_workers=hp.num_workers,
            persistent_workers=hp.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.hparams.train_split, train=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.hparams.val_split, train=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.hparams.test_split, train=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader(self.hparams.predict_split, train=False)
