"""One line per epoch on stdout when the progress bar is off.

Runs that log to a file (``make -j2 submit``'s members, ``grip ablation`` and sweep trials)
turn the bar off, since its redraws fill a log; without it a 30-minute fit said nothing
until it ended. The line names the epoch, the losses and validation figures of it, and
its wall time, so ``tail -f`` on the log shows where the run is."""

from __future__ import annotations

import sys
import time

import lightning as L
from lightning.pytorch.callbacks import Callback

#: the epoch figures printed, in this order, when the run logged them
KEYS = ("train/loss_epoch", "val/wsade", "val/wsfde")


def epoch_line(epoch: int, max_epochs: int, metrics: dict[str, float], seconds: float) -> str:
    """``epoch 3/45: train/loss 1.2345  val/wsade 1.3456  27.1 s`` (epoch counted from 1)."""
    parts = [f"{key.removesuffix('_epoch')} {metrics[key]:.4f}" for key in KEYS
             if key in metrics]
    return f"epoch {epoch + 1}/{max_epochs}: " + "  ".join([*parts, f"{seconds:.1f} s"])


class EpochLine(Callback):
    """Prints :func:`epoch_line` at the end of each training epoch (after its validation)."""

    def __init__(self) -> None:
        self._start = time.perf_counter()

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._start = time.perf_counter()

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items()
                   if k in KEYS and v.numel() == 1}
        line = epoch_line(trainer.current_epoch, trainer.max_epochs or 0, metrics,
                          time.perf_counter() - self._start)
        print(line, flush=True, file=sys.stdout)
