"""GripModule: loss, optimiser, metrics and logging around any trajectory model.

The model is a plain ``nn.Module`` with the forward signature
``(hist_pos, hist_valid, adjacency, agent_mask) -> future positions``; this module never
looks inside it, so GRIP++ and the baselines run through the same training and evaluation
code (forecasts outside training: ``grip_lightning.deploy.Predictor``, behind ``grip
predict``). The network's constructor config is kept in ``hparams["net"]`` as plain data
(class path + init args), so checkpoints load in weights-only mode.
"""

from __future__ import annotations

import inspect
import math
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import lightning as L
import torch
from lightning.pytorch.callbacks import EMAWeightAveraging
from torch import Tensor, nn

from grip_lightning.data.batch import SceneBatch
from grip_lightning.data.graph import GraphConfig
from grip_lightning.eval.metrics import (
    CLASS_WEIGHTS,
    ApolloMetrics,
    ClassErrorPerStep,
    RMSEPerStep,
    agent_class,
)
from grip_lightning.models.registry import net_config, net_from_checkpoint, plain

LossName = Literal["distance", "wsade", "velocity_l1", "nll", "position_mse"]

#: the metres positions are divided by in ``position_mse`` (the authors' 2019-05-15 code)
POSITION_MSE_SCALE = 150.0


class NonFiniteLossError(RuntimeError):
    """Training produced a NaN/inf loss: stop rather than train on garbage."""


def masked_distance(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Paper loss: mean Euclidean error over the (agent, future step) pairs in ``mask``."""
    err = torch.linalg.vector_norm(pred - target, dim=-1)
    return (err * mask).sum() / mask.sum().clamp_min(1)


def wsade_weighted_distance(
    pred: Tensor, target: Tensor, mask: Tensor, agent_type: Tensor
) -> Tensor:
    """The official rule's shape as a loss: Σ_c w_c · mean error of class c in the batch.

    Plain mean error lets vehicles (large errors, many agents) dominate, while WSADE puts
    0.58 of its weight on pedestrians; this aligns the objective with the score. Type 5 and
    padding carry no weight; a class absent from the batch contributes nothing.
    """
    err = torch.linalg.vector_norm(pred - target, dim=-1) * mask
    cls = agent_class(agent_type)[:, :, None].expand_as(err)
    loss = err.new_zeros(())
    for c, w in enumerate(CLASS_WEIGHTS):
        sel = (cls == c) & mask
        loss = loss + w * (err * sel).sum() / sel.sum().clamp_min(1)
    return loss


def masked_velocity_l1(pred: Tensor, batch: SceneBatch, mask: Tensor) -> Tensor:
    """The authors' loss: masked L1 on per-step displacements (first from the last observed)."""
    h = batch.history
    last = batch.pos[:, :, h - 1 : h]
    pred_full = torch.cat([last, pred], dim=2)
    true_full = batch.pos[:, :, h - 1 :]
    vmask = mask & batch.valid[:, :, h - 1 : -1]  # both ends of the displacement exist
    dv = (pred_full.diff(dim=2) - true_full.diff(dim=2)).abs().sum(-1)
    return (dv * vmask).sum() / vmask.sum().clamp_min(1)


def masked_position_mse(pred: Tensor, target: Tensor, mask: Tensor,
                        scale: float = POSITION_MSE_SCALE) -> Tensor:
    """The authors' loss at their commit of 2019-05-15 (their training script): the squared
    error of (x, y) / ``scale`` summed over the (agent, future step) points in ``mask``,
    over the number of those points."""
    err = ((pred - target) / scale).square().sum(-1)
    return (err * mask).sum() / mask.sum().clamp_min(1)


def rmse_at_seconds(per_step: list[float], dt: float | None) -> dict[int, float]:
    """RMSE at whole-second horizons (NGSIM reports 1..5 s) from the per-step RMSE."""
    if not dt:
        return {}
    out = {}
    for sec in range(1, int(len(per_step) * dt + 1e-9) + 1):
        step = round(sec / dt)
        if abs(step * dt - sec) < 1e-6 and 1 <= step <= len(per_step):
            out[sec] = per_step[step - 1]
    return out


class WeightAverage(EMAWeightAveraging):
    """Lightning's EMA callback, quiet where it has nothing to restore: outside fit (a test
    or validate, ``run.test_after_fit`` too) a fresh one replaces fit's
    (``configure_callbacks`` replaces callbacks of the same class), and the checkpoint's
    ``state_dict`` already holds the average to score."""

    def on_load_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule,
                           checkpoint: dict[str, Any]) -> None:
        if self._average_model is not None:
            super().on_load_checkpoint(trainer, pl_module, checkpoint)


class GripModule(L.LightningModule):
    """Trains and evaluates a trajectory network on SceneBatches.

    Args:
        net: the network (GripPP, ConstantVelocity, ...).
        lr: Adam learning rate.
        weight_decay: Adam weight decay.
        loss: ``distance`` (the paper's mean Euclidean error), ``wsade`` (the same error
            weighted per class as the official score), ``velocity_l1`` (the authors') or
            ``nll``: the net's own objective for a Gaussian output (``VLSTM``, ``CSLSTM``),
            through its ``training_loss`` hook (see :meth:`GripModule.net_loss`); val/test
            ``loss`` is then the mean's distance error (metrics always use the mean); or
            ``position_mse``: the authors' earlier loss (their commit of 2019-05-15, row B1
            as their code had it, ``AuthorsGRIP``): the squared error of (x, y) / 150 m
            summed over the masked future points, over their count.
        pretrain_epochs: with ``loss: nll``, the first epochs minimise the net's squared
            error of the mean (``kind="mse"``) before the NLL, as Deo & Trivedi train.
        lr_schedule: ``none``, ``cosine`` (to 0 over max_epochs) or ``step`` (×0.1 at 2/3).
        plot_scenes: validation scenes drawn into a figure each epoch (0: none).
        seed: the global RNG (dropout) is reseeded from (seed, step) before each training
            step, so a run resumed from a checkpoint replays exactly.
        train_all_splits: the authors' trick: train each batch at every split point of its
            window (history 2..T-1, the rest as future, graph rebuilt at the new last
            observed step) and average the losses; ~T-2 times the work per step.
        ema_decay: beyond the paper: an exponential moving average of the weights (and
            BatchNorm statistics) over the training steps, with this decay per step (0: off).
            Validation, the checkpoints and so the test and every forecast use the average
            (Lightning's ``EMAWeightAveraging``); training continues on the raw weights.
    """

    def __init__(
        self,
        net: nn.Module,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        loss: LossName = "distance",
        lr_schedule: Literal["none", "cosine", "step"] = "none",
        plot_scenes: int = 4,
        seed: int = 0,
        train_all_splits: bool = False,
        pretrain_epochs: int = 0,
        ema_decay: float = 0.0,
    ) -> None:
        super().__init__()
        self.net = net
        # Under LightningCLI the given config (class_path + init_args) is saved as is;
        # otherwise the network describes itself. Either way: plain data only (so Lightning's
        # warning about saving an nn.Module does not apply: it is replaced just below).
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*is an instance of `nn.Module`")
            self.save_hyperparameters(logger=False)  # the full config is logged (train/dashboards)
        given = self.hparams.get("net")
        self.hparams["net"] = net_config(net) if isinstance(given, nn.Module) else plain(given)
        if loss not in ("distance", "wsade", "velocity_l1", "nll", "position_mse"):
            raise ValueError(f"loss must be distance, wsade, velocity_l1, nll or position_mse, "
                             f"got {loss!r}")
        if loss == "nll" and not callable(getattr(net, "training_loss", None)):
            raise ValueError(f"loss: nll needs a net with a Gaussian output (a training_loss "
                             f"method: VLSTM, CSLSTM); {type(net).__name__} has none")
        if not 0.0 <= ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1) (0: off), got {ema_decay}")
        if pretrain_epochs < 0:
            raise ValueError(f"pretrain_epochs must be >= 0, got {pretrain_epochs}")
        # checked here, not at the first optimiser step minutes later
        if not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"lr must be a finite number > 0, got {lr}")
        if not (math.isfinite(weight_decay) and weight_decay >= 0):
            raise ValueError(f"weight_decay must be a finite number >= 0, got {weight_decay}")
        if plot_scenes < 0:
            raise ValueError(f"plot_scenes must be >= 0 (0: none), got {plot_scenes}")
        if lr_schedule not in ("none", "cosine", "step"):
            raise ValueError(f"lr_schedule must be none, cosine or step, got {lr_schedule!r}")
        self.val_metrics = ApolloMetrics()
        self.test_metrics = ApolloMetrics()
        self.val_rmse: RMSEPerStep | None = None
        self.test_rmse: RMSEPerStep | None = None
        self.test_steps: ClassErrorPerStep | None = None
        self._plot_batch: tuple[SceneBatch, Tensor] | None = None

    @classmethod
    def from_checkpoint(cls, path: str | Path, map_location: str = "cpu") -> GripModule:
        """Rebuild from a checkpoint, unpickling nothing but tensors and plain data."""
        return cls.from_checkpoint_dict(torch.load(path, map_location=map_location,
                                                   weights_only=True))

    @classmethod
    def from_checkpoint_dict(cls, ckpt: dict[str, Any]) -> GripModule:
        """:meth:`from_checkpoint` for a checkpoint already loaded (weights-only); every
        weight is loaded (``models.registry.net_from_checkpoint``)."""
        hp = dict(ckpt["hyper_parameters"])
        hp.pop("net")
        net = net_from_checkpoint(ckpt)
        return cls(net=net, **{k: v for k, v in hp.items() if not k.startswith("_")})

    # -- forward / loss ----------------------------------------------------------------------
    def forward(self, batch: SceneBatch, need: Tensor | None = None) -> Tensor:
        """Predictions (B, N, Tf, 2); ``need`` (B, N): the future steps each agent must have
        predicted (see ``GripPP.forward``); None, or a net without that argument: all."""
        args = (batch.hist_pos, batch.hist_valid, batch.adjacency, batch.agent_mask)
        extra = batch.net_inputs(getattr(self.net, "extra_inputs", ()))
        if need is None or not self._net_takes_need():
            return self.net(*args, **extra)
        return self.net(*args, need=need, **extra)

    def _net_takes_need(self) -> bool:
        """Whether the net's forward has a ``need`` argument (any net with the 4-argument
        forward can be trained; it then predicts everything)."""
        if "_takes_need" not in self.__dict__:
            params = inspect.signature(self.net.forward).parameters
            self.__dict__["_takes_need"] = "need" in params
        return self.__dict__["_takes_need"]

    def loss_horizon(self, batch: SceneBatch) -> Tensor:
        """(B, N) int: per agent, the future steps up to its last one with weight in the loss.

        Only these predictions matter to training. ~20 % of the agents decoded at the last
        observed step have no future truth, or are type 5 (which the ``wsade`` loss does not
        weigh), and a third of the rest have no truth for the last steps; those decoder rows
        and steps are skipped.
        """
        mask = self.loss_mask(batch)
        steps = torch.arange(1, mask.shape[-1] + 1, device=mask.device)
        horizon = (mask.long() * steps).amax(dim=-1)
        if self.hparams.loss == "wsade":
            horizon = horizon * (agent_class(batch.agent_type) >= 0)
        return horizon

    def training_loss(self, batch: SceneBatch) -> Tensor:
        """The loss a training step minimises (also what ``grip bench train`` times)."""
        if self.hparams.train_all_splits:
            views = self.split_views(batch)
            return torch.stack([self._loss_of(v) for v in views]).mean()
        return self._loss_of(batch)

    def _loss_of(self, batch: SceneBatch) -> Tensor:
        if self.hparams.loss == "nll":
            return self.net_loss(batch)
        return self.compute_loss(self(batch, need=self.loss_horizon(batch)), batch)

    def net_loss(self, batch: SceneBatch) -> Tensor:
        """``loss: nll``: the net's own objective, ``net.training_loss(hist_pos, hist_valid,
        adjacency, agent_mask, fut_pos=, fut_mask=, kind=, **inputs)``; kind is ``mse`` for
        the first ``pretrain_epochs`` epochs, then ``nll``. Inputs: the net's
        ``extra_inputs`` (required) and ``train_inputs`` (labels such as ``lat_maneuver``;
        None when the data has no such field, so the net can fall back). The module stays
        model-agnostic: what the distribution is, and any classification term, is the net's.
        """
        kind = "mse" if self.current_epoch < self.hparams.pretrain_epochs else "nll"
        extra = batch.net_inputs(getattr(self.net, "extra_inputs", ()))
        labels = {n: getattr(batch, n, None) for n in getattr(self.net, "train_inputs", ())}
        return self.net.training_loss(
            batch.hist_pos, batch.hist_valid, batch.adjacency, batch.agent_mask,
            fut_pos=batch.fut_pos, fut_mask=self.loss_mask(batch), kind=kind, **extra, **labels)

    def loss_mask(self, batch: SceneBatch) -> Tensor:
        # agents seen at the last observed step, at future steps where the truth exists
        return batch.fut_valid & batch.scored[:, :, None]

    def compute_loss(self, pred: Tensor, batch: SceneBatch) -> Tensor:
        mask = self.loss_mask(batch)
        if self.hparams.loss == "velocity_l1":
            return masked_velocity_l1(pred, batch, mask)
        if self.hparams.loss == "wsade":
            return wsade_weighted_distance(pred, batch.fut_pos, mask, batch.agent_type)
        if self.hparams.loss == "position_mse":
            return masked_position_mse(pred, batch.fut_pos, mask)
        return masked_distance(pred, batch.fut_pos, mask)  # distance, and nll's eval loss

    @property
    def trainable(self) -> bool:
        return any(p.requires_grad for p in self.parameters())

    def on_train_epoch_start(self) -> None:
        self._epoch_started = time.perf_counter()

    def on_train_epoch_end(self) -> None:
        # the epoch's wall seconds (training and its validation): grip compare sums them into
        # a run's wall time, which survives resumes (file times would not)
        started = getattr(self, "_epoch_started", None)
        if started is not None:
            self.log("time/epoch_s", time.perf_counter() - started)

    def on_train_batch_start(self, batch: SceneBatch, batch_idx: int) -> None:
        # dropout draws depend on (seed, step) only: a resumed run replays them exactly
        torch.manual_seed(self.hparams.seed * 1_000_003 + self.global_step)

    def split_views(self, batch: SceneBatch) -> list[SceneBatch]:
        """The batch re-split at every history length 2..T-1 (``train_all_splits``), each
        graph rebuilt at its new last observed step with the batch's own graph settings."""
        graph = batch.graph or GraphConfig()
        future = batch.future
        steps = batch.pos.shape[2]
        views = []
        for h in range(2, steps):
            end = h + future
            pad = max(end - steps, 0)
            pos = torch.nn.functional.pad(batch.pos[:, :, :end], (0, 0, 0, pad))
            valid = torch.nn.functional.pad(batch.valid[:, :, :end], (0, pad))
            present = valid[:, :, h - 1] & batch.agent_mask
            adjacency = graph.adjacency(pos[:, :, h - 1], present, real=batch.agent_mask)
            heading = None if batch.heading is None else \
                torch.nn.functional.pad(batch.heading[:, :, :end], (0, pad))
            views.append(replace(batch, pos=pos, valid=valid, scored=present,
                                 adjacency=adjacency, history=h, heading=heading,
                                 **batch.split_labels(h)))
        return views

    def training_step(self, batch: SceneBatch, batch_idx: int) -> Tensor | None:
        loss = self.training_loss(batch)
        if not torch.isfinite(loss):
            raise NonFiniteLossError(
                f"non-finite training loss ({loss.item()}) at epoch {self.current_epoch}, "
                f"step {self.global_step}: stopping. Lower model.lr, check the data, or resume "
                "from the last good checkpoint."
            )
        self.log("train/loss", loss, prog_bar=True, on_step=True, on_epoch=True,
                 batch_size=batch.pos.shape[0])
        return loss if self.trainable else None

    # -- evaluation --------------------------------------------------------------------------
    def _eval_step(self, batch: SceneBatch, stage: str) -> Tensor:
        pred = self(batch)
        metrics = self.val_metrics if stage == "val" else self.test_metrics
        metrics.update_from_batch(pred, batch)
        rmse = self._rmse(stage, batch.future, pred.device)
        rmse.update_from_batch(pred, batch)
        if stage == "test":
            if self.test_steps is None or self.test_steps.num_steps != batch.future:
                self.test_steps = ClassErrorPerStep(batch.future).to(pred.device)
            self.test_steps.update_from_batch(pred, batch)
        loss = self.compute_loss(pred, batch)
        self.log(f"{stage}/loss", loss, on_epoch=True, batch_size=batch.pos.shape[0])
        return pred

    def _rmse(self, stage: str, steps: int, device: torch.device) -> RMSEPerStep:
        attr = f"{stage}_rmse"
        m = getattr(self, attr)
        if m is None or m.num_steps != steps:
            m = RMSEPerStep(steps).to(device)
            setattr(self, attr, m)
        return m

    def _log_epoch(self, stage: str) -> dict[str, float]:
        metrics = self.val_metrics if stage == "val" else self.test_metrics
        values = {f"{stage}/{k}": v.float() for k, v in metrics.compute().items()}
        rmse = getattr(self, f"{stage}_rmse")
        if rmse is not None:
            per_step = rmse.compute().tolist()
            for t, v in enumerate(per_step, start=1):
                values[f"{stage}/rmse_t{t}"] = torch.tensor(v, dtype=torch.float32)
            for sec, v in rmse_at_seconds(per_step, self._dt_seconds()).items():
                values[f"{stage}/rmse_{sec}s"] = torch.tensor(v, dtype=torch.float32)
            rmse.reset()
        metrics.reset()
        headline = f"{stage}/wsade"
        # a class without ground truth (pedestrians in NGSIM) has no ADE / FDE: not logged,
        # rather than a nan column on every dashboard (the values are synced: same keys on
        # every rank)
        values = {k: v for k, v in values.items() if k == headline or bool(torch.isfinite(v))}
        self.log(headline, values[headline], prog_bar=True)
        self.log_dict({k: v for k, v in values.items() if k != headline})
        return {k: float(v) for k, v in values.items()}

    def _dt_seconds(self) -> float | None:
        try:
            dm = getattr(self.trainer, "datamodule", None)
        except RuntimeError:  # not attached to a Trainer (a bare module in a notebook)
            return None
        try:
            return float(dm.dt_seconds) if dm is not None else None
        except (AttributeError, KeyError, OSError, ValueError):
            return None

    def validation_step(self, batch: SceneBatch, batch_idx: int) -> None:
        pred = self._eval_step(batch, "val")
        if batch_idx == 0 and self.hparams.plot_scenes > 0:
            self._plot_batch = (batch, pred.detach())

    def on_validation_epoch_end(self) -> None:
        self._log_epoch("val")
        if self._plot_batch is not None and not self.trainer.sanity_checking:
            self._log_figure(*self._plot_batch)
        self._plot_batch = None

    def test_step(self, batch: SceneBatch, batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def on_test_epoch_end(self) -> None:
        self._log_epoch("test")
        if self.test_steps is not None:
            per_step = self.test_steps.as_dict()  # synced across processes
            self.test_steps.reset()
            if self.hparams.plot_scenes > 0:
                from grip_lightning.eval.figures import errors_figure

                self._save_figure(errors_figure({"test": per_step}), "test/ade_per_step",
                                  "test_ade_per_step.png")

    def predict_step(self, batch: SceneBatch, batch_idx: int) -> dict[str, Tensor]:
        """For ``Trainer.predict`` called from Python; ``grip predict`` goes through
        ``deploy.Predictor`` (files, the official format, exported models) instead."""
        pred = self(batch)
        return {"pred_world": batch.to_world(pred), "batch": batch}  # type: ignore[dict-item]

    def _log_figure(self, batch: SceneBatch, pred: Tensor) -> None:
        from grip_lightning.eval.figures import scenes_figure

        fig = scenes_figure(batch, pred, n=self.hparams.plot_scenes)
        self._save_figure(fig, "val/scenes", f"val_scenes_epoch{self.current_epoch:03d}.png")

    def _save_figure(self, fig: Any, key: str, name: str) -> None:
        """PNG under the run's ``figures/``, and to wandb / TensorBoard when the run logs
        there. The figure is a bare matplotlib ``Figure`` (no pyplot state to close).

        Called on every process: ``trainer.log_dir`` is a collective (broadcast) under DDP.
        """
        log_dir = self.trainer.log_dir or self.trainer.default_root_dir
        if self.trainer.is_global_zero:
            out = Path(log_dir) / "figures"
            out.mkdir(parents=True, exist_ok=True)
            fig.savefig(out / name, dpi=90)
            for logger in self.loggers:
                if type(logger).__name__ == "WandbLogger":
                    logger.log_image(key, [str(out / name)], step=self.global_step)
                elif type(logger).__name__ == "TensorBoardLogger":
                    logger.experiment.add_figure(key, fig, global_step=self.global_step,
                                                 close=False)

    # -- optimisation ------------------------------------------------------------------------
    def configure_callbacks(self) -> list[Any]:
        """The weight average of ``ema_decay`` (none when it is 0)."""
        if not self.hparams.get("ema_decay"):
            return []
        return [WeightAverage(decay=float(self.hparams.ema_decay))]

    def configure_optimizers(self) -> Any:
        params = [p for p in self.parameters() if p.requires_grad]
        if not params:
            return None  # parameter-free baselines: fit is evaluation only
        # fused: one kernel per step for all parameters (~4x faster than the per-tensor loop
        # on CPU); the same update rule
        fused = all(p.device.type in ("cpu", "cuda") and p.dtype.is_floating_point
                    for p in params)
        opt = torch.optim.Adam(params, lr=self.hparams.lr, weight_decay=self.hparams.weight_decay,
                               fused=fused or None)
        sched = self.hparams.lr_schedule
        if sched == "none":
            return opt
        epochs = max(int(self.trainer.max_epochs or 1), 1)
        if sched == "cosine":
            s = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs)
        elif sched == "step":
            s = torch.optim.lr_scheduler.StepLR(opt, step_size=max(math.ceil(epochs * 2 / 3), 1),
                                                gamma=0.1)
        else:
            raise ValueError(f"lr_schedule must be none, cosine or step, got {sched!r}")
        return {"optimizer": opt, "lr_scheduler": {"scheduler": s, "interval": "epoch"}}
