"""What each logger shows of a run, so that dashboards line runs up as ``grip compare`` does.

* The **full resolved config** (every section: trainer, model, data, run, seed_everything,
  ckpt_path) goes to every logger at the start of a fit / validate / test: wandb's config
  (nested), TensorBoard's HPARAMS tab (flattened keys), the CSV logger's ``hparams.yaml``.
  Lightning's own hyperparameter logging is off (``save_hyperparameters(logger=False)`` in
  the module and data module): it logs only the two classes' arguments, and refuses a run
  in which both have a key of one name with different values (``data.seed`` beside
  ``model.seed``).
* The **summary**: the best epoch's validation metrics (``best/val/*``, ``best/epoch``: the
  epoch the checkpoint callback keeps) and the test metrics, computed from the run's own
  ``metrics.csv`` by ``train.run_summary.summary``, the function ``grip compare`` reads with.
  wandb's summary gets them (and its ``val/*`` entries are the best epoch's, not the last's);
  TensorBoard gets them as scalars, which its HPARAMS tab shows beside the config.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import Callback

from grip_lightning.train.run_summary import MetricsError, flatten, summary

#: the official rule's figures, as HPARAMS metrics (declared before any value exists)
RULE_KEYS = ("wsade", "wsfde", "ade_vehicle", "ade_pedestrian", "ade_bicycle", "fde_vehicle",
             "fde_pedestrian", "fde_bicycle")
HPARAM_METRICS = ("best/epoch", *(f"best/val/{k}" for k in RULE_KEYS),
                  *(f"test/{k}" for k in RULE_KEYS))


def _plain(value: Any) -> Any:
    """A config value as a dashboard can store it: numbers, strings, bools, None; anything
    else (a list of callbacks, a class path dict) as its text."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def plain_tree(value: Any) -> Any:
    """A resolved config (jsonargparse Namespaces, Paths) as nested plain data."""
    if hasattr(value, "as_dict"):
        value = value.as_dict()
    if isinstance(value, dict):
        return {str(k): plain_tree(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        items = [plain_tree(v) for v in value]
        return items if all(v is None or isinstance(v, (bool, int, float, str))
                            for v in items) else str(items)
    return _plain(value)


def _loggers(trainer: L.Trainer) -> list[Any]:
    return list(trainer.loggers or [])


class DashboardSummary(Callback):
    """Full config at the start, the run's summary at the end of fit and test (rank zero)."""

    def __init__(self, config: dict[str, Any], run_dir: Path) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        self._logged = False

    # -- the config -------------------------------------------------------------------------
    def _log_config(self, trainer: L.Trainer) -> None:
        if self._logged or not trainer.is_global_zero:
            return
        self._logged = True
        flat = {k: _plain(v) for k, v in flatten(self.config).items()}
        for logger in _loggers(trainer):
            kind = type(logger).__name__
            if kind == "WandbLogger":
                logger.experiment.config.update(self.config, allow_val_change=True)
            elif kind == "TensorBoardLogger":
                # the metrics named here are what the HPARAMS tab shows; their values are the
                # scalars of the same names, written by _log_summary
                logger.log_hyperparams(flat, metrics={k: math.nan for k in HPARAM_METRICS})
            else:
                logger.log_hyperparams(flat)

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._log_config(trainer)

    def on_validation_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.state.fn == "validate":
            self._log_config(trainer)

    def on_test_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._log_config(trainer)

    # -- the summary ------------------------------------------------------------------------
    def _log_summary(self, trainer: L.Trainer) -> None:
        if not trainer.is_global_zero:
            return
        loggers = _loggers(trainer)
        for logger in loggers:
            if type(logger).__name__ == "ResumableCSVLogger":
                logger.save()  # metrics.csv holds every row logged so far
        csv = self.run_dir / "metrics.csv"
        if not csv.is_file():
            return
        try:
            figures = summary(csv)
        except MetricsError:
            return  # nothing the dashboards could show; grip compare says why
        if not figures:
            return
        for logger in loggers:
            kind = type(logger).__name__
            if kind == "WandbLogger":
                run = logger.experiment
                run.summary.update(figures)
                # the runs table's val/* columns: the best epoch's, as checkpointing keeps
                run.summary.update({k[len("best/"):]: v for k, v in figures.items()
                                    if k.startswith("best/val/")})
            elif kind == "TensorBoardLogger":
                logger.log_metrics(figures, step=trainer.global_step + 1)
                logger.experiment.flush()

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._log_summary(trainer)

    def on_test_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._log_summary(trainer)
