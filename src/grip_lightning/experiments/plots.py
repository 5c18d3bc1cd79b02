"""Figures people would rather look at than read: scenes with history, truth and prediction.

Style of the paper's figure: observed history solid black, ground truth red dashed,
prediction yellow dashed, one marker per agent type, equal axis scale, metres.

Figures are built on matplotlib's ``Figure`` object API, never pyplot: importing or calling
this module leaves the caller's backend alone (a notebook keeps its inline backend) and
registers nothing with pyplot, so nothing needs closing. ``fig.savefig`` renders any format.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from torch import Tensor

from grip_lightning.data.batch import SceneBatch

TYPE_NAMES = {1: "small vehicle", 2: "big vehicle", 3: "pedestrian", 4: "bicycle", 5: "other"}
TYPE_MARKERS = {1: "s", 2: "D", 3: "o", 4: "^", 5: "x"}


def scenes_figure(batch: SceneBatch, pred: Tensor, n: int = 4, cols: int = 2) -> Figure:
    """Draw ``n`` scenes spread over ``batch`` with ``pred`` (B, N, F, 2, scene frame).

    Spread, not the first n: neighbouring scenes are overlapping windows and look alike.
    """
    n = min(n, batch.pos.shape[0])
    picks = np.linspace(0, batch.pos.shape[0] - 1, n).round().astype(int)
    rows = max(1, int(np.ceil(n / cols)))
    fig = Figure(figsize=(5.5 * cols, 5 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    pos = batch.pos.detach().cpu().numpy()
    valid = batch.valid.detach().cpu().numpy()
    scored = batch.scored.detach().cpu().numpy()
    types = batch.agent_type.detach().cpu().numpy()
    p = pred.detach().cpu().numpy()
    h = batch.history
    for slot in range(rows * cols):
        ax = axes[slot // cols][slot % cols]
        if slot >= n:
            ax.axis("off")
            continue
        k = int(picks[slot])
        seen_types = set()
        for a in np.flatnonzero(batch.agent_mask[k].cpu().numpy()):
            hv = valid[k, a, :h]
            if hv.any():
                ax.plot(pos[k, a, :h, 0][hv], pos[k, a, :h, 1][hv], "-", color="black", lw=1.2)
            if not scored[k, a]:
                continue
            t = int(types[k, a])
            seen_types.add(t)
            last = pos[k, a, h - 1]
            ax.plot(last[0], last[1], TYPE_MARKERS.get(t, "."), color="black", ms=4)
            fv = valid[k, a, h:]
            if fv.any():
                gt = np.vstack([last, pos[k, a, h:][fv]])
                ax.plot(gt[:, 0], gt[:, 1], "--", color="red", lw=1.2)
            pr = np.vstack([last, p[k, a]])
            ax.plot(pr[:, 0], pr[:, 1], "--", color="gold", lw=1.5)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"scene {int(batch.scene_id[k])}", fontsize=9)
        handles = [
            Line2D([], [], color="black", lw=1.2, label="history"),
            Line2D([], [], color="red", ls="--", label="ground truth"),
            Line2D([], [], color="gold", ls="--", label="prediction"),
        ] + [
            Line2D([], [], color="black", marker=TYPE_MARKERS[t], ls="", label=TYPE_NAMES[t])
            for t in sorted(seen_types) if t in TYPE_MARKERS
        ]
        ax.legend(handles=handles, fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def errors_figure(
    ade_per_step: dict[str, dict[str, list[float]]], dt_seconds: float = 0.5
) -> Figure:
    """ADE per future step, one panel per scoring class, one line per model.

    ``ade_per_step``: model label -> class -> ADE at steps 1..F (``Evaluation.ade_per_step``).
    """
    classes = list(next(iter(ade_per_step.values())).keys()) if ade_per_step else []
    panels = max(len(classes), 1)
    fig = Figure(figsize=(4.6 * panels, 3.8))
    axes = fig.subplots(1, panels, squeeze=False, sharey=False)
    for ax, cls in zip(axes[0], classes, strict=False):
        for label, per_class in ade_per_step.items():
            vals = np.asarray(per_class[cls], dtype=float)
            t = dt_seconds * np.arange(1, len(vals) + 1)
            ax.plot(t, vals, marker="o", ms=3.5, label=label)
        ax.set_title(cls)
        ax.set_xlabel("prediction horizon (s)")
        ax.set_ylabel("ADE at step (m)")
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    if classes:
        axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    return fig
