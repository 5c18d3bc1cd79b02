"""Handlers of the ``grip`` verbs that work on trained models and their outputs.

predict, export-gt, evaluate, check-submission, plot and compare: each takes the parsed
arguments, prints what it did, and returns an exit status. Bad input raises the project's
one-line errors (caught in ``cli.main``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from grip_lightning.data.contract import SceneArrays, load_split, read_manifest
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.util.atomic import atomic_write


def load_predictor(args: argparse.Namespace, arrays: SceneArrays) -> Predictor:
    """``--ckpt PATH`` or ``--model NAME`` (a parameter-free baseline)."""
    spec = getattr(args, "model", None) or args.ckpt
    predictor = Predictor.load(spec, arrays.history, arrays.steps - arrays.history)
    k = getattr(args, "eval_rotations", None)
    if k is not None:
        if not hasattr(predictor.net, "eval_rotations"):
            _usage_error(f"--eval-rotations: {spec} is not a GRIP++ checkpoint (an exported "
                         "file or a baseline has no eval_rotations)")
        if k < 1:
            _usage_error(f"--eval-rotations {k}: expected an integer >= 1")
        predictor.net.eval_rotations = k
    return predictor


def _usage_error(message: str) -> None:
    """``grip: error: <message>``, exit status 2."""
    import sys

    print(f"grip: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def _split(args: argparse.Namespace) -> SceneArrays:
    return load_split(args.data, args.split)


def _split_file(args: argparse.Namespace) -> Path:
    """The file ``_split`` reads, to name in errors about its content."""
    return Path(args.data) / f"{args.split}.parquet"


def predict(args: argparse.Namespace) -> int:
    from grip_lightning.eval.submission import check_submission, write_submission

    _writable(args.out)
    arrays = _split(args)
    predictor = load_predictor(args, arrays)
    fmt = args.format or ("apolloscape" if Path(args.out).suffix == ".txt" else "parquet")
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
    from grip_lightning.deploy.paths import OutPathError, check_out_dir, check_out_file

    if out is None:
        return
    try:
        (check_out_dir if folder else check_out_file)(out)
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


def export_gt(args: argparse.Namespace) -> int:
    from grip_lightning.eval.submission import export_ground_truth

    arrays = _split(args)
    gt, objects = export_ground_truth(arrays, args.out, args.split)
    print(f"{gt}: ground truth of {arrays.num_scenes} sequences "
          f"x {arrays.steps - arrays.history} frames")
    print(f"{objects}: {int(arrays.scored.sum())} scored objects, one line per sequence")
    return 0


def evaluate(args: argparse.Namespace) -> int:
    from grip_lightning.eval.evaluate import evaluate_files, evaluate_predictor, format_evaluation

    if args.pred:
        ev = evaluate_files(args.pred, args.gt, args.objects, future=args.future)
    else:
        arrays = _split(args)
        ev = evaluate_predictor(load_predictor(args, arrays), arrays, args.batch_size,
                                source=_split_file(args))
    # evaluate_* raise on a figure over no data, so these are numbers (allow_nan: a guard)
    text = json.dumps(ev.as_dict(), indent=2, allow_nan=False) if args.json else ""
    print(format_evaluation(ev))
    if args.json:
        atomic_write(args.json, lambda tmp: tmp.write_text(text))
        print(f"wrote {args.json}")
    return 0


def check(args: argparse.Namespace) -> int:
    from grip_lightning.eval.submission import check_submission

    arrays = _split(args)
    c = check_submission(args.file, arrays, arrays.steps - arrays.history)
    print(f"{args.file}: format check passed: {c['sequences']} sequences, {c['objects']} "
          f"scored objects, {c['frames']} frames, {c['lines']} lines")
    return 0


def _save(fig, path: Path) -> Path:  # noqa: ANN001 (matplotlib Figure)
    # a bare Figure (experiments.plots): pyplot never held it, so there is nothing to close
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    return path


def plot_scenes(args: argparse.Namespace) -> int:
    import numpy as np

    from grip_lightning.experiments.plots import scenes_figure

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
    fig.suptitle(f"{predictor.name} on {args.split} ({Path(args.data).name})", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    target = Path(args.out) / f"scenes_{predictor.name}_{args.split}.png"
    _writable(str(target))  # the name is known only now; a folder there is refused too
    with _write_errors(target):
        out = _save(fig, target)
    print(f"{out}: {len(idx)} scenes")
    return 0


def plot_errors(args: argparse.Namespace) -> int:
    from grip_lightning.eval.evaluate import evaluate_predictor
    from grip_lightning.experiments.plots import errors_figure

    arrays = _split(args)
    specs = [*(args.ckpt or []), *(args.model or [])]
    if not specs:
        _usage_error("plot errors: give at least one --ckpt or --model")
    _writable(args.out)
    curves = {}
    for spec in specs:
        p = Predictor.load(spec, arrays.history, arrays.steps - arrays.history)
        label = p.name if p.name not in curves else f"{p.name} ({spec})"
        curves[label] = evaluate_predictor(p, arrays, args.batch_size,
                                           source=_split_file(args)).ade_per_step
    dt = float(read_manifest(args.data).get("dt_seconds", 0.5))
    fig = errors_figure(curves, dt)
    fig.suptitle(f"ADE per future step, {args.split} split", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    with _write_errors(args.out):
        out = _save(fig, Path(args.out))
    print(f"{out}: {', '.join(curves)}")
    for label, per in curves.items():
        print(f"  {label}: " + "  ".join(
            f"{c} " + "/".join(f"{v:.2f}" for v in vals) for c, vals in per.items()
        ))
    return 0


def compare(args: argparse.Namespace) -> int:
    import sys

    from grip_lightning.experiments.compare import CompareError
    from grip_lightning.experiments.compare import compare as run_compare

    _writable(args.out, folder=True)
    for name in ("compare.md", "compare.csv", "val_curves.png") if args.out else ():
        _writable(str(Path(args.out) / name))  # one refused mid-way would leave a mixed set
    try:
        with _write_errors(args.out):
            print(run_compare(args.runs, args.out, args.through_epoch))
    except CompareError as e:
        print(f"grip: error: {e}", file=sys.stderr)
        return 2
    return 0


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
    try:
        ab.run(args.configs, args.schedule, rows, args.runs, args.out, args.epochs, extra,
               args.force, base=args.base, seeds=seeds, jobs=args.jobs)
    except ab.AblationError as e:
        print(f"grip: error: {e}", file=sys.stderr)
        return 2
    return 0


def sweep(args: argparse.Namespace) -> int:
    from grip_lightning.experiments.sweep import main_entry

    return main_entry(args)


def export(args: argparse.Namespace) -> int:
    import sys

    from grip_lightning.deploy.export import ExportError
    from grip_lightning.deploy.export import export as run_export

    _writable(args.out)
    predictor = Predictor.from_checkpoint(args.ckpt)
    try:
        r = run_export(predictor, args.format, args.out, _split(args))
    except ExportError as e:
        print(f"grip: error: {e}", file=sys.stderr)
        return 2
    print(f"{r['path']}: {args.format}, {r['bytes'] / 1e6:.2f} MB; checked on real "
          f"{args.split} scenes (1, 7, 32 scenes at once): max |diff| {r['max_abs_diff_m']:.2e} m")
    return 0
