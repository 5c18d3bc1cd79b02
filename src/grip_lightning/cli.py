"""The ``grip`` command: one entry point for preparing, training, benchmarking and more.

``grip fit|validate|test|predict`` go to LightningCLI (configs/*.yaml); the other verbs are
plain argparse commands. Expected failures (bad input, missing folders) print one line and
exit with status 2; nothing else is caught, so real bugs keep their traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence

from data_prep import PrepareError
from grip_lightning.data.contract import ContractError

LIGHTNING_VERBS = ("fit", "validate", "test", "predict")


def _prepare(args: argparse.Namespace) -> int:
    from data_prep import apolloscape

    opts = apolloscape.Options(
        stride=args.stride, split=args.split, val_frac=args.val_frac, test_frac=args.test_frac,
        seed=args.seed,
    )
    m = apolloscape.prepare(
        args.raw, args.out, opts, url=args.url, progress=not args.quiet, force=args.force
    )
    folder = os.path.join(args.out, m["dataset"])
    if m["skipped"]:
        print(f"{folder}: up to date (same inputs and options), nothing rebuilt")
    else:
        print(f"{folder}: written in {m['seconds']:.2f} s")
    order = ["train", "val", "test", "submit"]
    for split, c in sorted(m["splits"].items(), key=lambda kv: order.index(kv[0])):
        size = m["files"][f"{split}.parquet"]["bytes"]
        print(
            f"  {split:<7} {c['scenes']:>6} scenes {c['agents']:>7} agents "
            f"{c['scored_agents']:>7} scored  max {c['max_agents_per_scene']:>3}/scene  "
            f"{size / 1e6:6.2f} MB"
        )
    return 0


def _bench(args: argparse.Namespace) -> int:
    from grip_lightning import bench

    results = bench.run(args.what, raw=args.raw, repeats=args.repeats, threads=args.threads)
    print(bench.format_table(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="grip",
        description="GRIP++ on PyTorch Lightning. Training verbs (fit, validate, test, predict) "
        "take LightningCLI options: `grip fit --help`.",
    )
    sub = p.add_subparsers(dest="command", required=True)

    prep = sub.add_parser("prepare", help="raw data -> Parquet scenes + manifest.json")
    prep_sub = prep.add_subparsers(dest="dataset", required=True)
    apo = prep_sub.add_parser("apolloscape", help="ApolloScape trajectory (2 Hz, 6 + 6 frames)")
    apo.add_argument("--raw", default="data/raw/apolloscape",
                     help="folder with prediction_train/ and prediction_test/ (downloaded when "
                     "missing)")
    apo.add_argument("--out", default="data/processed", help="output root (writes OUT/apolloscape)")
    apo.add_argument("--stride", type=int, default=1, help="frames between window starts")
    apo.add_argument("--split", choices=["by-file", "grip"], default="by-file",
                     help="by-file: whole recordings per split; grip: the authors' interleaved "
                     "every-5th-window split (leaks, for comparison only)")
    apo.add_argument("--val-frac", type=float, default=0.1)
    apo.add_argument("--test-frac", type=float, default=0.15)
    apo.add_argument("--seed", type=int, default=0)
    apo.add_argument("--url", default=os.environ.get("GRIP_APOLLO_URL"),
                     help="base URL of prediction_train.zip / prediction_test.zip "
                     "(default: ApolloScape's; env GRIP_APOLLO_URL)")
    apo.add_argument("--force", action="store_true", help="rebuild even if up to date")
    apo.add_argument("--quiet", action="store_true", help="no progress bar")
    apo.set_defaults(func=_prepare)

    bench = sub.add_parser("bench", help="speed benchmarks (prints a table)")
    bench.add_argument("what", nargs="*", default=["prepare", "train"],
                       help="parts to run: prepare, train (default: both)")
    bench.add_argument("--raw", default="../shared/data/apolloscape")
    bench.add_argument("--repeats", type=int, default=5)
    bench.add_argument("--threads", type=int, default=2)
    bench.add_argument("--json", help="also write the results as JSON here")
    bench.set_defaults(func=_bench)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in LIGHTNING_VERBS:
        from grip_lightning.lightning_cli import run_lightning_cli

        run_lightning_cli(argv)
        return 0
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (PrepareError, ContractError) as e:
        print(f"grip: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
