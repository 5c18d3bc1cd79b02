"""The counted FLOPs of ``grip bench``'s timed rows, their rate, and its fraction of the
run's 1024² matmul rate (docs/performance.md).

What is counted: ``torch.utils.flop_counter.FlopCounterMode``'s count, the matrix products
(mm, addmm, bmm, baddbmm, convolutions, attention) forward and, under a backward, their
gradients, at 2 FLOPs a multiply-add. Elementwise ops, reductions, the optimizer's update
and the fused C kernels of ``models.fast`` (all pointwise) count none, so a rate is of the
products a row's work runs, not of every floating-point operation.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any


def counted(fn: Callable[[], Any]) -> int:
    """The FLOPs ``FlopCounterMode`` counts while ``fn()`` runs (see the module)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        fn()
    return int(fc.get_total_flops())


def rate(mflop: float, per_second: float) -> dict[str, float]:
    """A row's FLOP fields: ``mflop`` counted MFLOP per unit (a scene, a call) run at
    ``per_second`` units a second -> {"mflop", "gflops"} (GFLOP/s)."""
    return {"mflop": round(mflop, 3), "gflops": round(mflop * per_second / 1e3, 3)}


def add_fractions(rows: Iterable[dict[str, Any]], matmul_gflops: float) -> None:
    """Each row with a counted rate gets ``of_matmul``: its GFLOP/s over ``matmul_gflops``
    (the 1024² matmul rate of the same run, where the row ran), and, where the row carries
    ``matmul_during`` (the rate sampled between its own timed runs, ``bench.MatmulProbe``),
    ``of_matmul_during``: its GFLOP/s over that."""
    for r in rows:
        if not isinstance(r.get("gflops"), (int, float)):
            continue
        if matmul_gflops > 0:
            r["of_matmul"] = round(r["gflops"] / matmul_gflops, 5)
        during = r.get("matmul_during")
        if isinstance(during, (int, float)) and during > 0:
            r["of_matmul_during"] = round(r["gflops"] / during, 5)
