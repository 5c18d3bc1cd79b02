"""The official ApolloScape scoring as a command: on files, or straight from a model.

Both paths reduce to :func:`grip_lightning.eval.rule.apollo_stats` (one home for the rule), so
a file round trip (export-gt + predict + evaluate) and ``grip test`` agree to the files'
0.1 mm rounding. The file path runs the rule on numpy arrays and never imports torch (seconds
of start-up for ``grip evaluate --pred``); the model path imports it when called.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import polars as pl

from grip_lightning.data.contract import SceneArrays
from grip_lightning.eval.rule import CLASS_NAMES, METRIC_KEYS, apollo_stats, combine, step_stats
from grip_lightning.eval.submission import read_frames, read_objects
from grip_lightning.prep.errors import PrepareError

if TYPE_CHECKING:
    from grip_lightning.deploy.predictor import Predictor


@dataclass
class Evaluation:
    """Official figures plus the bookkeeping a user needs to trust them.

    Every figure is a finite number: ``evaluate_*`` raise rather than return a mean over no
    data, so printing or writing strict JSON cannot show a ``nan``.
    """

    metrics: dict[str, float]  # METRIC_KEYS (+ rmse_t* for model evaluation)
    ade_per_step: dict[str, list[float]]  # class -> ADE at future step 1..F
    counts: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"metrics": self.metrics, "ade_per_step": self.ade_per_step, "counts": self.counts}


def evaluate_predictor(
    predictor: Predictor, arrays: SceneArrays, batch_size: int = 128,
    source: str | Path | None = None,
) -> Evaluation:
    """Score ``predictor`` on a prepared split (the same metric objects ``grip test`` uses).

    ``source`` (the split's file) names the split in the error raised when it has no ground
    truth to score (the submit split) or some figure would be a mean over no data.
    """
    from grip_lightning.eval.metrics import ApolloMetrics, ClassErrorPerStep, RMSEPerStep

    metrics = ApolloMetrics()
    rmse = RMSEPerStep(arrays.steps - arrays.history)
    steps = ClassErrorPerStep(arrays.steps - arrays.history)
    scored = scenes = no_truth = 0
    for p in predictor.iter_split(arrays, batch_size):
        metrics.update_from_batch(p.pred, p.batch)
        rmse.update_from_batch(p.pred, p.batch)
        b = p.batch
        steps.update_from_batch(p.pred, b)
        scored += int(b.scored.sum())
        no_truth += int((b.scored & ~b.fut_valid.any(-1)).sum())
        scenes += b.pos.shape[0]
    values = {k: float(v) for k, v in metrics.compute().items()}
    values.update({f"rmse_t{t}": float(v) for t, v in enumerate(rmse.compute(), start=1)})
    if not bool(metrics.ade_count.sum()):
        split = f"split {Path(source).stem!r}" if source is not None else "this split"
        raise PrepareError(source, f"{split} has no ground-truth future to score ({scored} "
                           f"scored objects, {no_truth} of them without a future position, "
                           "none of a scored class with one); score a split with a future "
                           "(train, val, test), or check a submission for this one with "
                           "grip check-submission")
    return _finite(Evaluation(values, steps.as_dict(),
                              {"sequences": scenes, "scored_objects": scored,
                               "scored_without_ground_truth": no_truth}), source)


def _finite(ev: Evaluation, source: str | Path | None) -> Evaluation:
    """``ev`` with every figure a number, or the error naming a headline over no data.

    A class no scored object of has ground truth (a vehicles-only dataset: NGSIM, most
    tables) has no ADE / FDE: its keys and its per-step curve are left out and named in
    ``counts["classes_without_ground_truth"]``; the official WS* figures weigh it 0 (the
    rule's weights are not renormalised). A headline WS* or RMSE over no data stops the
    command: printed or written as JSON a ``nan`` would pass for a score.
    """
    empty = sorted({k.split("_", 1)[1] for k, v in ev.metrics.items()
                    if k[:4] in ("ade_", "fde_") and not math.isfinite(v)}
                   | {c for c, per in ev.ade_per_step.items()
                      if not all(math.isfinite(v) for v in per)})
    for key, v in ev.metrics.items():
        if math.isfinite(v) or key[:4] in ("ade_", "fde_"):
            continue
        where = f"at future step {key[6:]}" if key.startswith("rmse_t") else "at any step"
        raise PrepareError(source, f"no scored object has ground truth {where}: {key} would "
                           "be a mean over no data")
    if not empty:
        return ev
    metrics = {k: v for k, v in ev.metrics.items()
               if not (k[:4] in ("ade_", "fde_") and k.split("_", 1)[1] in empty)}
    steps = {c: per for c, per in ev.ade_per_step.items() if c not in empty}
    counts = {**ev.counts, "classes_without_ground_truth": ", ".join(empty)}
    return Evaluation(metrics, steps, counts)


def evaluate_files(
    pred_path: str | Path, gt_path: str | Path, objects_path: str | Path, future: int = 6
) -> Evaluation:
    """The official rule on files: submission vs ground truth, scoring the listed objects.

    The k-th frame of the submission is paired with the k-th frame of the ground truth (and
    must carry the same frame id); sequence s is ground-truth frames s·F .. s·F+F-1. A scored
    object without a prediction at a frame costs 100 m there; predictions of objects that are
    not scored (or not in the ground truth at that frame) are ignored and counted.
    """
    gt = read_frames(gt_path, extra_columns_ok=True)
    objects = read_objects(objects_path)
    n_seq = len(objects)
    if gt.num_frames != n_seq * future:
        raise PrepareError(
            gt.path, f"{gt.num_frames} frames, expected {future} per sequence x {n_seq} "
            f"sequences of {objects_path} = {n_seq * future}",
        )
    gt_ids = gt.frame_ids().tolist()

    def check_frame(k: int, frame: int) -> str | None:
        """Checked as each frame of the submission starts: the first bad line is named."""
        if k >= len(gt_ids):
            return (f"frame {frame} belongs to no sequence: the ground truth has only "
                    f"{len(gt_ids)} frames")
        if frame != gt_ids[k]:
            return (f"frame {frame} belongs to no sequence here: frame {k + 1} of the ground "
                    f"truth is {gt_ids[k]} (sequence {k // future + 1}, step "
                    f"{k % future + 1}); frames must come in the ground truth's order")
        return None

    pred = read_frames(pred_path, check_frame=check_frame)
    p_ids = pred.frame_ids()
    lens = np.array([len(o) for o in objects])
    listed = pl.DataFrame({
        "seq": np.repeat(np.arange(n_seq), lens),
        "object_id": np.concatenate(objects) if n_seq else np.zeros(0, np.int64),
    })
    g = gt.rows.with_columns((pl.col("run") // future).alias("seq"),
                             (pl.col("run") % future).alias("step"))
    g_scored = g.join(listed, on=["seq", "object_id"], how="inner")
    p = pred.rows.select("run", "object_id", pl.col("x").alias("px"), pl.col("y").alias("py"))
    joined = g_scored.join(p, on=["run", "object_id"], how="left")
    ignored = p.join(g_scored.select("run", "object_id"), on=["run", "object_id"], how="anti")

    # one slot per scored object with ground truth: (1, N, F) numpy arrays for apollo_stats
    objs = joined.select("seq", "object_id").unique(maintain_order=True).with_row_index("obj")
    joined = joined.join(objs, on=["seq", "object_id"])
    obj_type = joined.group_by("obj").agg(pl.col("object_type").first()).sort("obj")
    n = objs.height
    oi = joined["obj"].to_numpy().astype(np.int64)
    st = np.array(joined["step"].to_numpy(), np.int64)
    target = np.zeros((1, n, future, 2), np.float64)
    pred_a = np.zeros_like(target)
    valid = np.zeros((1, n, future), bool)
    miss = np.zeros_like(valid)
    target[0, oi, st] = joined.select("x", "y").to_numpy()
    has = joined["px"].is_not_null().to_numpy()
    pred_a[0, oi, st] = joined.select(pl.col("px").fill_null(0.0),
                                      pl.col("py").fill_null(0.0)).to_numpy()
    valid[0, oi, st] = True
    miss[0, oi, st] = ~has
    agent_type = np.array(obj_type["object_type"].to_numpy(), np.int64)[None]
    scored = np.ones((1, n), bool)
    total = apollo_stats(pred_a, target, valid, scored, agent_type, miss)
    # the curve ClassErrorPerStep draws for a model: combine() of each step's stats alone
    per_step = [combine(s) for s in step_stats(pred_a, target, valid, scored, agent_type, miss)]
    steps = {c: [float(s[f"ade_{c}"]) for s in per_step] for c in CLASS_NAMES}
    values = {k: float(v) for k, v in combine(total).items()}
    if n == 0 or not bool(total.ade_count.sum()):
        raise PrepareError(gt.path, f"none of the {int(lens.sum())} objects listed in "
                           f"{objects_path} has ground truth of a scored class (types 1-4) "
                           "here: nothing to score")
    missing_objects = int(miss.any(-1).sum())
    return _finite(Evaluation(values, steps, {
        "sequences": n_seq,
        "scored_objects": int(lens.sum()),
        "scored_without_ground_truth": int(lens.sum()) - n,
        "missing_objects": missing_objects,
        "missing_object_frames": int(miss.sum()),
        "ignored_prediction_lines": ignored.height,
        "prediction_frames": len(p_ids),
    }), gt.path)


def format_evaluation(ev: Evaluation) -> str:
    """The figures as a few aligned lines (what ``grip evaluate`` prints)."""
    m = ev.metrics
    lines = ["official rule: " + "  ".join(
        f"{k.upper() if k.startswith('ws') else k}={m[k]:.4f}" for k in METRIC_KEYS if k in m
    )]
    rmse = [m[k] for k in sorted(m, key=lambda s: int(s[6:]) if s.startswith("rmse_t") else 0)
            if k.startswith("rmse_t")]
    if rmse:
        lines.append("RMSE per step: " + " ".join(f"{v:.4f}" for v in rmse))
    steps = len(next(iter(ev.ade_per_step.values()), []))
    if steps:
        lines.append("ADE per step  " + " ".join(f"{f't{t}':>7}" for t in range(1, steps + 1)))
        for c, vals in ev.ade_per_step.items():
            lines.append(f"  {c:<11} " + " ".join(f"{v:7.4f}" for v in vals))
    if ev.counts:
        lines.append("counts: " + ", ".join(f"{k.replace('_', ' ')} {v}"
                                            for k, v in ev.counts.items()))
    return "\n".join(lines)


__all__ = ["Evaluation", "evaluate_files", "evaluate_predictor", "format_evaluation"]
