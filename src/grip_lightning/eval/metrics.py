"""Trajectory metrics: the official ApolloScape rule, NGSIM RMSE per step, plain ADE/FDE.

The ApolloScape rule itself lives in :mod:`grip_lightning.eval.rule` (re-exported here), written
once over the array API: it reduces a batch to *sufficient statistics* (sums and counts per
class) and everything else is built on them:

* ``ApolloMetrics`` (torchmetrics) keeps the statistics as ``sum``-reduced float64 states, so
  DDP sync, chunked updates and merging are exact, and only ``compute()`` divides;
* the file-based ``grip evaluate --pred`` calls :func:`apollo_stats` on numpy arrays and
  :func:`combine` once, without importing this module (or torch).

See :mod:`grip_lightning.eval.rule` for the official rule and the conventions chosen where its
text is silent (valid pairs only, FDE at the last step, empty classes).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor
from torchmetrics import Metric

from grip_lightning.data.batch import SceneBatch
from grip_lightning.eval.rule import (
    CLASS_NAMES,
    CLASS_WEIGHTS,
    METRIC_KEYS,
    MISSING_PENALTY_M,
    ApolloStats,
    EmptyClass,
    _check_shapes,
    _step_errors,
    agent_class,
    apollo_stats,
    combine,
    step_stats,
)

__all__ = [
    "ADEFDE",
    "CLASS_NAMES",
    "CLASS_WEIGHTS",
    "METRIC_KEYS",
    "MISSING_PENALTY_M",
    "ApolloMetrics",
    "ApolloStats",
    "ClassErrorPerStep",
    "RMSEPerStep",
    "agent_class",
    "apollo_stats",
    "apollo_stats_from_batch",
    "combine",
    "step_stats",
]


def apollo_stats_from_batch(
    pred: Tensor,
    batch: SceneBatch,
    missing: Tensor | None = None,
    missing_penalty: float = MISSING_PENALTY_M,
) -> ApolloStats:
    """:func:`apollo_stats` with target, valid, scored and types taken from a SceneBatch.

    ``pred`` is (B, N, future, 2) in the batch's scene frame.
    """
    return apollo_stats(
        pred,
        batch.fut_pos,
        batch.fut_valid,
        batch.scored,
        batch.agent_type,
        missing=missing,
        missing_penalty=missing_penalty,
    )


class _Float64Metric(Metric):
    """Metric whose sum/count states stay float64 through ``.to(dtype)``.

    torchmetrics guards ``.half()``/``.float()`` but not ``Module.to(dtype)``, which Lightning's
    "16-true"/"bf16-true" precision applies to the whole LightningModule: bf16 counts would stop
    counting at 256. Here states (and defaults) only ever follow the *device*.
    """

    def _apply(
        self, fn: Callable[[Tensor], Tensor], exclude_state: Sequence[str] = ()
    ) -> _Float64Metric:
        names = tuple(self._defaults)
        this = super()._apply(fn, exclude_state=(*exclude_state, *names))
        for key in names:
            if key in exclude_state:
                continue
            default, current = this._defaults[key], getattr(this, key)
            dev = fn(torch.zeros(1, device=current.device)).device
            this._defaults[key] = default.to(dev)
            setattr(this, key, current.to(dev))
        this._computed = None  # may have been cast; it is recomputed from the states
        return this


class ApolloMetrics(_Float64Metric):
    """Official ApolloScape ADE/FDE per class and WSADE/WSFDE, accumulated over a whole epoch.

    States are the float64 sums and counts of :class:`ApolloStats` reduced with ``sum``, so the
    result is exactly the pooled official figure whatever the batching or number of processes.
    ``compute()`` returns a dict (keys :data:`METRIC_KEYS`); log it with ``log_dict``.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    ade_sum: Tensor
    ade_count: Tensor
    fde_sum: Tensor
    fde_count: Tensor

    def __init__(
        self,
        empty_class: EmptyClass = "zero",
        missing_penalty: float = MISSING_PENALTY_M,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        if empty_class not in ("zero", "nan"):
            raise ValueError(f"empty_class must be 'zero' or 'nan', got {empty_class!r}")
        self.empty_class: EmptyClass = empty_class
        self.missing_penalty = float(missing_penalty)
        for name in ("ade_sum", "ade_count", "fde_sum", "fde_count"):
            self.add_state(name, torch.zeros(3, dtype=torch.float64), dist_reduce_fx="sum")

    def update(
        self,
        pred: Tensor,
        target: Tensor,
        valid: Tensor,
        scored: Tensor,
        agent_type: Tensor,
        missing: Tensor | None = None,
    ) -> None:
        """Add a batch; shapes as in :func:`apollo_stats`."""
        st = apollo_stats(pred, target, valid, scored, agent_type, missing, self.missing_penalty)
        self.ade_sum += st.ade_sum.to(self.ade_sum)
        self.ade_count += st.ade_count.to(self.ade_count)
        self.fde_sum += st.fde_sum.to(self.fde_sum)
        self.fde_count += st.fde_count.to(self.fde_count)

    def update_from_batch(
        self, pred: Tensor, batch: SceneBatch, missing: Tensor | None = None
    ) -> None:
        """Add a batch given as predictions (B, N, future, 2) plus the SceneBatch they are for."""
        # through update(): torchmetrics' wrapper counts updates and drops the compute() cache
        self.update(pred, batch.fut_pos, batch.fut_valid, batch.scored, batch.agent_type, missing)

    def stats(self) -> ApolloStats:
        """Current (local, unsynced) statistics."""
        return ApolloStats(self.ade_sum, self.ade_count, self.fde_sum, self.fde_count)

    def compute(self) -> dict[str, Tensor]:
        return combine(self.stats(), self.empty_class)


class RMSEPerStep(_Float64Metric):
    """RMSE of position error per future step: sqrt(Σ squared error / count) per step.

    The NGSIM figure (docs/datasets.md): pooled over every masked agent-step, per step, so steps
    where fewer agents have ground truth are not biased. At 5 Hz the 1..5 s horizons are steps
    ``4, 9, 14, 19, 24`` (0-based) of ``compute()``. Steps with no data give ``nan``.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    sq_sum: Tensor
    count: Tensor

    def __init__(self, num_steps: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_steps = int(num_steps)
        self.add_state("sq_sum", torch.zeros(num_steps, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros(num_steps, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: Tensor, target: Tensor, mask: Tensor) -> None:
        """pred, target (B, N, Tf, 2); mask (B, N, Tf) bool selects the agent-steps to count."""
        _check_shapes(pred, target, mask)
        if pred.shape[2] != self.num_steps:
            raise ValueError(f"expected {self.num_steps} future steps, got {pred.shape[2]}")
        mask = mask.bool()
        err = _step_errors(pred, target, mask)
        self.sq_sum += (err * err).sum(dim=(0, 1)).to(self.sq_sum)
        self.count += mask.sum(dim=(0, 1)).to(self.count)

    def update_from_batch(self, pred: Tensor, batch: SceneBatch, scored_only: bool = True) -> None:
        """Mask = future GT exists and the agent is scored (or merely real if not scored_only)."""
        who = batch.scored if scored_only else batch.agent_mask
        self.update(pred, batch.fut_pos, batch.fut_valid & who.bool()[..., None])

    def compute(self) -> Tensor:
        nan = torch.full_like(self.sq_sum, float("nan"))
        return torch.where(self.count > 0, (self.sq_sum / self.count.clamp(min=1)).sqrt(), nan)


class ClassErrorPerStep(_Float64Metric):
    """Official-rule error per class at each future step (the "errors per step" plot).

    Step t's value is the pooled ADE of class c over the (object, step t) pairs alone, i.e.
    :func:`apollo_stats` applied to that one step (:func:`step_stats`); states (Tf, 3) sums
    and counts.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    err_sum: Tensor
    count: Tensor

    def __init__(self, num_steps: int, missing_penalty: float = MISSING_PENALTY_M,
                 **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_steps = int(num_steps)
        self.missing_penalty = float(missing_penalty)
        shape = (self.num_steps, 3)
        self.add_state("err_sum", torch.zeros(shape, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros(shape, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: Tensor, target: Tensor, valid: Tensor, scored: Tensor,
               agent_type: Tensor, missing: Tensor | None = None) -> None:
        """Shapes as in :func:`apollo_stats` (``missing`` (B, N) or (B, N, Tf))."""
        if pred.shape[2] != self.num_steps:
            raise ValueError(f"expected {self.num_steps} future steps, got {pred.shape[2]}")
        for t, st in enumerate(step_stats(pred, target, valid, scored, agent_type, missing,
                                          self.missing_penalty)):
            self.err_sum[t] += st.ade_sum.to(self.err_sum)
            self.count[t] += st.ade_count.to(self.count)

    def update_from_batch(self, pred: Tensor, batch: SceneBatch) -> None:
        self.update(pred, batch.fut_pos, batch.fut_valid, batch.scored, batch.agent_type)

    def compute(self) -> Tensor:
        """(Tf, 3) error per step and class (columns :data:`CLASS_NAMES`); ``nan`` if empty."""
        nan = torch.full_like(self.err_sum, float("nan"))
        return torch.where(self.count > 0, self.err_sum / self.count.clamp(min=1), nan)

    def as_dict(self) -> dict[str, list[float]]:
        """class name -> error at steps 1..Tf."""
        v = self.compute()
        return {c: v[:, i].tolist() for i, c in enumerate(CLASS_NAMES)}


class ADEFDE(_Float64Metric):
    """Plain pooled ADE and FDE over a mask (no classes, no weights) for other data sets.

    ADE = mean error over all masked (agent, step) pairs; FDE = mean error at the last future
    step over agents masked there (same last-step convention as the ApolloScape rule).
    ``compute()`` returns ``{"ade": ..., "fde": ...}`` (0-d float64, ``nan`` if empty).
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    ade_sum: Tensor
    ade_count: Tensor
    fde_sum: Tensor
    fde_count: Tensor

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        for name in ("ade_sum", "ade_count", "fde_sum", "fde_count"):
            self.add_state(name, torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: Tensor, target: Tensor, mask: Tensor) -> None:
        """pred, target (B, N, Tf, 2); mask (B, N, Tf) bool."""
        _check_shapes(pred, target, mask)
        mask = mask.bool()
        err = _step_errors(pred, target, mask)
        self.ade_sum += err.sum().to(self.ade_sum)
        self.ade_count += mask.sum().to(self.ade_count)
        self.fde_sum += err[..., -1].sum().to(self.fde_sum)
        self.fde_count += mask[..., -1].sum().to(self.fde_count)

    def update_from_batch(self, pred: Tensor, batch: SceneBatch, scored_only: bool = True) -> None:
        """Mask = future GT exists and the agent is scored (or merely real if not scored_only)."""
        who = batch.scored if scored_only else batch.agent_mask
        self.update(pred, batch.fut_pos, batch.fut_valid & who.bool()[..., None])

    def compute(self) -> dict[str, Tensor]:
        def mean(s: Tensor, n: Tensor) -> Tensor:
            return torch.where(n > 0, s / n.clamp(min=1), torch.full_like(s, float("nan")))

        return {
            "ade": mean(self.ade_sum, self.ade_count),
            "fde": mean(self.fde_sum, self.fde_count),
        }
