"""Where a training step's or an inference pass's time goes, by operator group
(``grip bench profile``, docs/performance.md).

The counted FLOP rate of a ``train`` or ``infer`` row is of its matrix products only, over
the whole time; a row below the matmul rate says little about why. This module sorts the
self time ``torch.profiler`` records for each operator into a few groups, so the rest has
names: the products themselves (and the rate they run at, their counted FLOPs over their
own time: the row's ceiling if nothing else took time), grip's fused C kernels, the
optimizer, the data loader, every other torch operator (the largest by name), and, given
the profiled wall time, what ran outside any operator (Python and numpy: the loop, an
inference pass's collate and graph). Self time is the time an operator spends outside the
operators it calls, so the operator groups add up to the operators' time on the calling
thread; "data loading" is the DataLoader's own (Python) time, the torch operators its
collate calls count under their names.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

#: the operators FlopCounterMode counts FLOPs for (experiments/flops.py), as the profiler
#: names them; ``aten::matmul`` / ``aten::linear`` dispatch to them and keep only their
#: own reshapes as self time
PRODUCTS = frozenset({
    "aten::mm", "aten::bmm", "aten::addmm", "aten::baddbmm", "aten::addbmm", "aten::matmul",
    "aten::linear", "aten::convolution", "aten::_convolution", "aten::mkldnn_convolution",
    "aten::_scaled_dot_product_flash_attention_for_cpu",
    "aten::_scaled_dot_product_flash_attention_for_cpu_backward",
    # the agent attention's C kernel: FlopCounterMode counts its products as the torch ops'
    # two matmuls (models.fast.ops), so its time is the products' time too
    "grip::attend", "grip::attendBackward", "grip::attend_backward",
    # its kernel called straight (inference), as ``grip bench profile`` records it
    "grip::attend_forward",
    # the fused GRU Seq2Seq ensemble (models.fast.ensemble): FlopCounterMode counts the
    # step path's products, the same ones; its time is mostly theirs, the gates' passes
    # (about a tenth, perf 2026-12-25) count here too
    "grip::seq2seq_gru", "grip::seq2seq_gruBackward",
    # its kernels as ``grip bench profile`` records the ctypes calls (inference's no-grad
    # forward has no autograd node around them)
    "grip::s2s_train_forward", "grip::s2s_train_backward",
})
#: grip's fused C kernels (``models.fast.ops``): their operators, and the eager twins'
#: autograd Functions (named after them: ``grip::gru_cell``, ``grip::gru_cellBackward``)
KERNEL_PREFIX = "grip::"
OUTSIDE = "outside torch operators"
GROUPS = ("matrix products", "grip's C kernels", "optimizer", "data loading",
          "other torch operators", OUTSIDE)


@dataclass
class StepProfile:
    """Self time (µs) by group over the profiled steps, and the largest other operators;
    ``OUTSIDE`` is 0 where no wall time was given."""

    steps: int
    group_us: dict[str, float]
    other_us: dict[str, float] = field(default_factory=dict)

    @property
    def total_us(self) -> float:
        return sum(self.group_us.values())

    def share(self, group: str) -> float:
        """``group``'s fraction of the steps' time."""
        return self.group_us[group] / self.total_us if self.total_us > 0 else 0.0

    def step_ms(self) -> float:
        return self.total_us / self.steps / 1e3

    def describe(self, top: int = 4) -> str:
        """The groups' shares, then the largest other operators' (one line)."""
        parts = [f"{g} {100 * self.share(g):.1f} %" for g in GROUPS
                 if g != OUTSIDE or self.group_us[g] > 0]
        largest = sorted(self.other_us.items(), key=lambda kv: -kv[1])[:top]
        if largest and self.total_us > 0:
            parts.append("largest others: " + ", ".join(
                f"{name} {100 * us / self.total_us:.1f} %" for name, us in largest))
        return "; ".join(parts)


def group_of(name: str) -> str:
    """The group of one profiler event name."""
    if name in PRODUCTS:
        return "matrix products"
    if name.startswith(KERNEL_PREFIX):
        return "grip's C kernels"
    if name.startswith("Optimizer.") or name.startswith("aten::_fused_adam"):
        return "optimizer"
    if name.startswith("enumerate(DataLoader)"):
        return "data loading"
    return "other torch operators"


def group_self_times(events: Iterable[tuple[str, float]], steps: int,
                     wall_us: float | None = None) -> StepProfile:
    """``events``: (name, self time in µs) per operator, as ``key_averages()`` gives them
    (``key``, ``self_cpu_time_total``), over ``steps`` steps (or passes). ``wall_us``: the
    profiled time on the clock; what the operators do not account for of it is
    ``OUTSIDE`` (none where the operators add up to more: the profiler's own rounding)."""
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    group_us = dict.fromkeys(GROUPS, 0.0)
    other_us: dict[str, float] = {}
    for name, us in events:
        g = group_of(name)
        group_us[g] += us
        if g == "other torch operators":
            other_us[name] = other_us.get(name, 0.0) + us
    if wall_us is not None:
        group_us[OUTSIDE] = max(0.0, wall_us - sum(group_us.values()))
    return StepProfile(steps, group_us, other_us)
