"""The ``grip`` command: one entry point for preparing, training, benchmarking and more.

``grip fit|validate|test`` go to LightningCLI (configs/*.yaml); every other verb is a plain
argparse command (handlers in ``commands.py``). ``grip predict`` among them: it runs
``deploy.Predictor`` on a checkpoint or run folder, not LightningCLI's ``predict`` (no
``--config``, no Trainer), so a forecast needs no training config. Both kinds speak one
dialect, LightningCLI's (``cli.dialect``): snake_case flags (``--batch_size``), booleans
``true|false``, precisions ``32-true|bf16-mixed|16-mixed``; the kebab-case spellings of the
release before still work, with a deprecation line. The checkpoint flag is one flag in every
verb: ``--ckpt`` and ``--ckpt_path`` both work (see ``CKPT_FLAGS``). Expected failures (bad
input, missing folders) print one line and exit with status 2; nothing else is caught, so
real bugs keep their traceback.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys
from collections.abc import Sequence
from typing import Any, NoReturn

from grip_lightning.cli import dialect
from grip_lightning.cli.options import add_dataclass_flags, at_least, options_from_args
from grip_lightning.util.allocator import keep_freed_memory
from grip_lightning.util.errors import GripError
from grip_lightning.util.processes import die_with_parent

LIGHTNING_VERBS = ("fit", "validate", "test")
#: Spellings of the checkpoint flag. LightningCLI's is ``--ckpt_path``, the argparse verbs'
#: ``--ckpt``; a user who just resumed with one tries it on the other verbs, so all take each
#: (``--ckpt-path``, the kebab-case one, is an old spelling: ``cli.dialect``).
CKPT_FLAGS = ("--ckpt", "--ckpt_path")
OLD_CKPT_FLAG = "--ckpt-path"
BASELINES = ["constant_velocity"]  # parameter-free models usable without a checkpoint


def _prepare(args: argparse.Namespace) -> int:
    from grip_lightning.prep import apolloscape

    opts = options_from_args(apolloscape.Options, args)
    _check_prepare_json(args, "apolloscape")
    m = apolloscape.prepare(
        args.raw, args.out, opts, url=args.url, progress=not args.quiet, force=args.force
    )
    _print_prepared(m, args, ("train", "val", "test", "submit"))
    return 0


def _check_prepare_json(args: argparse.Namespace, name: str) -> None:
    """``--json`` of a prepare: not one of the raw files, not inside the output folder
    (grip prepare replaces it whole)."""
    if args.json:
        from grip_lightning.cli.commands import check_json

        raw = args.raw if isinstance(args.raw, list) else [args.raw]
        check_json(args.json, None, raw, apart_from=[os.path.join(args.out, name)],
                   owner="the folder grip prepare writes")


def _print_prepared(m: dict, args: argparse.Namespace,
                    splits: Sequence[str] = ("train", "val", "test")) -> None:
    """The summary of a prepare: written or up to date, then one line per split; with
    ``--json``, the same as a JSON object."""
    folder = os.path.join(args.out, m["dataset"])
    if m["skipped"]:
        print(f"{folder}: up to date (same inputs and options), nothing rebuilt")
    else:
        print(f"{folder}: written in {m['seconds']:.2f} s")
    figures: dict[str, Any] = {"folder": folder, "dataset": m["dataset"],
                               "skipped": bool(m["skipped"]),
                               "seconds": None if m["skipped"] else m["seconds"], "splits": {}}
    for split in splits:
        c = m["splits"][split]
        size = m["files"][f"{split}.parquet"]["bytes"]
        print(
            f"  {split:<7} {c['scenes']:>6} scenes {c['agents']:>7} agents "
            f"{c['scored_agents']:>7} scored  max {c['max_agents_per_scene']:>3}/scene  "
            f"{size / 1e6:6.2f} MB"
        )
        figures["splits"][split] = {k: c[k] for k in ("scenes", "agents", "scored_agents",
                                                      "max_agents_per_scene")} | {"bytes": size}
    if args.json:
        from grip_lightning.cli.commands import write_json

        write_json(args.json, figures)


def _prepare_ngsim(args: argparse.Namespace) -> int:
    from grip_lightning.prep import ngsim

    opts = options_from_args(ngsim.Options, args)
    _check_prepare_json(args, "ngsim")
    m = ngsim.prepare(args.raw, args.out, opts, progress=not args.quiet, force=args.force)
    _print_prepared(m, args)
    return 0


def _prepare_table(args: argparse.Namespace) -> int:
    from grip_lightning.prep import table

    opts = options_from_args(table.Options, args)
    _check_prepare_json(args, opts.name)
    m = table.prepare(args.raw, args.out, opts, progress=not args.quiet, force=args.force)
    _print_prepared(m, args)
    return 0


def _bench(args: argparse.Namespace) -> int:
    from grip_lightning.experiments import bench

    # the request and the --json path checked before the parts run (they take minutes)
    config = args.config or bench.DEFAULT_CONFIG
    bench.check_json(args.json, [args.raw, args.ngsim_raw, args.ckpt, config])
    bench.check_inputs(args.what, args.raw, args.ckpt, args.ngsim_raw, config=config)
    # a DeviceError: one line (a GripError)
    results = bench.run(args.what, raw=args.raw, repeats=args.repeats, threads=args.threads,
                        ckpt=args.ckpt, ngsim_raw=args.ngsim_raw, device=args.device,
                        precision=dialect.precision(args.precision), config=config)
    print(bench.format_table(results))
    if args.json:
        bench.write_json(args.json, results)
    return 0


def _add_prepare(sub: argparse._SubParsersAction) -> None:
    """``grip prepare apolloscape|ngsim|table``: each dataset's options are the flags of its
    ``prep.options`` dataclass (help, types, defaults and checks live there); --raw, --out,
    --url, --force and --quiet are the verb's own."""
    prep = sub.add_parser("prepare", help="raw data -> Parquet scenes + manifest.json")
    prep_sub = prep.add_subparsers(dest="dataset", required=True)
    _add_prepare_apolloscape(prep_sub)
    _add_prepare_ngsim(prep_sub)
    _add_prepare_table(prep_sub)


def _add_prepare_apolloscape(prep_sub: argparse._SubParsersAction) -> None:
    """``grip prepare apolloscape``."""
    from grip_lightning.prep.options import ApolloscapeOptions

    apo = prep_sub.add_parser("apolloscape", help="ApolloScape trajectory (2 Hz, 6 + 6 frames)")
    apo.add_argument("--raw", default="data/raw/apolloscape",
                     help="folder with prediction_train/ and prediction_test/ (downloaded when "
                     "missing)")
    apo.add_argument("--out", default="data/processed", help="output root (writes OUT/apolloscape)")
    add_dataclass_flags(apo, ApolloscapeOptions)
    apo.add_argument("--url", default=os.environ.get("GRIP_APOLLO_URL"),
                     help="base URL of prediction_train.zip / prediction_test.zip "
                     "(default: ApolloScape's; env GRIP_APOLLO_URL)")
    _rebuild_args(apo)
    apo.set_defaults(func=_prepare)


def _add_prepare_ngsim(prep_sub: argparse._SubParsersAction) -> None:
    """``grip prepare ngsim``."""
    from grip_lightning.prep.options import NgsimOptions

    ng = prep_sub.add_parser("ngsim", help="NGSIM I-80 / US-101 (10 Hz -> 5 Hz, 15 + 25 steps, "
                             "one centre vehicle per scene)")
    ng.add_argument("--raw", nargs="+", required=True,
                    help="raw NGSIM text (18 columns, no header) or CSV exports with a header; "
                    ".gz works; several files at once")
    ng.add_argument("--out", default="data/processed", help="output root (writes OUT/ngsim)")
    add_dataclass_flags(ng, NgsimOptions)
    _rebuild_args(ng)
    ng.set_defaults(func=_prepare_ngsim)


def _add_prepare_table(prep_sub: argparse._SubParsersAction) -> None:
    """``grip prepare table``."""
    from grip_lightning.prep.options import TableOptions

    tb = prep_sub.add_parser("table", help="any trajectory table (CSV, Parquet, whitespace "
                             "text) -> scenes of every agent in a window")
    tb.add_argument("--raw", nargs="+", required=True,
                    help="files, one source each (named by stem): CSV with a header, Parquet, "
                    "or whitespace/tab text without a header")
    tb.add_argument("--out", default="data/processed", help="output root (writes OUT/NAME)")
    add_dataclass_flags(tb, TableOptions)
    _rebuild_args(tb)
    tb.set_defaults(func=_prepare_table)


def _rebuild_args(p: argparse.ArgumentParser) -> None:
    """The options every ``grip prepare`` dataset shares."""
    p.add_argument("--force", action="store_true", help="rebuild even if up to date")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _json_arg(p, "the summary (folder, scenes, agents and bytes per split)")


def _json_arg(p: argparse._ActionsContainer, what: str) -> None:
    """``--json FILE``: what the verb prints, also as a JSON object (``commands.write_json``)."""
    p.add_argument("--json", metavar="FILE", help=f"also write {what} as JSON here")


class _Parser(argparse.ArgumentParser):
    """argparse with the project's one-line usage errors: ``grip: error: VERB: what``
    (exit status 2), not argparse's usage block, so a wrong flag reads like every other
    bad input. Subcommand parsers are of this class too (``add_subparsers`` default)."""

    def error(self, message: str) -> NoReturn:
        verb = self.prog.removeprefix("grip").strip()  # "grip prepare apolloscape" -> ...
        where = f"{verb}: " if verb else ""
        self.exit(2, f"grip: error: {where}{message} (see {self.prog} --help)\n")

    def parse_known_args(self, args: Sequence[str] | None = None,  # type: ignore[override]
                         namespace: argparse.Namespace | None = None
                         ) -> tuple[argparse.Namespace, list[str]]:
        """argparse's, on ``args`` in the new spellings (``dialect.normalise``: the old ones
        rewritten, one deprecation line each). A subcommand's parser gets its own turn."""
        args = sys.argv[1:] if args is None else list(args)
        return super().parse_known_args(dialect.normalise(self, args), namespace)


POSITIVE = at_least(1)


def _seconds(text: str) -> float:
    """An argparse ``type``: a finite number of seconds > 0 (``nan``, ``inf``, 0 refused)."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (0 < value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a number of seconds > 0, got {text!r}")
    return value
#: eval-time turns: one per degree at most (each is a whole forward pass)
ROTATIONS = at_least(1, 360)


#: the training verbs as ``grip --help`` lists them (LightningCLI parses their options)
LIGHTNING_HELP = {
    "fit": "train a config (LightningCLI: --config FILE, --key value ...; --seeds, --folds, "
           "--jobs: several runs)",
    "validate": "validate a trained run (LightningCLI, --ckpt_path)",
    "test": "test a trained run on the test split, the official rule (LightningCLI, "
            "--ckpt_path)",
}

#: what ``grip fit --help`` shows above LightningCLI's own list: the project's options
FIT_HELP = """grip fit: train GRIP++ (or another net) with LightningCLI. The project's own options:

  --config FILE          a config (configs/*.yaml); several compose left to right
  --seeds 0,1,2          one run per seed (runs NAME_seedS), mean +- std at the end
  --folds K              one run per validation fold of the recordings (runs NAME_foldF)
  --jobs N               runs of --seeds / --folds side by side (one thread each on 2 cores)
  --json FILE            with --seeds / --folds: their summary, also as JSON (all finished)
  --ckpt_path last|FILE  resume a run (also --ckpt)
  --run.name NAME        the run folder, runs/NAME (--run.dir moves the root)
  --run.overwrite true   train anew over a run of that name (removes only grip's files)
  --run.test_after_fit true   test the best checkpoint at the end (the official rule)
  --run.loggers '[csv, wandb, tensorboard]'   where metrics go (CSV always)
  Every other option is a config key: --trainer.max_epochs 28, --model.lr 0.001,
  --model.net.init_args.r 60, --data.batch_size 32 (docs/training.md). LightningCLI's list:
"""


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="grip",
        description="GRIP++ on PyTorch Lightning. Training verbs (fit, validate, test) take "
        "LightningCLI options: `grip fit --help`; `grip fit ... --seeds 0,1,2 [--jobs 2]` "
        "trains one config over several seeds (runs NAME_seedS, mean ± std at the end), "
        "`--folds K` over K validation folds of the recordings (runs NAME_foldF). "
        "The verbs below are not LightningCLI: predict, evaluate, plot and export take a "
        "checkpoint or run folder (--ckpt, also spelled --ckpt_path), not a --config. "
        "All verbs spell flags and values as LightningCLI does: --batch_size, booleans "
        "true|false (a switch such as --force also takes --force true|false), precisions "
        "32-true|bf16-mixed|16-mixed.",
    )
    sub = p.add_subparsers(dest="command", required=True)
    for verb, what in LIGHTNING_HELP.items():  # listed here; LightningCLI parses them
        sub.add_parser(verb, help=what, add_help=False)
    for add in (_add_prepare, _add_bench, _add_predict, _add_export_gt, _add_evaluate,
                _add_check_submission, _add_plot, _add_compare, _add_export, _add_sweep,
                _add_ablation, _add_dashboard):  # the order of `grip --help`
        add(sub)
    return p


def _add_bench(sub: argparse._SubParsersAction) -> None:
    """``grip bench``: speed benchmarks."""
    bench = sub.add_parser("bench", help="speed benchmarks (prints a table)")
    bench.add_argument("what", nargs="*", default=["prepare", "train"],
                       help="parts: startup, prepare, train, profile (where a training "
                       "step's and a batch-128 inference batch's time goes, by operator "
                       "group), infer, latency, flops, "
                       "models (the paper's CS-LSTM / GRIP / GRIP++ time table), compile "
                       "(torch.compile against the fused kernels; ~20 min) (default: "
                       "prepare train)")
    _ckpt_arg(bench, help="model for infer/latency/flops (default: a fresh "
              "paper-size GRIP++, same cost)")
    bench.add_argument("--config", metavar="FILE",
                       help="the grip fit config whose net is timed beside the paper-size one "
                       "(default: configs/apolloscape_grip_pp.yaml, make train's)")
    bench.add_argument("--raw", default="../shared/data/apolloscape")
    bench.add_argument("--ngsim_raw", default="../shared/data/ngsim_us101_subset/"
                       "us101_subset.csv.gz", help="NGSIM raw file for the models part")
    bench.add_argument("--repeats", type=POSITIVE, default=5)
    bench.add_argument("--threads", type=POSITIVE, default=2)
    bench.add_argument("--device", default="cpu", metavar="DEVICE",
                       help="where train / infer / latency run: cpu (default: the table "
                       "beside the authors' CPU figures), cuda, cuda:N or auto (a CUDA GPU "
                       "when torch sees one); the other parts time the CPU")
    bench.add_argument("--precision", choices=list(dialect.PRECISIONS), default="32-true",
                       help="the infer part's: float32 (32-true, default), or autocast to "
                       "bfloat16 / float16 (bf16-mixed / 16-mixed), checked against float32 "
                       "on the test split")
    _json_arg(bench, "the results")
    bench.set_defaults(func=_bench)


def _ckpt_arg(p: argparse._ActionsContainer, **kwargs: Any) -> None:
    """The checkpoint option of an argparse verb, under every ``CKPT_FLAGS`` spelling."""
    p.add_argument(*CKPT_FLAGS, dest="ckpt", metavar="CKPT", **kwargs)


def lightning_ckpt_args(args: Sequence[str]) -> list[str]:
    """``args`` of ``grip fit|validate|test`` with every ``CKPT_FLAGS`` spelling (``--ckpt X``,
    ``--ckpt=X``) as LightningCLI's ``--ckpt_path``. Without this jsonargparse takes
    ``--ckpt`` only as an abbreviation (lost once any other ``--ckpt...`` option exists).
    The old ``--ckpt-path`` too, with its deprecation line (``cli.dialect``)."""
    out = []
    for a in args:
        flag, eq, value = a.partition("=")
        if flag == OLD_CKPT_FLAG:
            dialect.warn(flag, "--ckpt_path")
        out.append(f"--ckpt_path{eq}{value}" if flag in (*CKPT_FLAGS, OLD_CKPT_FLAG) else a)
    return out


def _model_args(p: argparse.ArgumentParser, split: str = "test", many: bool = False) -> None:
    which = p.add_mutually_exclusive_group(required=True)
    _ckpt_arg(which, help="checkpoint of grip fit (or a run folder: its best one, "
              "or an exported .onnx / .pt2 / .ts file)"
              + ("; repeat it for the ensemble of several (their forecasts averaged)"
                 if many else ""), **({"action": "append"} if many else {}))
    which.add_argument("--model", choices=BASELINES,
                       help="a parameter-free baseline instead of a checkpoint")
    _data_args(p, split)
    p.add_argument("--batch_size", type=POSITIVE, default=128, help="scenes per forward pass")
    _rotations_arg(p)
    _device_arg(p)


def _device_arg(p: argparse._ActionsContainer) -> None:
    p.add_argument("--device", default="auto", metavar="DEVICE",
                   help="where the model runs: auto (a CUDA GPU when torch sees one, else "
                   "the CPU), cpu, cuda or cuda:N")
    p.add_argument("--precision", choices=list(dialect.PRECISIONS), default="32-true",
                   help="the forward in float32 (32-true, default), or under autocast to "
                   "bfloat16 / float16 (bf16-mixed / 16-mixed; forecasts still float32; see "
                   "docs/performance.md for what it changes)")


def _rotations_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--eval_rotations", type=ROTATIONS, metavar="K",
                   help="average GRIP++'s forecast over the scene turned K times (360/K "
                   "degrees apart); default: the checkpoint's own eval_rotations")
    p.add_argument("--eval_mirror", type=dialect.boolean, metavar="true|false",
                   help="also average over each turn's mirror image (x -> -x), for GRIP++ "
                   "trained with data.mirror_p; default: the checkpoint's own eval_mirror")


def _data_args(p: argparse.ArgumentParser, split: str = "test") -> None:
    p.add_argument("--data", default="data/processed/apolloscape", help="prepared dataset folder")
    p.add_argument("--split", default=split, help="split name (train, val, test, submit)")


class _Lazy:
    """A handler of ``commands`` imported on use: ``grip prepare`` need not import torch."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __call__(self, args: argparse.Namespace) -> int:
        from grip_lightning.cli import commands

        return getattr(commands, self.name)(args)


def _add_predict(sub: argparse._SubParsersAction) -> None:
    """``grip predict``: forecasts of a split -> Parquet or a submission file."""
    pr = sub.add_parser("predict", help="predictions for every scored agent -> Parquet or "
                        "an ApolloScape submission file",
                        description="Forecast every scored agent of a prepared split with a "
                        "checkpoint, run folder, exported file or baseline (the graph options "
                        "come from the checkpoint). Not LightningCLI's predict: it takes no "
                        "--config and starts no Trainer.")
    _model_args(pr, many=True)
    pr.add_argument("--out", required=True, help="output file (.parquet, or .txt = apolloscape)")
    pr.add_argument("--format", choices=["parquet", "apolloscape"],
                    help="default: apolloscape for .txt, else parquet")
    pr.set_defaults(func=_Lazy("predict"))


def _add_export_gt(sub: argparse._SubParsersAction) -> None:
    """``grip export-gt``: a split's future as official ground-truth files."""
    gt = sub.add_parser("export-gt", help="a prepared split's future as official ground-truth "
                        "and scored-objects files")
    _data_args(gt)
    gt.add_argument("--out", required=True, help="folder for SPLIT_gt.txt and SPLIT_objects.txt")
    gt.set_defaults(func=_Lazy("export_gt"))


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    """``grip evaluate``: the official rule, on files or on a model."""
    ev = sub.add_parser("evaluate", help="the official ApolloScape rule, on files or a model")
    files = ev.add_argument_group("on files")
    files.add_argument("--pred", help="submission file (frame_id object_id object_type x y) "
                       "or grip predict Parquet")
    files.add_argument("--gt", help="ground-truth file (grip export-gt)")
    files.add_argument("--objects", help="scored-objects file, one line per sequence")
    files.add_argument("--future", type=POSITIVE, default=6, help="frames per sequence")
    model = ev.add_argument_group("on a model (instead of --pred)")
    _ckpt_arg(model, action="append", help="checkpoint or run folder; repeat it for the "
              "ensemble of several (their forecasts averaged)")
    model.add_argument("--model", choices=BASELINES, help="a baseline instead of --ckpt")
    _data_args(model)
    model.add_argument("--folds", type=at_least(2), metavar="K",
                       help="score fold --fold of K instead of --split: the validation "
                       "recordings of grip fit --folds K's run F (the prepared train + val "
                       "pooled and cut as data.folds cuts them); the test split is never in it")
    model.add_argument("--fold", type=at_least(0), default=0, metavar="F",
                       help="with --folds: which fold (0..K-1; default 0)")
    model.add_argument("--batch_size", type=POSITIVE, default=128)
    _rotations_arg(model)
    _device_arg(model)
    _json_arg(ev, "the figures")
    # --split's default: test, or with --folds the fold (commands._split)
    ev.set_defaults(func=_evaluate_checked(ev, _Lazy("evaluate"), model), split=None)


def _add_check_submission(sub: argparse._SubParsersAction) -> None:
    """``grip check-submission``: a submission covers a split exactly."""
    ch = sub.add_parser("check-submission", help="check a submission covers a split exactly")
    ch.add_argument("file")
    _data_args(ch, split="submit")
    _json_arg(ch, "the counts checked")
    ch.set_defaults(func=_Lazy("check"))


def _add_plot(sub: argparse._SubParsersAction) -> None:
    """``grip plot scenes|location|errors``: PNG figures."""
    plot = sub.add_parser("plot", help="PNG figures: scenes, errors per step, errors by "
                          "location")
    plot_sub = plot.add_subparsers(dest="figure", required=True)
    _add_plot_scenes(plot_sub)
    _add_plot_location(plot_sub)
    _add_plot_errors(plot_sub)


class _OneOrMany(argparse.Action):
    """Repeatable, but one use stays a plain value (``plot scenes --ckpt X``: ``X``, as
    before the option took several); repeated, a list."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        have = getattr(namespace, self.dest, None)
        setattr(namespace, self.dest, values if have is None else
                [*(have if isinstance(have, list) else [have]), values])


def _add_plot_scenes(plot_sub: argparse._SubParsersAction) -> None:
    """``grip plot scenes``: scenes with their forecasts."""
    ps = plot_sub.add_parser("scenes", help="history (black), truth (red --), prediction "
                             "(yellow --), in metres; several --ckpt/--model: one colour each")
    _ckpt_arg(ps, action=_OneOrMany, help="checkpoint of grip fit (or a run folder: its best "
              "one, or an exported file); repeatable, each model in its own colour")
    ps.add_argument("--model", action=_OneOrMany, choices=BASELINES,
                    help="a parameter-free baseline (repeatable; combines with --ckpt)")
    _data_args(ps)
    ps.add_argument("--batch_size", type=POSITIVE, default=128, help="scenes per forward pass")
    _rotations_arg(ps)
    _device_arg(ps)
    ps.add_argument("--n", type=POSITIVE, default=8, help="scenes, spread over the split")
    ps.add_argument("--cols", type=POSITIVE, default=4)
    ps.add_argument("--out", default="figures", help="output folder")
    ps.set_defaults(func=_Lazy("plot_scenes_models"))


def _add_plot_location(plot_sub: argparse._SubParsersAction) -> None:
    """``grip plot location``: RMSE by position along the road."""
    plo = plot_sub.add_parser("location", help="RMSE by position along the road around the "
                              "scene's centre vehicle, one curve per whole-second horizon "
                              "(NGSIM: needs the center column)")
    _model_args(plo)
    plo.add_argument("--bins", type=POSITIVE, default=12, help="bins over -EXTENT .. EXTENT ft")
    plo.add_argument("--extent_ft", type=float, default=90.0,
                     help="half-width of the binned range, feet (NGSIM scenes: +-90 ft)")
    plo.add_argument("--out", default="figures/location.png", help="output PNG")
    _json_arg(plo, "the per-bin figures")
    plo.set_defaults(func=_Lazy("plot_location"), data="data/processed/ngsim")


def _add_plot_errors(plot_sub: argparse._SubParsersAction) -> None:
    """``grip plot errors``: ADE per future step, models side by side."""
    pe = plot_sub.add_parser("errors", help="ADE per future step per class, models side by side")
    _ckpt_arg(pe, action="append", help="checkpoint or run folder (repeatable)")
    pe.add_argument("--model", action="append", choices=BASELINES,
                    help="baseline name (repeatable)")
    _data_args(pe)
    pe.add_argument("--batch_size", type=POSITIVE, default=128)
    _device_arg(pe)
    pe.add_argument("--out", default="figures/errors_per_step.png", help="output PNG")
    _json_arg(pe, "the ADE per step of each model and class")
    pe.set_defaults(func=_Lazy("plot_errors"))


def _add_compare(sub: argparse._SubParsersAction) -> None:
    """``grip compare``: metrics, config differences and curves of runs."""
    cmp_ = sub.add_parser("compare", help="best val/test metrics, differing config keys and "
                          "validation curves of runs")
    cmp_.add_argument("runs", nargs="+", help="run folders (runs/NAME)")
    cmp_.add_argument("--out", help="folder for compare.md, compare.csv, val_curves.png")
    cmp_.add_argument("--through_epoch", type=int, metavar="N",
                      help="count epochs 0..N only (test figures kept where the run's best "
                      "checkpoint is within them)")
    _json_arg(cmp_, "the tables (metrics per run, differing keys, mean and std over seeds)")
    cmp_.set_defaults(func=_Lazy("compare"))


def _add_export(sub: argparse._SubParsersAction) -> None:
    """``grip export``: ONNX / torch.export / TorchScript files."""
    ex = sub.add_parser("export", help="ONNX / torch.export (.pt2) / TorchScript export "
                        "(dynamic scenes and agents), checked against PyTorch")
    _ckpt_arg(ex, required=True, help="checkpoint or run folder")
    ex.add_argument("--format", choices=["onnx", "pt2", "torchscript", "weights"],
                    required=True,
                    help="onnx: ONNX Runtime and other ONNX runtimes; pt2: torch.export "
                    "(torch.export.load, AOTInductor); torchscript: deprecated upstream "
                    "(torch.jit.trace), kept for LibTorch C++ apps that torch::jit::load it; "
                    "weights: a weights-only .ckpt (no training state) that --ckpt takes")
    ex.add_argument("--out", required=True, help="output file (.onnx / .pt2 / .ts / .ckpt)")
    _data_args(ex)
    _json_arg(ex, "the file's size and the check's largest difference")
    ex.set_defaults(func=_Lazy("export"))


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    """``grip sweep``: an Optuna search, or its report."""
    sw = sub.add_parser("sweep", help="Optuna hyper-parameter search (sweeps/*.yaml); "
                        "--report summarises a study")
    sw.add_argument("sweep", help="sweep file, e.g. sweeps/apolloscape_grip_pp.yaml")
    sw.add_argument("--storage", help="SQLAlchemy URL (default: sqlite file in runs/STUDY/); "
                    "postgresql://... lets many workers share one study")
    sw.add_argument("--study", help="study name (default: the file's)")
    sw.add_argument("--n_trials", type=POSITIVE, help="finished trials the study should reach "
                    "(default: the file's n_trials), counted over all workers")
    sw.add_argument("--timeout", type=_seconds, help="stop starting trials after this many s")
    sw.add_argument("--report", action="store_true", help="print best trial, importances, "
                    "per-choice summaries (no training)")
    sw.add_argument("--out", help="with --report: folder for the PNG plots")
    _json_arg(sw, "the study's trials and its best trial")
    sw.set_defaults(func=_Lazy("sweep"))


def _add_dashboard(sub: argparse._SubParsersAction) -> None:
    """``grip dashboard``: TensorBoard over the runs, optuna-dashboard over a study."""
    d = sub.add_parser("dashboard", help="TensorBoard over the runs folder and "
                       "optuna-dashboard over a sweep's study; prints their URLs")
    d.add_argument("--runs", default="runs", help="the runs folder (default: runs)")
    which = d.add_mutually_exclusive_group()
    which.add_argument("--sweep", help="a sweep file: its study's default storage")
    which.add_argument("--storage", help="an Optuna storage URL (sqlite:///..., "
                       "postgresql://...)")
    d.add_argument("--host", default="127.0.0.1", help="address to serve on (default: this "
                   "machine only)")
    d.add_argument("--tensorboard_port", type=POSITIVE, help="default: a free port")
    d.add_argument("--optuna_port", type=POSITIVE, help="default: a free port")
    d.add_argument("--once", action="store_true", help="stop once both answer (a check)")
    d.set_defaults(func=_Lazy("dashboard"))


def _add_ablation(sub: argparse._SubParsersAction) -> None:
    """``grip ablation``: the paper's ablation rows, trained and scored."""
    ab = sub.add_parser("ablation", help="train + score the paper's ablation rows B1..B13, "
                        "write ablation.md and a bar chart")
    ab.add_argument("--schedule", choices=["short", "full"], default="short",
                    help="short: 7 epochs per row (< 45 min on 2 CPU cores); full: 45")
    ab.add_argument("--rows", help="comma-separated subset, e.g. b01,b05,b13")
    ab.add_argument("--configs", default="configs/ablation",
                    help="folder of bNN_*.yaml overlays (each composed on --base)")
    ab.add_argument("--base", help="the config each overlay is composed on (default: "
                    "apolloscape_grip_pp.yaml in the folder above --configs)")
    ab.add_argument("--runs", default="runs", help="runs folder")
    ab.add_argument("--out", default="ablation", help="folder for ablation.md / ablation.png")
    ab.add_argument("--epochs", type=POSITIVE, help="override the schedule's epochs per row")
    ab.add_argument("--force", action="store_true", help="retrain rows that are already done")
    ab.add_argument("--seeds", default="0,1,2", help="seeds per row (mean ± std in the table)")
    ab.add_argument("--jobs", type=POSITIVE, default=1, help="trainings side by side (each on "
                    "cores // jobs threads)")
    _json_arg(ab, "the table (mean and std over the seeds per row)")
    ab.add_argument("fit_args", nargs=argparse.REMAINDER,
                    help="after --: extra grip fit options for every row")
    ab.set_defaults(func=_Lazy("ablation"))


def _evaluate_checked(parser: argparse.ArgumentParser, func,  # noqa: ANN001, ANN202
                      model_group: argparse._ArgumentGroup):
    """``evaluate`` takes either the three files or a model; say which is missing, and
    refuse a model-only option given with files (it would change nothing: a forecast
    file is scored as it is, so ``--device cuda`` there is a mistake, not a request)."""

    def run(args: argparse.Namespace) -> int:
        on_files = [args.pred, args.gt, args.objects]
        if any(on_files) and (args.ckpt or args.model):
            parser.error("give either --pred/--gt/--objects or --ckpt/--model, not both")
        if any(on_files) and not all(on_files):
            parser.error("evaluating files needs --pred, --gt and --objects")
        if any(on_files):
            given = [a.option_strings[0] for a in model_group._group_actions
                     if getattr(args, a.dest, a.default) != a.default]
            if given:
                parser.error(f"{', '.join(given)}: for scoring a model (--ckpt / --model); "
                             "--pred files are scored as they are")
        if not any(on_files) and not (args.ckpt or args.model):
            parser.error("give --pred/--gt/--objects, or --ckpt/--model with --data/--split")
        if args.fold and not args.folds:
            parser.error("--fold needs --folds K")
        if args.ckpt and args.model:
            parser.error("give either --ckpt (one, or several for an ensemble) or --model, "
                         "not both")
        return func(args)

    return run


def main(argv: Sequence[str] | None = None) -> int:
    """The ``grip`` command: its exit status. Ctrl-C ends it with one line and status 130
    (the shell's convention for SIGINT), not a traceback. Outputs are written through
    ``util.atomic``, whose temp file goes when the write is interrupted, so the earlier
    output stays as it was; a SIGTERM to a non-Lightning verb is turned into the same
    unwinding (status 143), where Python's default would kill it mid-write, temp file left."""
    die_with_parent()  # a child of --seeds / --folds / ablation / sweep: go when it goes
    try:
        return _main(argv)
    except BrokenPipeError:
        # the reader went away (`grip ... | head`): stop quietly, as `cat` does
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except OSError as e:
        if e.errno not in _ENVIRONMENT_ERRNOS:
            raise
        where = e.filename if e.filename is not None else "output"
        print(f"grip: error: {where}: {e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("grip: interrupted", file=sys.stderr)
        return 130
    except _Terminated:
        print("grip: terminated", file=sys.stderr)
        return 143


#: OSErrors that are the machine's state, not a bug: a full or read-only disk, a path the
#: user may not write, a missing or misshapen path. One line (the path and the reason).
_ENVIRONMENT_ERRNOS = frozenset(getattr(errno, n) for n in (
    "ENOSPC", "EDQUOT", "EACCES", "EPERM", "EROFS", "ENOTDIR", "EISDIR", "ENAMETOOLONG",
    "ELOOP", "ENOENT", "EEXIST", "EIO", "EFBIG", "EMFILE") if hasattr(errno, n))


class _Terminated(BaseException):
    """Raised by the SIGTERM handler: unwinds like Ctrl-C (``except Exception`` misses it)."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise _Terminated


def _run_verb(args: argparse.Namespace) -> int:
    """Run a parsed non-Lightning verb, unwinding on SIGTERM (main thread only; the earlier
    handler is put back after, for callers that run ``main`` in-process)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return int(args.func(args))
    before = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return int(args.func(args))
    finally:
        signal.signal(signal.SIGTERM, before)


#: the options of ``grip fit`` that make it several runs (``experiments.seeds``)
SEEDS_FLAGS = ("--seeds", "--folds", "--jobs")


def _fit_over_seeds(args: list[str]) -> int:
    """``grip fit ... --seeds S --folds K --jobs N [--json FILE]``: the runs, their summary,
    and with ``--json`` the summary as a JSON object (``commands.runs_figures``), written
    once every run has finished (a failed run: exit status 1, no file)."""
    from pathlib import Path

    from grip_lightning.experiments.seeds import (
        SeedsError,
        fit_over_seeds,
        run_section,
        split_seed_args,
        variants,
    )

    json_path, rest = None, []
    it = iter(args)
    for a in it:
        flag, eq, value = a.partition("=")
        if flag != "--json":
            rest.append(a)
            continue
        json_path = value if eq else next(it, None)
        if not json_path:
            raise SeedsError("--json: expected a file")
    if json_path and not any(a.split("=")[0] in SEEDS_FLAGS[:2] for a in rest):
        raise SeedsError("--json needs --seeds or --folds (it writes their summary; one "
                         "run's metrics are its metrics.csv)")
    seeds, folds, jobs, rest = split_seed_args(rest)
    from grip_lightning.cli.commands import check_json, runs_figures, write_json

    run = run_section(rest)
    folders = [Path(str(run["dir"])) / f"{run['name']}{suffix}"
               for suffix, _ in variants(seeds, folds)]
    check_json(json_path, None, apart_from=folders, owner="a run folder of this fit")
    status = fit_over_seeds(rest, seeds, jobs, folds)
    if status == 0 and json_path:
        from grip_lightning.experiments.compare import read_run

        write_json(json_path, {"seeds": seeds, "folds": folds,
                               **runs_figures([read_run(f) for f in folders])})
    return status


def _main(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    keep_freed_memory()  # fewer page faults per training / inference step (allocator.py)
    if argv and argv[0] in LIGHTNING_VERBS:
        if argv[0] == "fit" and any(a in ("-h", "--help") for a in argv[1:]):
            print(FIT_HELP, flush=True)
        argv = [argv[0], *lightning_ckpt_args(argv[1:])]  # before --seeds hands them on
        if argv[0] == "fit" and any(a.split("=")[0] in (*SEEDS_FLAGS, "--json")
                                    for a in argv):
            try:
                return _fit_over_seeds(argv[1:])
            except GripError as e:
                print(f"grip: error: {e}", file=sys.stderr)
                return 2
        from grip_lightning.train.cli import run_lightning_cli

        try:
            run_lightning_cli(argv)
        except GripError as e:  # raised inside the Trainer (a split file that is damaged)
            print(f"grip: error: {e}", file=sys.stderr)
            return 2
        return 0
    args = build_parser().parse_args(argv)
    try:
        return _run_verb(args)
    except (GripError, FileNotFoundError) as e:
        print(f"grip: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
