"""Handlers of the ``grip`` verbs that work on trained models and their outputs.

predict, export-gt, evaluate, check-submission, plot, compare, export, sweep and ablation:
each takes the parsed arguments, prints what it did, and returns an exit status. Bad input
raises the project's one-line errors (caught in ``cli.main``). A verb that prints figures
takes ``--json FILE`` for the same as a JSON object: :func:`check_json` before the work,
:func:`write_json` after it (``grip prepare`` and ``grip fit --seeds`` use them too).
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from grip_lightning.cli import dialect
from grip_lightning.data.contract import SceneArrays, load_split, read_manifest
from grip_lightning.util.atomic import atomic_write

if TYPE_CHECKING:  # imported where a model is loaded: evaluate --pred must not load torch
    from grip_lightning.deploy.predictor import Predictor


def load_predictor(args: argparse.Namespace, arrays: SceneArrays) -> Predictor:
    """``--ckpt PATH`` or ``--model NAME`` (a parameter-free baseline); ``--ckpt`` given
    more than once: the ensemble of those models (``deploy.ensemble``)."""
    from grip_lightning.deploy.predictor import Predictor

    spec = getattr(args, "model", None) or args.ckpt
    specs = spec if isinstance(spec, list) else [spec]
    loaded = [Predictor.load(s, arrays.history, arrays.steps - arrays.history) for s in specs]
    if getattr(args, "folds", None):
        _check_fold_runs(args, specs, loaded)
    if len(loaded) > 1:
        from grip_lightning.deploy.ensemble import ensemble

        predictor = ensemble(loaded)
    else:
        predictor = loaded[0]
    def lacking(switch: str) -> str:
        """The specs (members of an ensemble) whose net has no ``switch``."""
        return ", ".join(str(s) for s, p in zip(specs, loaded, strict=True)
                         if not hasattr(p.net, switch))

    k = getattr(args, "eval_rotations", None)
    if k is not None:
        if not hasattr(predictor.net, "eval_rotations"):
            _usage_error(f"--eval_rotations: {lacking('eval_rotations')} is not a GRIP++ "
                         "checkpoint (an exported file or a baseline has no eval_rotations)")
        predictor.net.eval_rotations = k
    mirror = getattr(args, "eval_mirror", None)
    if mirror is not None:
        if not hasattr(predictor.net, "eval_mirror"):
            _usage_error(f"--eval_mirror: {lacking('eval_mirror')} is not a GRIP++ "
                         "checkpoint (an exported file or a baseline has no eval_mirror)")
        predictor.net.eval_mirror = bool(mirror)
    return _on_device(predictor, args)


def _on_device(predictor: Predictor, args: argparse.Namespace) -> Predictor:
    """``predictor`` moved to ``--device`` (default auto: a GPU when torch sees one, but
    the CPU for an exported file, which runs there), in ``--precision`` (default 32-true:
    float32; ``cli.dialect.precision``)."""
    from grip_lightning.util.device import DeviceError, is_auto, resolve_device

    spec = getattr(args, "device", None)
    try:
        device = resolve_device(spec)
    except DeviceError as e:
        _usage_error(str(e))
    if is_auto(spec) and getattr(predictor.net, "cpu_only", False):
        device = "cpu"
    predictor.to(device)
    predictor.precision = dialect.precision(getattr(args, "precision", None))
    return predictor


def _usage_error(message: str) -> None:
    """``grip: error: <message>``, exit status 2."""
    import sys

    print(f"grip: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def _split(args: argparse.Namespace) -> SceneArrays:
    """The prepared split; one with no scenes is an error (an empty forecast file, a
    blank plot or a metric over nothing would each look like a result)."""
    folds = getattr(args, "folds", None)
    if args.split is None:  # evaluate's: the test split, or the fold of --folds
        args.split = "val" if folds else "test"
    arrays = _fold(args, folds) if folds else load_split(args.data, args.split)
    if arrays.num_scenes == 0:
        from grip_lightning.prep.errors import PrepareError

        raise PrepareError(_split_file(args), f"split {args.split!r} has no scenes (grip "
                           "prepare put no window into it; see the data's manifest.json)")
    return arrays


def _fold(args: argparse.Namespace, folds: int) -> SceneArrays:
    """Fold ``args.fold`` of ``folds`` over the prepared train + val recordings: what
    ``grip fit --folds`` run F validates on (``data.folds``' own cut)."""
    from grip_lightning.data.contract import concat_arrays
    from grip_lightning.data.folds import check_folds, fold_mask

    if not 0 <= args.fold < folds:
        _usage_error(f"--fold {args.fold}: expected 0..{folds - 1} (--folds {folds})")
    if args.split != "val":
        _usage_error(f"--folds scores a fold of the pooled train + val recordings; drop "
                     f"--split {args.split} (the test split is never in a fold)")
    try:
        check_folds(args.data, ["train", "val"], folds)
    except ValueError as e:
        _usage_error(str(e))
    pool = concat_arrays([load_split(args.data, s) for s in ("train", "val")])
    return pool.select_scenes(fold_mask(pool.source, folds, args.fold))


def _check_fold_runs(args: argparse.Namespace, specs: list[Any], loaded: list[Predictor]
                     ) -> None:
    """Every checkpoint scored on fold F of K validated on it (``grip fit --folds K`` run
    F): any other model trained on some of that fold's windows, so its figure would look
    like a validation figure and be partly a training one."""
    for spec, p in zip(specs, loaded, strict=True):
        if getattr(args, "model", None):
            continue  # a parameter-free baseline trains on nothing
        was = p.trained_on
        if was is None:
            _usage_error(f"--folds: {spec}: not a grip fit checkpoint, so which recordings it "
                         f"trained on is unknown; fold {args.fold} of {args.folds} may hold "
                         "them")
        if (was["folds"], was["fold"]) != (args.folds, args.fold):
            trained = (f"validated on fold {was['fold']} of {was['folds']}" if was["folds"]
                       else "trained on the prepared train split")
            _usage_error(f"--folds {args.folds} --fold {args.fold}: {spec} {trained}, so it "
                         f"trained on some of fold {args.fold}'s windows; "
                         f"score a run of grip fit --folds {args.folds} on its own fold")


def _split_file(args: argparse.Namespace) -> Path:
    """The file ``_split`` reads, to name in errors about its content."""
    split = args.split or ("val" if getattr(args, "folds", None) else "test")
    return Path(args.data) / f"{split}.parquet"


def _inputs(args: argparse.Namespace) -> list[Path]:
    """The files a model verb reads: the split and manifest of ``--data``, each ``--ckpt``
    (a run folder: its checkpoints), ``--pred`` / ``--gt`` / ``--objects``."""
    found: list[Path] = []
    if getattr(args, "data", None) is not None and getattr(args, "split", None) is not None:
        found += [_split_file(args), Path(args.data) / "manifest.json"]
    ckpt = getattr(args, "ckpt", None)
    for spec in ckpt if isinstance(ckpt, list) else [ckpt]:
        if spec is None:
            continue
        p = Path(spec)
        found += sorted((p / "checkpoints").glob("*")) if p.is_dir() else [p]
    found += [Path(v) for v in (getattr(args, k, None) for k in ("pred", "gt", "objects"))
              if v is not None]
    return found


def _apart(out: str | Path | None, args: argparse.Namespace) -> None:
    """An output file must not be a file of a prepared dataset folder nor one of the
    command's inputs (``deploy.paths.check_out_apart``): ``grip: error``, exit 2, before
    any work and with nothing written."""
    from grip_lightning.deploy.paths import check_out_apart

    if out is not None:
        check_out_apart(out, _inputs(args))


def predict(args: argparse.Namespace) -> int:
    from grip_lightning.eval.submission import check_submission, write_submission

    _writable(args.out)
    _apart(args.out, args)
    suffix = Path(args.out).suffix
    fmt = args.format or ("apolloscape" if suffix == ".txt" else "parquet")
    # the readers (evaluate, check-submission) tell the formats apart by the suffix
    if (fmt, suffix) in (("apolloscape", ".parquet"), ("parquet", ".txt")):
        _usage_error(f"{args.out}: --format {fmt} into a {suffix} file could not be read "
                     f"back; name it {'.txt' if fmt == 'apolloscape' else '.parquet'}, or "
                     "leave --format out")
    arrays = _split(args)
    predictor = load_predictor(args, arrays)
    rows = predictor.predict_split(arrays, args.batch_size)
    with _write_errors(args.out):
        if fmt == "apolloscape":
            path = write_submission(rows, args.out)
        else:
            path = atomic_write(args.out, lambda tmp: rows.write_parquet(tmp))
    if fmt == "apolloscape":
        c = check_submission(path, arrays, arrays.steps - arrays.history)
        print(f"{path}: {c['lines']} lines, {c['sequences']} sequences, {c['objects']} scored "
              f"objects x {arrays.steps - arrays.history} frames (format check passed)")
    else:
        print(f"{path}: {rows.height} rows ({arrays.num_scenes} scenes, "
              f"{rows.select('scene_id', 'agent_id').n_unique()} agents)")
    return 0


def _writable(out: str | None, folder: bool = False) -> None:
    """``--out`` checked before minutes of work: a folder where a file is wanted, a file
    where a folder is, or no permission is ``grip: error``, exit 2, nothing written."""
    from grip_lightning.deploy.paths import (
        OutPathError,
        check_out_apart,
        check_out_dir,
        check_out_file,
        prepared_folder_of,
    )

    if out is None:
        return
    try:
        (check_out_dir if folder else check_out_file)(out)
        if not folder:
            check_out_apart(out)  # never a file of a prepared dataset folder
        elif (inside := prepared_folder_of(out)) is not None:
            raise OutPathError(f"{out}: is inside the prepared dataset folder {inside} (its "
                               "files belong to grip prepare; write outputs elsewhere)")
    except OutPathError as e:
        _usage_error(str(e))


class _write_errors:  # noqa: N801 (used as a context manager, like contextlib's)
    """An OSError of an (atomic) write as ``grip: error: OUT: cannot write``, exit 2: what
    ``_writable`` could not foresee (a full disk, a folder made meanwhile)."""

    def __init__(self, out: str | Path) -> None:
        self.out = out

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: type | None, e: BaseException | None, tb: object) -> bool:
        if isinstance(e, OSError):
            name = getattr(e, "filename", None)
            if name and not Path(name).resolve().is_relative_to(Path(self.out).resolve().parent):
                _usage_error(f"{name}: {e.strerror or e}")  # not a write of ours (a read)
            _usage_error(f"{self.out}: cannot write ({e.strerror or e})")
        return False


def check_json(path: str | Path | None, args: argparse.Namespace | None = None,
               inputs: Sequence[str | Path | None] = (),
               apart_from: Sequence[str | Path] = (), owner: str = "") -> None:
    """``--json PATH`` checked before the work, as an ``--out``: it can become a file, lies
    in no prepared dataset folder and is none of the command's inputs (``_inputs(args)``
    and ``inputs``); ``apart_from``: folders the command owns (replaced whole, or only
    grip's files there: ``owner`` says whose), where it must not be either. ``grip:
    error``, exit 2, nothing written."""
    import os

    from grip_lightning.deploy.paths import check_out_apart

    if path is None:
        return
    _writable(str(path))
    check_out_apart(path, [*(_inputs(args) if args is not None else []), *inputs])
    for folder in apart_from:
        if Path(os.path.abspath(path)).is_relative_to(os.path.abspath(folder)):
            _usage_error(f"--json: {path}: is inside {folder} ({owner}; write the figures "
                         "elsewhere)")


def finite(value: object) -> object:
    """``value`` (dicts, lists, numbers) with every nan or inf as None: a figure over no
    data, printed as ``-``, is JSON's null, never a number."""
    import math

    if isinstance(value, dict):
        return {str(k): finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | Path | None, figures: dict) -> None:
    """``figures`` as a JSON object at ``path`` (``--json``; checked before by
    :func:`check_json`), whole or not at all (``util.atomic``), then ``wrote PATH``."""
    if path is None:
        return
    text = json.dumps(figures, indent=2, allow_nan=False) + "\n"  # a nan here is a bug
    with _write_errors(path):
        atomic_write(path, lambda tmp: tmp.write_text(text))
    print(f"wrote {path}")


def export_gt(args: argparse.Namespace) -> int:
    from grip_lightning.data.contract import ContractError
    from grip_lightning.eval.submission import export_ground_truth
    from grip_lightning.prep.errors import PrepareError

    _writable(args.out, folder=True)
    for name in (f"{args.split}_gt.txt", f"{args.split}_objects.txt"):  # both or neither
        _writable(str(Path(args.out) / name))
        _apart(Path(args.out) / name, args)
    arrays = _split(args)
    try:
        with _write_errors(args.out):
            gt, objects = export_ground_truth(arrays, args.out, args.split)
    except ContractError as e:  # a split without ground truth (submit): name its file
        raise PrepareError(_split_file(args), str(e)) from None
    print(f"{gt}: ground truth of {arrays.num_scenes} sequences "
          f"x {arrays.steps - arrays.history} frames")
    print(f"{objects}: {int(arrays.scored.sum())} scored objects, one line per sequence")
    return 0


def evaluate(args: argparse.Namespace) -> int:
    from grip_lightning.eval.evaluate import evaluate_files, evaluate_predictor, format_evaluation

    check_json(args.json, args)
    if args.pred:
        ev = evaluate_files(args.pred, args.gt, args.objects, future=args.future)
    else:
        arrays = _split(args)
        ev = evaluate_predictor(load_predictor(args, arrays), arrays, args.batch_size,
                                source=_split_file(args))
    print(format_evaluation(ev))
    # evaluate_* raise on a figure over no data, so these are numbers (allow_nan: a guard)
    write_json(args.json, ev.as_dict())
    return 0


def check(args: argparse.Namespace) -> int:
    from grip_lightning.eval.submission import check_submission

    check_json(args.json, args, [args.file])
    arrays = _split(args)
    c = check_submission(args.file, arrays, arrays.steps - arrays.history)
    print(f"{args.file}: format check passed: {c['sequences']} sequences, {c['objects']} "
          f"scored objects, {c['frames']} frames, {c['lines']} lines")
    write_json(args.json, {"file": str(args.file), "data": str(args.data), "split": args.split,
                           "passed": True, **c})
    return 0


def _save(fig, path: Path) -> Path:  # noqa: ANN001 (matplotlib Figure)
    # a bare Figure (eval.figures): pyplot never held it, so there is nothing to close
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    return path


def plot_scenes(args: argparse.Namespace) -> int:
    import numpy as np

    from grip_lightning.eval.figures import scenes_figure, titled

    _writable(args.out, folder=True)
    arrays = _split(args)
    predictor = load_predictor(args, arrays)
    predictor.check_horizon(arrays)  # predict_batch below does not
    n = min(args.n, arrays.num_scenes)
    # spread over the split: neighbouring windows overlap and look alike
    idx = np.unique(np.linspace(0, arrays.num_scenes - 1, n).round().astype(int))
    batch = predictor.collator(predictor.layout(arrays))(idx)
    pred = predictor.predict_batch(batch)
    fig = scenes_figure(batch, pred, n=len(idx), cols=args.cols)
    titled(fig, f"{predictor.name} on {args.split} ({Path(args.data).name})", top=0.97)
    target = Path(args.out) / f"scenes_{predictor.name}_{args.split}.png"
    _writable(str(target))  # the name is known only now; a folder there is refused too
    with _write_errors(target):
        out = _save(fig, target)
    print(f"{out}: {len(idx)} scenes")
    return 0


def _listed(value: str | list[str] | None) -> list[str]:
    """A ``plot scenes`` option: one use is a plain value, repeated a list (``cli.main``)."""
    return [] if value is None else [value] if isinstance(value, str) else list(value)


def plot_scenes_models(args: argparse.Namespace) -> int:
    """``plot scenes`` with several ``--ckpt`` / ``--model``: one figure, each model dashed in
    its own colour (the paper's yellow GRIP++, green CS-LSTM), on the same scenes. One model
    goes to :func:`plot_scenes`, unchanged."""
    import numpy as np
    import torch

    from grip_lightning.data.batch import rotate
    from grip_lightning.eval.figures import (
        model_colours,
        model_kind,
        scenes_figure_models,
        titled,
    )

    ckpts, models = _listed(args.ckpt), _listed(args.model)
    if not ckpts and not models:
        _usage_error("plot scenes: give at least one --ckpt or --model")
    if len(ckpts) + len(models) == 1:
        args.ckpt, args.model = (ckpts or [None])[0], (models or [None])[0]
        return plot_scenes(args)
    _writable(args.out, folder=True)
    arrays = _split(args)
    predictors = []
    for spec, is_ckpt in [*((c, True) for c in ckpts), *((m, False) for m in models)]:
        one = argparse.Namespace(ckpt=spec if is_ckpt else None, model=None if is_ckpt else spec,
                                 eval_rotations=args.eval_rotations if is_ckpt else None,
                                 eval_mirror=getattr(args, "eval_mirror", None) if is_ckpt
                                 else None, device=getattr(args, "device", None),
                                 precision=getattr(args, "precision", None))
        p = load_predictor(one, arrays)
        p.check_horizon(arrays)  # predict_batch below does not
        predictors.append((spec, p))
    n = min(args.n, arrays.num_scenes)
    idx = np.unique(np.linspace(0, arrays.num_scenes - 1, n).round().astype(int))
    ref = predictors[0][1].collator(predictors[0][1].layout(arrays))(idx)
    preds, kinds = {}, {}
    for spec, p in predictors:
        label = p.name if p.name not in preds else f"{p.name} ({spec})"
        # each model's own graph and layout; its forecast moved into the drawn batch's slots
        batch = p.collator(p.layout(arrays))(idx)
        world = batch.to_world(p.predict_batch(batch))
        local = world - ref.origin[:, None, None, :]
        local = rotate(local, ref.rotation)  # into the drawn batch's scene frames
        out = torch.full((*ref.agent_id.shape, world.shape[2], 2), float("nan"),
                         dtype=torch.float64)
        for b in range(len(idx)):
            slot = {int(a): k for k, a in enumerate(ref.agent_id[b].tolist()) if a >= 0}
            for k, a in enumerate(batch.agent_id[b].tolist()):
                if a >= 0 and bool(batch.scored[b, k]) and int(a) in slot:
                    out[b, slot[int(a)]] = local[b, k]
        preds[label], kinds[label] = out, model_kind(p.net)
    fig = scenes_figure_models(ref, preds, model_colours(kinds), n=len(idx), cols=args.cols)
    titled(fig, f"{' vs '.join(preds)} on {args.split} ({Path(args.data).name})", top=0.97)
    stem = "+".join(p.name for _, p in predictors)
    target = Path(args.out) / f"scenes_{stem}_{args.split}.png"
    _writable(str(target))
    with _write_errors(target):
        out_path = _save(fig, target)
    colours = model_colours(kinds)
    print(f"{out_path}: {len(idx)} scenes, " + ", ".join(
        f"{label} ({colours[label]} --)" for label in preds))
    return 0


def plot_location(args: argparse.Namespace) -> int:
    """RMSE by longitudinal position around the scene's centre vehicle, one curve per
    whole-second horizon (the paper's location figure); needs NGSIM's ``center`` column."""
    import numpy as np

    from grip_lightning.eval.figures import (
        FEET_M,
        location_errors,
        location_figure,
        world_predictions,
    )

    if args.bins < 1 or not args.extent_ft > 0:
        _usage_error(f"--bins {args.bins} --extent_ft {args.extent_ft}: expected bins >= 1 "
                     "and an extent > 0 ft")
    _writable(args.out)
    check_json(args.json, args, [args.out])
    arrays = _split(args)
    if arrays.center is None:
        _usage_error(f"{_split_file(args)}: no `center` column (plot location bins agents by "
                     "their position relative to each scene's centre vehicle, which grip "
                     "prepare ngsim writes)")
    predictor = load_predictor(args, arrays)
    edges = np.linspace(-args.extent_ft, args.extent_ft, args.bins + 1) * FEET_M
    bins = location_errors(arrays, world_predictions(predictor, arrays, args.batch_size), edges)
    if not bins.count.any():
        _usage_error(f"{_split_file(args)}: no scored agent with ground truth at a whole-second "
                     f"horizon within ±{args.extent_ft:g} ft of its centre vehicle")
    fig = location_figure(bins, f"{predictor.name} on {args.split} ({Path(args.data).name})")
    with _write_errors(args.out):
        out = _save(fig, Path(args.out))
    figures = {"model": predictor.name, "split": args.split, "data": str(args.data),
               **bins.as_dict()}  # empty bins are left out: no nan
    print(f"{out}: RMSE (m) by position relative to the centre vehicle, {predictor.name}, "
          f"{int(bins.agents.sum())} agents in {int((bins.agents > 0).sum())} of "
          f"{len(bins.agents)} bins" + (f" ({bins.outside} outside)" if bins.outside else ""))
    heads = "".join(f"{f'{s} s':>7}" for s in bins.horizons_s)
    print(f"  {'bin (ft)':<16}{'agents':>7}{heads}{'n at ' + str(bins.horizons_s[-1]) + ' s':>10}")
    for b in np.flatnonzero(bins.agents):
        lo, hi = bins.edges_m[b] / FEET_M, bins.edges_m[b + 1] / FEET_M
        cells = "".join(f"{v:7.2f}" if n else f"{'-':>7}"
                        for v, n in zip(bins.rmse[b], bins.count[b], strict=True))
        print(f"  {f'[{lo:g}, {hi:g})':<16}{int(bins.agents[b]):>7}{cells}"
              f"{int(bins.count[b, -1]):>10}")
    write_json(args.json, figures)
    return 0


def plot_errors(args: argparse.Namespace) -> int:
    from grip_lightning.deploy.predictor import Predictor
    from grip_lightning.eval.evaluate import evaluate_predictor
    from grip_lightning.eval.figures import errors_figure, titled

    arrays = _split(args)
    specs = [*(args.ckpt or []), *(args.model or [])]
    if not specs:
        _usage_error("plot errors: give at least one --ckpt or --model")
    _writable(args.out)
    check_json(args.json, args, [args.out])
    curves = {}
    for spec in specs:
        p = _on_device(Predictor.load(spec, arrays.history, arrays.steps - arrays.history),
                       args)
        label = p.name if p.name not in curves else f"{p.name} ({spec})"
        print(f"scoring {label} on {arrays.num_scenes} {args.split} scenes ...", flush=True)
        curves[label] = evaluate_predictor(p, arrays, args.batch_size,
                                           source=_split_file(args)).ade_per_step
    dt = float(read_manifest(args.data).get("dt_seconds", 0.5))
    fig = errors_figure(curves, dt)
    titled(fig, f"ADE per future step, {args.split} split", top=0.94)
    with _write_errors(args.out):
        out = _save(fig, Path(args.out))
    print(f"{out}: {', '.join(curves)}")
    for label, per in curves.items():
        print(f"  {label}: " + "  ".join(
            f"{c} " + "/".join(f"{v:.2f}" for v in vals) for c, vals in per.items()
        ))
    write_json(args.json, {"split": args.split, "data": str(args.data), "dt_seconds": dt,
                           "plot": str(out), "ade_per_step": finite(curves)})
    return 0


def compare(args: argparse.Namespace) -> int:
    import sys

    from grip_lightning.experiments.compare import CompareError
    from grip_lightning.experiments.compare import compare as run_compare

    _writable(args.out, folder=True)
    outputs = ("compare.md", "compare.csv", "val_curves.png") if args.out else ()
    for name in outputs:
        _writable(str(Path(args.out) / name))  # one refused mid-way would leave a mixed set
    check_json(args.json, None, [*(Path(args.out) / n for n in outputs),
                                 *(Path(r) / "metrics.csv" for r in args.runs),
                                 *(Path(r) / "config.yaml" for r in args.runs)])
    try:
        with _write_errors(args.out):
            print(run_compare(args.runs, args.out, args.through_epoch))
        if args.json:
            from grip_lightning.experiments.compare import read_run

            runs = [read_run(r, args.through_epoch) for r in args.runs]
            write_json(args.json, {"through_epoch": args.through_epoch, **runs_figures(runs)})
    except CompareError as e:
        print(f"grip: error: {e}", file=sys.stderr)
        return 2
    return 0


def runs_figures(runs: Sequence) -> dict:  # Sequence[compare.RunSummary]
    """What ``grip compare`` (and ``grip fit --seeds``) print of ``runs``, as data: each run's
    best val and test metrics, epochs and wall minutes, the config keys that differ
    between the runs (with each run's value), and each group of runs that differ only in
    their seeds or folds: the mean and sample std of every metric all of its runs have."""
    import statistics

    from grip_lightning.experiments.compare import (
        differing_keys,
        group_label,
        run_labels,
        seed_groups,
        with_defaults,
    )

    labels = run_labels(runs)
    keys = differing_keys(runs)
    configs = with_defaults(runs)
    per_run = [{"run": lab, "path": str(r.path), "epochs": r.epochs, "best_epoch": r.best_epoch,
                "best_val": r.best_val, "test": r.test, "wall_min": r.wall_min,
                "config": {k: c[k] for k in keys if k in c}}
               for lab, r, c in zip(labels, runs, configs, strict=True)]
    groups = []
    for group in seed_groups(runs):
        if len(group) < 2:
            continue
        stats: dict[str, dict] = {}
        for where in ("best_val", "test"):
            shared = set.intersection(*(set(getattr(runs[i], where)) for i in group))
            for key in sorted(shared):
                vals = [float(getattr(runs[i], where)[key]) for i in group]
                stats.setdefault(where, {})[key] = {"mean": statistics.fmean(vals),
                                                    "std": statistics.stdev(vals)}
        groups.append({"config": group_label(labels[group[0]]),
                       "runs": [labels[i] for i in group], **stats})
    return finite({"runs": per_run, "differing_keys": keys, "groups": groups})  # type: ignore[return-value]


def ablation(args: argparse.Namespace) -> int:
    import sys

    from grip_lightning.experiments import ablation as ab

    extra = [a for a in (args.fit_args or []) if a != "--"]
    rows = [r.strip().lower() for r in args.rows.split(",")] if args.rows else None
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        print(f"grip: error: --seeds {args.seeds!r}: expected integers, e.g. 0,1,2",
              file=sys.stderr)
        return 2
    check_json(args.json, None, [Path(args.out) / "ablation.md", Path(args.out) / "ablation.png"])
    try:
        ab.run(args.configs, args.schedule, rows, args.runs, args.out, args.epochs, extra,
               args.force, base=args.base, seeds=seeds, jobs=args.jobs)
        if args.json:
            write_json(args.json, ablation_figures(args, rows, seeds))
    except ab.AblationError as e:
        print(f"grip: error: {e}", file=sys.stderr)
        return 2
    return 0


def ablation_figures(args: argparse.Namespace, keys: list[str] | None, seeds: list[int]
                     ) -> dict:
    """What ``ablation.md`` holds, as data: per row its change, the paper's WSADE, and the
    mean and sample std over the seeds of its test metrics and best validation WSADE."""
    import statistics

    from grip_lightning.experiments import ablation as ab
    from grip_lightning.experiments.compare import read_run

    epochs = args.epochs or ab.SCHEDULES[args.schedule]
    rows = []
    for row in ab.discover(args.configs, args.base):
        if keys and row.key not in keys:
            continue
        scores = []
        for seed in seeds:
            run = read_run(Path(args.runs) / ab.run_name(row, args.schedule, seed))
            scores.append({**run.test, **({"val/wsade": run.best_val["val/wsade"]}
                                          if "val/wsade" in run.best_val else {})})
        shared = set.intersection(*(set(s) for s in scores))
        rows.append({"row": row.key, "label": row.label, "change": row.change,
                     "paper_wsade": row.paper, "seeds": seeds, "figures": {
                         m: {"mean": statistics.fmean(v := [float(s[m]) for s in scores]),
                             "std": statistics.stdev(v) if len(v) > 1 else 0.0}
                         for m in sorted(shared)}})
    return finite({"schedule": args.schedule, "epochs": epochs, "rows": rows})  # type: ignore[return-value]


def sweep(args: argparse.Namespace) -> int:
    import sys

    from grip_lightning.experiments import sweep as sw

    if args.json:
        inputs: list[str | Path | None] = [args.sweep]
        # the study's SQLite file is an input too; a bad sweep file: main_entry says why
        with contextlib.suppress(sw.SweepError):
            inputs.append(sw.sqlite_file(args.storage or sw.load_spec(args.sweep)
                                         .default_storage()))
        check_json(args.json, None, inputs)
    status = sw.main_entry(args)
    if status == 0 and args.json:
        try:
            figures = sweep_figures(sw.load_spec(args.sweep), args.storage, args.study)
        except sw.SweepError as e:
            print(f"grip: error: {e}", file=sys.stderr)
            return 2
        write_json(args.json, figures)
    return status


def sweep_figures(spec, storage: str | None, study_name: str | None) -> dict:  # noqa: ANN001
    """What ``grip sweep --report`` prints first, as data: the study, its objective, the
    trials per state, the best trial (value, parameters, run folder) and every trial
    (state, value or last reported value, parameters)."""
    from optuna.trial import TrialState

    from grip_lightning.experiments.sweep import open_study

    study = open_study(spec, storage, study_name, create=False)
    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    best = study.best_trial if complete else None

    def value(t) -> float | None:  # noqa: ANN001
        if t.value is not None:
            return t.value
        return list(t.intermediate_values.values())[-1] if t.intermediate_values else None

    return finite({
        "study": study.study_name, "metric": spec.metric, "direction": spec.direction,
        "trials": {s.name.lower(): sum(t.state == s for t in trials) for s in TrialState},
        "best": None if best is None else {
            "number": best.number, "value": best.value, "params": best.params,
            "run_dir": best.user_attrs.get("run_dir")},
        "all_trials": [{"number": t.number, "state": t.state.name.lower(), "value": value(t),
                        "params": t.params} for t in trials],
    })  # type: ignore[return-value]


def export(args: argparse.Namespace) -> int:
    import sys

    from grip_lightning.deploy.export import ExportError
    from grip_lightning.deploy.export import export as run_export
    from grip_lightning.deploy.predictor import Predictor

    _writable(args.out)
    _apart(args.out, args)  # never over the checkpoint it exports
    check_json(args.json, args, [args.out])
    predictor = Predictor.from_checkpoint(args.ckpt)
    try:
        r = run_export(predictor, args.format, args.out, _split(args),
                       progress=lambda line: print(line, flush=True))
    except ExportError as e:
        print(f"grip: error: {e}", file=sys.stderr)
        return 2
    print(f"{r['path']}: {args.format}, {r['bytes'] / 1e6:.2f} MB; checked on real "
          f"{args.split} scenes (1, 7, 32 scenes at once): max |diff| {r['max_abs_diff_m']:.2e} m")
    write_json(args.json, {"format": args.format, "ckpt": str(args.ckpt), "data": str(args.data),
                           "split": args.split, **r})
    return 0


def dashboard(args: argparse.Namespace) -> int:
    from grip_lightning.experiments.dashboard import serve

    storage = args.storage
    if args.sweep:
        from grip_lightning.experiments.sweep import load_spec, sqlite_file

        storage = load_spec(args.sweep).default_storage()
        db = sqlite_file(storage)
        if db is not None and not db.is_file():
            _usage_error(f"{args.sweep}: its study has no storage yet ({db}): run grip sweep "
                         f"{args.sweep} first, or give --storage")
    return serve(Path(args.runs), storage, args.host, args.tensorboard_port,
                 args.optuna_port, once=args.once)
