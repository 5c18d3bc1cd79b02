"""Figures people would rather look at than read: scenes with history, truth and prediction.

Style of the paper's figure: observed history solid black, ground truth red dashed,
prediction yellow dashed, one marker per agent type, equal axis scale, metres. Several
models in one figure (Fig. 5): GRIP++ yellow, CS-LSTM green, others their own colour. Also
the paper's error-by-location figure (NGSIM: RMSE around the scene's centre vehicle).

Figures are built on matplotlib's ``Figure`` object API, never pyplot: importing or calling
this module leaves the caller's backend alone (a notebook keeps its inline backend) and
registers nothing with pyplot, so nothing needs closing. ``fig.savefig`` renders any format.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from torch import Tensor

from grip_lightning.data.batch import SceneBatch
from grip_lightning.data.contract import SceneArrays
from grip_lightning.data.errors import ContractError

TYPE_NAMES = {1: "small vehicle", 2: "big vehicle", 3: "pedestrian", 4: "bicycle", 5: "other"}
TYPE_MARKERS = {1: "s", 2: "D", 3: "o", 4: "^", 5: "x"}


def scenes_figure(batch: SceneBatch, pred: Tensor, n: int = 4, cols: int = 2) -> Figure:
    """Draw ``n`` scenes spread over ``batch`` with ``pred`` (B, N, F, 2, scene frame), the
    prediction yellow dashed: :func:`scenes_figure_models` with one model.

    Spread, not the first n: neighbouring scenes are overlapping windows and look alike.
    """
    return scenes_figure_models(batch, {"prediction": pred}, {"prediction": "gold"}, n, cols)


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


# -- several models in one scenes figure ------------------------------------------------------
#: the paper's colours (Fig. 5: GRIP++ yellow, CS-LSTM green), then others, one per model
MODEL_COLOURS = {"grip_pp": "gold", "cs_lstm": "green", "constant_velocity": "tab:blue"}
OTHER_COLOURS = ("tab:purple", "tab:orange", "tab:cyan", "tab:brown", "tab:pink", "tab:olive")


def model_colours(kinds: dict[str, str]) -> dict[str, str]:
    """Colour per model label from its kind (``grip_pp``, ``cs_lstm``, ``constant_velocity``,
    else anything): the paper's where it has one, each colour used once, so two GRIP++
    checkpoints stay apart (the second takes the next free colour)."""
    used: set[str] = set()
    out: dict[str, str] = {}
    free = [c for c in (*OTHER_COLOURS, *MODEL_COLOURS.values())]
    for label, kind in kinds.items():
        c = MODEL_COLOURS.get(kind)
        if c is None or c in used:
            c = next((x for x in free if x not in used), "gray")
        used.add(c)
        out[label] = c
    return out


def model_kind(net: object) -> str:
    """``grip_pp`` / ``cs_lstm`` / ``constant_velocity`` from a network's class name (an
    exported file or checkpoint says nothing else about what it is)."""
    name = type(net).__name__.lower().replace("_", "").replace("-", "")
    if "grip" in name:
        return "grip_pp"
    if "cslstm" in name:
        return "cs_lstm"
    if "constantvelocity" in name:
        return "constant_velocity"
    return name


def scenes_figure_models(batch: SceneBatch, preds: dict[str, Tensor],
                         colours: dict[str, str] | None = None, n: int = 4,
                         cols: int = 2) -> Figure:
    """``scenes_figure`` with several models: each label's ``preds`` (B, N, F, 2, scene frame)
    dashed in its own colour (``colours``, default :func:`model_colours` of the labels), a
    legend naming each. Same scenes, same history (black) and truth (red dashed) for all:
    the models are compared on one picture, as in the paper's Fig. 5."""
    colours = colours or model_colours({k: k for k in preds})
    n = min(n, batch.pos.shape[0])
    picks = np.linspace(0, batch.pos.shape[0] - 1, n).round().astype(int)
    rows = max(1, int(np.ceil(n / cols)))
    fig = Figure(figsize=(5.5 * cols, 5 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    pos = batch.pos.detach().cpu().numpy()
    valid = batch.valid.detach().cpu().numpy()
    scored = batch.scored.detach().cpu().numpy()
    types = batch.agent_type.detach().cpu().numpy()
    ps = {k: v.detach().cpu().numpy() for k, v in preds.items()}
    h = batch.history
    # baselines under the learned forecasts: a forecast is never hidden by the baseline
    order = sorted(ps, key=lambda label: 0 if "constant_velocity" in label else 1)
    seen_types: set[int] = set()
    for slot in range(rows * cols):
        ax = axes[slot // cols][slot % cols]
        if slot >= n:
            ax.axis("off")
            continue
        k = int(picks[slot])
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
            for z, label in enumerate(order):
                pr = np.vstack([last, ps[label][k, a]])
                ax.plot(pr[:, 0], pr[:, 1], "--", color=colours[label], lw=1.5,
                        label="_" + label, zorder=3 + z)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"scene {int(batch.scene_id[k])}", fontsize=9)
    # one legend for the figure, below the panels: a legend in each panel repeated the same
    # entries and covered trajectories
    handles = [
        Line2D([], [], color="black", lw=1.2, label="history"),
        Line2D([], [], color="red", ls="--", label="ground truth"),
        *(Line2D([], [], color=colours[label], ls="--", label=label) for label in ps),
    ] + [
        Line2D([], [], color="black", marker=TYPE_MARKERS[t], ls="", label=TYPE_NAMES[t])
        for t in sorted(seen_types) if t in TYPE_MARKERS
    ]
    per_row = max(4, 4 * cols)
    lines = -(-len(handles) // per_row)
    fig.legend(handles=handles, fontsize=8, loc="lower center", ncol=min(len(handles), per_row),
               frameon=False)
    # room for the legend's lines (about 0.25 in each) below the panels' axis labels
    fig.grip_legend_room = (0.15 + 0.25 * lines) / fig.get_figheight()
    fig.tight_layout(rect=(0, fig.grip_legend_room, 1, 1))
    return fig


def titled(fig: Figure, title: str, top: float = 0.97) -> Figure:
    """``fig`` with a title above its panels, laid out again keeping the room a figure-wide
    legend below them needs (:func:`scenes_figure_models` sets it)."""
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, getattr(fig, "grip_legend_room", 0.0), 1, top))
    return fig


# -- prediction error by position along the road (NGSIM) --------------------------------------
FEET_M = 0.3048


@dataclass
class LocationBins:
    """Error per longitudinal-position bin and whole-second horizon (``location_errors``).

    ``edges_m``: bin edges, metres ahead (+) or behind (-) the scene's centre vehicle at the
    last observed step. ``agents[b]``: agents whose position falls in bin b; ``count[b, j]``:
    those with ground truth at horizon ``horizons_s[j]``; ``rmse[b, j]`` nan where count is 0
    (an empty bin: never drawn, never written). ``outside``: agents beyond the edges.
    """

    edges_m: np.ndarray
    horizons_s: list[int]
    agents: np.ndarray
    count: np.ndarray
    rmse: np.ndarray
    outside: int

    def as_dict(self) -> dict[str, Any]:
        """Strict-JSON figures: empty bins and horizons without ground truth left out."""
        bins = []
        for b in range(len(self.agents)):
            if not self.agents[b]:
                continue
            lo, hi = self.edges_m[b], self.edges_m[b + 1]
            bins.append({
                "lo_ft": round(float(lo / FEET_M), 6), "hi_ft": round(float(hi / FEET_M), 6),
                "agents": int(self.agents[b]),
                "horizons": {f"{s}s": {"count": int(self.count[b, j]),
                                       "rmse_m": float(self.rmse[b, j])}
                             for j, s in enumerate(self.horizons_s) if self.count[b, j]},
            })
        return {"metric": "rmse", "unit": "m", "position": "longitudinal offset from the "
                "scene's centre vehicle at the last observed step", "outside": self.outside,
                "bins": bins}


def whole_second_steps(future: int, dt_seconds: float) -> dict[int, int]:
    """Horizon (s) -> 0-based future step, for every whole second the future reaches."""
    out = {}
    for s in range(1, int(future * dt_seconds + 1e-6) + 1):
        k = s / dt_seconds
        if abs(k - round(k)) < 1e-6:
            out[s] = int(round(k)) - 1
    return out


def location_errors(arrays: SceneArrays, pred_world: np.ndarray,
                    edges_m: np.ndarray | None = None) -> LocationBins:
    """RMSE of ``pred_world`` (A, F, 2, world metres, aligned with ``arrays``' agents, nan
    where not predicted) by each scored agent's longitudinal (y) offset from its scene's
    centre at the last observed step, at every whole-second horizon.

    RMSE as the paper's figure and ``RMSEPerStep``: sqrt(sum of squared displacement / count)
    over the agents of a bin with ground truth at that step. Scenes without a centre valid
    at the last observed step are skipped. Default bins: 12 of 15 ft over -90 .. 90 ft
    (the NGSIM scene extent; an agent exactly at +90 ft counts in the last bin).
    """
    if arrays.center is None:
        raise ContractError("this dataset has no centre agents (no `center` column)")
    edges = (np.linspace(-90, 90, 13) * FEET_M) if edges_m is None else np.asarray(edges_m)
    h = arrays.history
    steps = whole_second_steps(arrays.steps - h, arrays.dt_seconds)
    scene_of = np.repeat(np.arange(arrays.num_scenes), arrays.sizes)
    centre_y = np.full(arrays.num_scenes, np.nan)
    c = np.flatnonzero(arrays.center & arrays.valid[:, h - 1])
    centre_y[scene_of[c]] = arrays.pos[c, h - 1, 1]
    offset = arrays.pos[:, h - 1, 1].astype(np.float64) - centre_y[scene_of]
    use = arrays.scored & arrays.valid[:, h - 1] & np.isfinite(offset)
    tol = 1e-3  # 1 mm: float32 positions of an agent exactly at the scene's edge
    inside = use & (offset >= edges[0] - tol) & (offset <= edges[-1] + tol)
    b = np.clip(np.searchsorted(edges, offset, side="right") - 1, 0, len(edges) - 2)
    nb, nh = len(edges) - 1, len(steps)
    agents = np.bincount(b[inside], minlength=nb)
    count = np.zeros((nb, nh), dtype=np.int64)
    sse = np.zeros((nb, nh))
    for j, k in enumerate(steps.values()):
        diff = pred_world[:, k].astype(np.float64) - arrays.pos[:, h + k].astype(np.float64)
        ok = inside & arrays.valid[:, h + k] & np.isfinite(diff).all(axis=1)
        count[:, j] = np.bincount(b[ok], minlength=nb)
        sse[:, j] = np.bincount(b[ok], weights=(diff[ok] ** 2).sum(axis=1), minlength=nb)
    with np.errstate(invalid="ignore", divide="ignore"):
        rmse = np.where(count > 0, np.sqrt(sse / np.maximum(count, 1)), np.nan)
    return LocationBins(edges, list(steps), agents, count, rmse, int((use & ~inside).sum()))


def world_predictions(predictor: Any, arrays: SceneArrays, batch_size: int = 128) -> np.ndarray:
    """(A, F, 2) world-metre predictions of ``predictor`` (a ``deploy.Predictor``) aligned
    with the agents of ``arrays``, nan for agents it does not predict (unscored ones)."""
    row = {(s, int(a)): r for s in range(arrays.num_scenes)
           for r, a in zip(range(arrays.offsets[s], arrays.offsets[s + 1]),
                           arrays.agent_id[arrays.offsets[s]:arrays.offsets[s + 1]], strict=True)}
    out = np.full((len(arrays.agent_id), arrays.steps - arrays.history, 2), np.nan)
    for p in predictor.iter_split(arrays, batch_size):
        world = p.batch.to_world(p.pred).cpu().numpy()
        ids = p.batch.agent_id.cpu().numpy()
        for bi, slot in zip(*np.nonzero(p.batch.scored.cpu().numpy()), strict=True):
            out[row[(int(p.indices[bi]), int(ids[bi, slot]))]] = world[bi, slot]
    return out


def location_figure(bins: LocationBins, title: str = "") -> Figure:
    """One RMSE curve per horizon over the bin centres (ft, as the paper's figure); a bin
    without ground truth at a horizon is a gap in that curve, never a plotted nan."""
    fig = Figure(figsize=(6.4, 4.2))
    ax = fig.subplots()
    centres_ft = (bins.edges_m[:-1] + bins.edges_m[1:]) / 2 / FEET_M
    for j, s in reversed(list(enumerate(bins.horizons_s))):
        ok = bins.count[:, j] > 0
        ax.plot(centres_ft[ok], bins.rmse[ok, j], marker="o", ms=3.5, label=f"Future {s} s")
    ax.set_xlabel("longitudinal position relative to the centre vehicle (ft)")
    ax.set_ylabel("RMSE (m)")
    ax.set_xlim(bins.edges_m[0] / FEET_M, bins.edges_m[-1] / FEET_M)
    ax.set_xticks(np.round(bins.edges_m[::2] / FEET_M, 1))
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig
