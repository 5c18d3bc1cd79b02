"""The official ApolloScape rule, written once over the array API (numpy arrays or torch tensors).

The rule reduces a batch to *sufficient statistics* (sums and counts per class,
:class:`ApolloStats`) with :func:`apollo_stats`; :func:`combine` turns pooled statistics into
the figures. The same functions serve both callers through ``array_api_compat``: the torchmetrics
classes of :mod:`grip_lightning.eval.metrics` on tensors (any device, float64 states), and
``grip evaluate --pred`` on numpy arrays, which therefore never imports torch (seconds of
start-up). This module imports neither torch nor torchmetrics.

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

from dataclasses import dataclass
from typing import Any, Literal

from array_api_compat import array_namespace, device, is_torch_array

__all__ = [
    "CLASS_NAMES",
    "CLASS_WEIGHTS",
    "METRIC_KEYS",
    "MISSING_PENALTY_M",
    "ApolloStats",
    "agent_class",
    "apollo_stats",
    "combine",
    "step_stats",
]

Array = Any
"""A numpy array or a torch tensor: whatever ``array_api_compat.array_namespace`` accepts."""

CLASS_NAMES: tuple[str, str, str] = ("vehicle", "pedestrian", "bicycle")
"""Official scoring classes, in the order of every per-class array here."""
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

    ade_sum: Array  # Σ Euclidean error over valid (object, future step) pairs
    ade_count: Array  # number of such pairs
    fde_sum: Array  # Σ error at the last future step (objects with GT there)
    fde_count: Array  # number of such objects

    @staticmethod
    def zeros(device: Any = None, xp: Any = None) -> ApolloStats:
        """Stats of nothing: torch tensors on ``device``, or arrays of namespace ``xp``.

        torch is the default because the metrics' states are tensors; it is imported only
        here, so the numpy path never loads it.
        """
        if xp is None:
            import torch

            xp = array_namespace(torch.empty(0))
        return ApolloStats(*(xp.zeros(3, dtype=xp.float64, device=device) for _ in range(4)))

    def __add__(self, other: ApolloStats) -> ApolloStats:
        return ApolloStats(
            self.ade_sum + other.ade_sum,
            self.ade_count + other.ade_count,
            self.fde_sum + other.fde_sum,
            self.fde_count + other.fde_count,
        )


def agent_class(agent_type: Array) -> Array:
    """ApolloScape type -> scoring class index (0 vehicle, 1 pedestrian, 2 bicycle), -1 if none.

    Types 1 and 2 (small/big vehicle) pool into one class; 5 (others) and 0 (padding) get -1.
    Returns int64 in ``agent_type``'s namespace and on its device.
    """
    xp = array_namespace(agent_type)
    lut = xp.asarray([-1, 0, 0, 1, 2, -1], dtype=xp.int64, device=device(agent_type))
    t = xp.astype(agent_type, xp.int64, copy=False)
    in_range = (t >= 0) & (t < lut.shape[0])
    return xp.where(in_range, lut[xp.where(in_range, t, xp.zeros_like(t))], xp.full_like(t, -1))


def _check_shapes(pred: Array, target: Array, valid: Array) -> None:
    if pred.shape != target.shape or pred.shape[-1] != 2 or pred.ndim != 4:
        raise ValueError(f"pred/target must be (B, N, Tf, 2), got {pred.shape}, {target.shape}")
    if valid.shape != pred.shape[:-1]:
        raise ValueError(f"mask must be (B, N, Tf) = {tuple(pred.shape[:-1])}, got {valid.shape}")


def _float64(x: Array, xp: Any) -> Array:
    """``x`` as float64, cut from any autograd graph (a metric is never differentiated)."""
    return xp.astype(x.detach() if is_torch_array(x) else x, xp.float64, copy=False)


def _step_errors(pred: Array, target: Array, mask: Array) -> Array:
    """Euclidean error per (B, N, Tf) in float64, exactly 0 where ``mask`` is False.

    ``where`` (not multiplication) so NaN/inf in padded or unpredicted slots cannot leak.
    """
    xp = array_namespace(pred, target, mask)
    err = xp.linalg.vector_norm(_float64(pred, xp) - _float64(target, xp), axis=-1)
    return xp.where(mask, err, xp.zeros_like(err))


def apollo_stats(
    pred: Array,
    target: Array,
    valid: Array,
    scored: Array,
    agent_type: Array,
    missing: Array | None = None,
    missing_penalty: float = MISSING_PENALTY_M,
) -> ApolloStats:
    """Reduce a padded batch to the official rule's per-class sums and counts.

    All inputs numpy arrays, or all torch tensors on one device (the stats follow them).

    pred, target: (B, N, Tf, 2) positions (any common frame; metres).
    valid:        (B, N, Tf) bool, ground truth exists at that future step.
    scored:       (B, N) bool, agent belongs to the official scoring set.
    agent_type:   (B, N) int, ApolloScape type (0 = padding).
    missing:      optional (B, N) bool, "scored but absent from the predictions": such objects
                  are charged ``missing_penalty`` metres at every valid future step (their
                  ``pred`` is ignored). (B, N, Tf) marks single missing steps (a submission
                  that lacks some frames). Only applies where ``scored`` is also True.
    """
    given = (pred, target, valid, scored, agent_type)
    xp = array_namespace(*given, *(() if missing is None else (missing,)))
    _check_shapes(pred, target, valid)
    valid = xp.astype(valid, xp.bool, copy=False)
    cls = agent_class(agent_type)  # (B, N)
    use = xp.astype(scored, xp.bool, copy=False) & (cls >= 0)  # (B, N)
    mask = valid & use[..., None]  # (B, N, Tf)
    err = _step_errors(pred, target, mask)
    if missing is not None:
        miss = xp.astype(missing, xp.bool, copy=False)
        miss = (miss[..., None] if miss.ndim == 2 else miss) & mask
        err = xp.where(miss, xp.full_like(err, float(missing_penalty)), err)
    f64 = xp.float64
    onehot = (cls[..., None] == xp.arange(3, device=device(cls))) & use[..., None]  # (B, N, 3)
    # per-object sums, then scatter to classes with a (B*N, 3) one-hot matmul
    obj_sum = xp.reshape(xp.sum(err, axis=-1), (-1,))
    obj_cnt = xp.reshape(xp.sum(xp.astype(mask, f64), axis=-1), (-1,))
    fde_err = xp.reshape(err[..., -1], (-1,))
    fde_cnt = xp.reshape(xp.astype(mask[..., -1], f64), (-1,))
    oh = xp.reshape(xp.astype(onehot, f64), (-1, 3))
    return ApolloStats(
        ade_sum=obj_sum @ oh,
        ade_count=obj_cnt @ oh,
        fde_sum=fde_err @ oh,
        fde_count=fde_cnt @ oh,
    )


def step_stats(
    pred: Array,
    target: Array,
    valid: Array,
    scored: Array,
    agent_type: Array,
    missing: Array | None = None,
    missing_penalty: float = MISSING_PENALTY_M,
) -> list[ApolloStats]:
    """:func:`apollo_stats` of each future step alone (the "errors per step" curve).

    Shapes as in :func:`apollo_stats`; ``missing`` (B, N) marks every step. The ADE of
    ``combine(step_stats(...)[t])`` is the pooled error of class c over its (object, step t)
    pairs.
    """
    out = []
    for t in range(pred.shape[2]):
        one = slice(t, t + 1)
        miss = None if missing is None else (missing if missing.ndim == 2 else missing[:, :, one])
        out.append(apollo_stats(pred[:, :, one], target[:, :, one], valid[:, :, one], scored,
                                agent_type, miss, missing_penalty))
    return out


def combine(stats: ApolloStats, empty_class: EmptyClass = "zero") -> dict[str, Array]:
    """Official ADE/FDE per class and WSADE/WSFDE from pooled statistics (0-d float64 values).

    0-d tensors for torch statistics, numpy float64 for numpy ones. Empty class: its ADE/FDE is
    ``nan``; with ``empty_class="zero"`` (default) its WS* term is 0 (weights not
    renormalised), with ``"nan"`` WS* becomes ``nan``; all classes empty gives ``nan`` WS* in
    both modes. Keys: :data:`METRIC_KEYS`.
    """
    if empty_class not in ("zero", "nan"):
        raise ValueError(f"empty_class must be 'zero' or 'nan', got {empty_class!r}")
    xp = array_namespace(stats.ade_sum, stats.ade_count, stats.fde_sum, stats.fde_count)
    w = xp.asarray(CLASS_WEIGHTS, dtype=xp.float64, device=device(stats.ade_sum))
    out: dict[str, Array] = {}
    per_kind: dict[str, Array] = {}
    for kind, s, n in (
        ("ade", stats.ade_sum, stats.ade_count),
        ("fde", stats.fde_sum, stats.fde_count),
    ):
        s, n = xp.astype(s, xp.float64, copy=False), xp.astype(n, xp.float64, copy=False)
        present = n > 0
        mean = xp.where(present, s / xp.maximum(n, xp.ones_like(n)),
                        xp.full_like(s, float("nan")))
        terms = xp.where(present, w * mean, xp.zeros_like(mean))
        ws = xp.sum(terms)
        strict_nan = empty_class == "nan" and not bool(xp.all(present))
        if strict_nan or not bool(xp.any(present)):
            ws = xp.full_like(ws, float("nan"))
        out[f"ws{kind}"] = ws
        per_kind[kind] = mean
    for kind in ("ade", "fde"):
        for i, c in enumerate(CLASS_NAMES):
            out[f"{kind}_{c}"] = per_kind[kind][i]
    return out
