"""Trajectory metrics: the official ApolloScape rule, NGSIM RMSE per step, plain ADE/FDE.

The ApolloScape rule is written once, as pure tensor functions that reduce a batch to
*sufficient statistics* (sums and counts per class). Everything else is built on them:

* ``ApolloMetrics`` (torchmetrics) keeps the statistics as ``sum``-reduced float64 states, so
  DDP sync, chunked updates and merging are exact, and only ``compute()`` divides;
* a file-based ``evaluate`` command calls :func:`apollo_stats` per scene/chunk, adds the
  :class:`ApolloStats` up and calls :func:`combine` once.

Official rule (docs/evaluation.md): classes vehicle (types 1 and 2), pedestrian (3), bicycle (4);
type 5 and padding ignored; only scored agents (present at the last observed step); ADE_c is
the mean Euclidean error over *all* (object, future step) pairs of class c pooled over the whole
set (not a mean of per-object means); FDE_c the same at the last future step only; a scored
object missing from a submission counts 100 m at each step;
WSADE = 0.20·ADE_v + 0.58·ADE_p + 0.22·ADE_b, WSFDE likewise.

Conventions chosen here (the official text does not cover them):

* Only (object, step) pairs whose ground truth exists (``valid``) are counted, for both real
  errors and the missing-object penalty.
* FDE uses the last future step ``Tf - 1`` only. An object whose ground truth is missing at that
  step is not counted in FDE at all (its last *available* step is not used instead), but its
  other steps still count in ADE.
* Empty class (no valid pairs): its own ADE/FDE is reported as ``nan``. With the default
  ``empty_class="zero"`` its term in WSADE/WSFDE is 0 — the weights are *not* renormalised, so
  WS* stays the literal weighted sum of the present classes. ``empty_class="nan"`` instead makes
  WS* ``nan`` whenever any class is empty (strict). With no data at all (every class empty)
  WS* is ``nan`` in both modes, so "nothing scored" never reads as a perfect 0.

Errors are translation/rotation invariant, so predictions and targets may be in the scene frame
of :class:`~grip_lightning.data.batch.SceneBatch` (no need to go back to world coordinates).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor
from torchmetrics import Metric

from grip_lightning.data.batch import SceneBatch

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
]

CLASS_NAMES: tuple[str, str, str] = ("vehicle", "pedestrian", "bicycle")
"""Official scoring classes, in the order of every per-class tensor here."""
CLASS_WEIGHTS: tuple[float, float, float] = (0.20, 0.58, 0.22)
"""Official WSADE/WSFDE weights for (vehicle, pedestrian, bicycle)."""
MISSING_PENALTY_M: float = 100.0
"""Error (metres) charged per step to a scored object absent from a submission."""
METRIC_KEYS: tuple[str, ...] = (
    "wsade",
    "wsfde",
    *(f"ade_{c}" for c in CLASS_NAMES),
    *(f"fde_{c}" for c in CLASS_NAMES),
)
"""Keys of the dict returned by :func:`combine` and :meth:`ApolloMetrics.compute`."""

EmptyClass = Literal["zero", "nan"]


@dataclass(frozen=True)
class ApolloStats:
    """Sufficient statistics of the official rule; each field is (3,) float64 per class.

    Additive: stats of disjoint parts of a data set sum to the stats of the whole, which is what
    makes chunked, distributed and file-based evaluation agree exactly.
    """

    ade_sum: Tensor  # Σ Euclidean error over valid (object, future step) pairs
    ade_count: Tensor  # number of such pairs
    fde_sum: Tensor  # Σ error at the last future step (objects with GT there)
    fde_count: Tensor  # number of such objects

    @staticmethod
    def zeros(device: torch.device | str | None = None) -> ApolloStats:
        z = torch.zeros(3, dtype=torch.float64, device=device)
        return ApolloStats(z, z.clone(), z.clone(), z.clone())

    def __add__(self, other: ApolloStats) -> ApolloStats:
        return ApolloStats(
            self.ade_sum + other.ade_sum,
            self.ade_count + other.ade_count,
            self.fde_sum + other.fde_sum,
            self.fde_count + other.fde_count,
        )


def agent_class(agent_type: Tensor) -> Tensor:
    """ApolloScape type -> scoring class index (0 vehicle, 1 pedestrian, 2 bicycle), -1 if none.

    Types 1 and 2 (small/big vehicle) pool into one class; 5 (others) and 0 (padding) get -1.
    """
    lut = torch.tensor([-1, 0, 0, 1, 2, -1], dtype=torch.long, device=agent_type.device)
    t = agent_type.long()
    in_range = (t >= 0) & (t < lut.numel())
    return torch.where(in_range, lut[t.clamp(0, lut.numel() - 1)], torch.full_like(t, -1))


def _check_shapes(pred: Tensor, target: Tensor, valid: Tensor) -> None:
    if pred.shape != target.shape or pred.shape[-1] != 2 or pred.dim() != 4:
        raise ValueError(f"pred/target must be (B, N, Tf, 2), got {pred.shape}, {target.shape}")
    if valid.shape != pred.shape[:-1]:
        raise ValueError(f"mask must be (B, N, Tf) = {tuple(pred.shape[:-1])}, got {valid.shape}")


def _step_errors(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Euclidean error per (B, N, Tf) in float64, exactly 0 where ``mask`` is False.

    ``torch.where`` (not multiplication) so NaN/inf in padded or unpredicted slots cannot leak.
    """
    err = torch.linalg.vector_norm(pred.detach().double() - target.detach().double(), dim=-1)
    return torch.where(mask, err, torch.zeros_like(err))


@torch.no_grad()
def apollo_stats(
    pred: Tensor,
    target: Tensor,
    valid: Tensor,
    scored: Tensor,
    agent_type: Tensor,
    missing: Tensor | None = None,
    missing_penalty: float = MISSING_PENALTY_M,
) -> ApolloStats:
    """Reduce a padded batch to the official rule's per-class sums and counts.

    pred, target: (B, N, Tf, 2) positions (any common frame; metres).
    valid:        (B, N, Tf) bool, ground truth exists at that future step.
    scored:       (B, N) bool, agent belongs to the official scoring set.
    agent_type:   (B, N) int, ApolloScape type (0 = padding).
    missing:      optional (B, N) bool, "scored but absent from the predictions": such objects
                  are charged ``missing_penalty`` metres at every valid future step (their
                  ``pred`` is ignored). (B, N, Tf) marks single missing steps (a submission
                  that lacks some frames). Only applies where ``scored`` is also True.
    """
    _check_shapes(pred, target, valid)
    valid = valid.bool()
    cls = agent_class(agent_type)  # (B, N)
    use = scored.bool() & (cls >= 0)  # (B, N)
    mask = valid & use[..., None]  # (B, N, Tf)
    err = _step_errors(pred, target, mask)
    if missing is not None:
        miss = missing.bool()
        miss = (miss[..., None] if miss.dim() == 2 else miss) & mask
        err = torch.where(miss, torch.full_like(err, float(missing_penalty)), err)
    onehot = torch.nn.functional.one_hot(cls.clamp(min=0), 3).double() * use[..., None].double()
    # per-object sums, then scatter to classes with a (B*N, 3) one-hot matmul
    obj_sum = err.sum(-1).reshape(-1)
    obj_cnt = mask.sum(-1).double().reshape(-1)
    fde_err = err[..., -1].reshape(-1)
    fde_cnt = mask[..., -1].double().reshape(-1)
    oh = onehot.reshape(-1, 3)
    return ApolloStats(
        ade_sum=obj_sum @ oh,
        ade_count=obj_cnt @ oh,
        fde_sum=fde_err @ oh,
        fde_count=fde_cnt @ oh,
    )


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


def combine(stats: ApolloStats, empty_class: EmptyClass = "zero") -> dict[str, Tensor]:
    """Official ADE/FDE per class and WSADE/WSFDE from pooled statistics (0-d float64 tensors).

    Empty class: its ADE/FDE is ``nan``; with ``empty_class="zero"`` (default) its WS* term is 0
    (weights not renormalised), with ``"nan"`` WS* becomes ``nan``; all classes empty gives
    ``nan`` WS* in both modes. Keys: :data:`METRIC_KEYS`.
    """
    if empty_class not in ("zero", "nan"):
        raise ValueError(f"empty_class must be 'zero' or 'nan', got {empty_class!r}")
    w = torch.tensor(CLASS_WEIGHTS, dtype=torch.float64, device=stats.ade_sum.device)
    out: dict[str, Tensor] = {}
    per_kind: dict[str, Tensor] = {}
    for kind, s, n in (
        ("ade", stats.ade_sum, stats.ade_count),
        ("fde", stats.fde_sum, stats.fde_count),
    ):
        s, n = s.double(), n.double()
        present = n > 0
        mean = torch.where(present, s / n.clamp(min=1), torch.full_like(s, float("nan")))
        terms = torch.where(present, w * mean, torch.zeros_like(mean))
        ws = terms.sum()
        strict_nan = empty_class == "nan" and not bool(present.all())
        if strict_nan or not bool(present.any()):
            ws = torch.full_like(ws, float("nan"))
        out[f"ws{kind}"] = ws
        per_kind[kind] = mean
    for kind in ("ade", "fde"):
        for i, c in enumerate(CLASS_NAMES):
            out[f"{kind}_{c}"] = per_kind[kind][i]
    return out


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
    :func:`apollo_stats` applied to that one step; states (Tf, 3) sums and counts.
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
        if missing is not None and missing.dim() == 2:
            missing = missing[..., None].expand(valid.shape)
        for t in range(self.num_steps):
            one = slice(t, t + 1)
            st = apollo_stats(pred[:, :, one], target[:, :, one], valid[:, :, one], scored,
                              agent_type, None if missing is None else missing[:, :, one],
                              self.missing_penalty)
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
