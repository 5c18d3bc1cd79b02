"""``grip fit ... --seeds 0,1,2 [--folds K] [--jobs N]``: one config over seeds and folds.

Each seed is an ordinary run (``<run.name>_seed<S>``: its own folder, checkpoints and wandb
id, grouped under ``run.name`` on the dashboard), trained in its own ``grip fit`` process
with ``seed_everything``, ``model.seed`` and ``data.seed`` all set to S. With ``--jobs N``
N seeds train side by side, each on cores // N threads (on a small CPU two 1-thread runs
finish sooner than one 2-thread run after the other). At the end the runs' best validation
and test figures are printed as mean ± std, as ``grip compare`` groups them.

``--folds K`` trains one run per validation fold of the recordings (``data.folds`` K,
``data.fold`` F: see ``grip_lightning.data.folds``), ``<run.name>_fold<F>``; with
``--seeds`` too, every fold at every seed (``<run.name>_fold<F>_seed<S>``). The mean ± std
over folds then also measures how much a figure depends on which recordings validate.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from grip_lightning.experiments.progress import latest_epoch
from grip_lightning.util.errors import GripError
from grip_lightning.util.processes import child_env, stop_children

SEED_FLAGS = ("--seed_everything", "--model.seed", "--data.seed")
FOLD_FLAGS = ("--data.folds", "--data.fold")


class SeedsError(GripError, ValueError):
    """Bad ``--seeds`` / ``--folds`` / ``--jobs`` arguments (one line for users)."""


def _int_at_least(flag: str, value: str, low: int) -> int:
    try:
        n = int(value)
    except ValueError:
        n = low - 1
    if n < low:
        raise SeedsError(f"{flag} {value!r}: expected an integer >= {low}")
    return n


def split_seed_args(argv: list[str]) -> tuple[list[int] | None, int, int, list[str]]:
    """(seeds or None, folds (0: none), jobs, the other arguments) of a ``grip fit`` line."""
    seeds: list[int] | None = None
    folds = 0
    jobs = 1
    rest: list[str] = []
    it = iter(range(len(argv)))
    for i in it:
        flag, eq, value = argv[i].partition("=")
        if flag not in ("--seeds", "--jobs", "--folds"):
            rest.append(argv[i])
            continue
        if not eq:
            if i + 1 >= len(argv):
                raise SeedsError(f"{flag}: expected a value")
            value = argv[i + 1]
            next(it, None)
        if flag == "--seeds":
            try:
                seeds = [int(s) for s in value.split(",") if s.strip()]
            except ValueError:
                raise SeedsError(f"--seeds {value!r}: expected integers, e.g. 0,1,2") from None
            if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
                raise SeedsError(f"--seeds {value!r}: expected distinct integers >= 0")
        elif flag == "--folds":
            folds = _int_at_least(flag, value, 2)
        else:
            jobs = _int_at_least(flag, value, 1)
    taken = (SEED_FLAGS if seeds is not None else ()) + (FOLD_FLAGS if folds else ())
    for flag in taken + ("--run.name_suffix",):
        if any(a == flag or a.startswith(flag + "=") for a in rest):
            by = "--seeds" if flag in SEED_FLAGS else "--folds" if flag in FOLD_FLAGS \
                else "--seeds / --folds"
            raise SeedsError(f"{flag} is set by {by} for each run; leave it out")
    if seeds is None and not folds:
        raise SeedsError("--jobs needs --seeds or --folds (e.g. --seeds 0,1,2 --jobs 2)")
    return seeds, folds, jobs, rest


#: keys whose values stay strings ("007"), as LightningCLI keeps them
_TEXT_KEYS = ("name", "dir", "name_suffix", "wandb_group", "wandb_project", "data_dir",
              "train_split", "val_split", "test_split")


def config_section(args: list[str], section: str, defaults: dict[str, Any]) -> dict[str, Any]:
    """The ``section`` settings a command line gives (its --config files in order, then
    ``--SECTION.*`` flags); ``defaults`` for what is not given."""
    out = dict(defaults)
    for i, arg in enumerate(args):
        flag, eq, value = arg.partition("=")
        if not eq and i + 1 < len(args):
            value = args[i + 1]
        if flag in ("--config", "-c"):
            try:
                cfg = yaml.safe_load(Path(value).read_text()) or {}
            except (OSError, yaml.YAMLError, UnicodeDecodeError):
                continue  # the fit itself reports an unreadable config
            if isinstance(cfg, dict) and isinstance(cfg.get(section), dict):
                part = cfg[section]
                inner = part.get("init_args")
                out.update(inner if isinstance(inner, dict) else part)
        elif flag.startswith(f"--{section}."):
            key = flag[len(f"--{section}."):]
            out[key] = value if key in _TEXT_KEYS or not value else yaml.safe_load(value)
    return out


def run_section(args: list[str]) -> dict[str, Any]:
    """The ``run`` settings a command line gives; defaults of ``RunOptions``."""
    from grip_lightning.train.cli import RunOptions

    return config_section(args, "run", dict(vars(RunOptions())))


def check_fold_count(args: list[str], folds: int) -> None:
    """Refuse ``--folds K`` before any run starts when the data has fewer recordings to cut
    (each run would otherwise start and fail in turn, for hours)."""
    import inspect

    from grip_lightning.data.datamodule import ScenesDataModule
    from grip_lightning.data.folds import check_folds

    defaults = {k: v.default for k, v in
                inspect.signature(ScenesDataModule.__init__).parameters.items()
                if v.default is not inspect.Parameter.empty}
    data = config_section(args, "data", defaults)
    pool = [*str(data["train_split"]).split("+"), *str(data["val_split"]).split("+")]
    try:
        check_folds(str(data["data_dir"]), pool, folds)
    except ValueError as e:
        raise SeedsError(f"--folds {folds}: {str(e).split(': ', 1)[-1]}") from None


def variant(fold: int | None, seed: int | None, folds: int) -> tuple[str, list[str]]:
    """(run-name suffix, the flags that make it) of one run: ``_foldF`` with ``data.fold``
    F of ``folds``, ``_seedS`` with every seed set to S, both, or neither (``grip fit``'s
    runs here, a sweep's trial runs)."""
    suffix, flags = "", []
    if fold is not None:
        suffix += f"_fold{fold}"
        flags += [f"--data.folds={folds}", f"--data.fold={fold}"]
    if seed is not None:
        suffix += f"_seed{seed}"
        flags += [f"{flag}={seed}" for flag in SEED_FLAGS]
    return suffix, flags


def variants(seeds: list[int] | None, folds: int) -> list[tuple[str, list[str]]]:
    """:func:`variant` of each run: each fold at each seed."""
    fold_ids: list[int | None] = list(range(folds)) if folds else [None]
    seed_ids: list[int | None] = list(seeds) if seeds is not None else [None]
    return [variant(f, s, folds) for f in fold_ids for s in seed_ids]


def fit_over_seeds(argv: list[str], seeds: list[int] | None, jobs: int, folds: int = 0) -> int:
    """Train ``argv`` (a ``grip fit`` command line without the verb) once per seed and
    fold (:func:`variants`). A SIGTERM or Ctrl-C to this process stops the running runs
    with the same signal (each keeps its checkpoint, resumable), and each run also ends if
    this process is killed outright (``util.processes.die_with_parent``)."""
    run = run_section(argv)
    name, root = str(run["name"]), Path(str(run["dir"]))
    group = [] if any(a.startswith("--run.wandb_group") for a in argv) or run.get(
        "wandb_group") else [f"--run.wandb_group={name}"]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    threads = max(1, (cores or 1) // jobs)
    env = {**os.environ}
    if jobs > 1:
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    if folds:
        check_fold_count(argv, folds)
    root.mkdir(parents=True, exist_ok=True)
    todo = variants(seeds, folds)
    batch = _Batch(argv, list(todo), jobs, child_env(env), root, name, group)
    what = " and ".join(
        ([f"seeds {','.join(map(str, seeds))}"] if seeds is not None else [])
        + ([f"{folds} folds"] if folds else []))
    print(f"grip fit over {what}: runs {root}/{name}{_pattern(seeds, folds)}, "
          f"{jobs} at a time" + (f", {threads} thread(s) each" if jobs > 1 else ""))
    try:
        with signals_as_exceptions():
            batch.run()
    except _Stopped as stop:
        names = ", ".join(name + r.suffix for r in batch.running)
        stop_children([r.proc for r in batch.running], stop.signum)
        print(f"grip: {stop.what}: stopped {names or 'no running run'} (resume a run with "
              "its --run.name and --ckpt_path last)", file=sys.stderr, flush=True)
        return 128 + stop.signum
    failed = batch.failed
    done = [suffix for suffix, _ in todo if suffix not in failed]
    status = 0
    if done:
        from grip_lightning.experiments.compare import CompareError, read_run, seed_summary

        try:
            runs = [read_run(root / f"{name}{suffix}") for suffix in done]
            print(seed_summary(runs))
        except CompareError as e:
            print(f"grip: error: {e}", file=sys.stderr)
            status = 2
    if failed:
        print(f"grip: error: runs {', '.join(name + f for f in failed)} failed"
              + ("" if jobs == 1 else f" (their logs: {root}/<run>.log)"),
              file=sys.stderr)
        return 1
    return status


@dataclass
class _Running:
    suffix: str
    proc: subprocess.Popen
    out: Any
    t0: float
    seen: tuple[int, float] | None = None  # the last validation epoch reported


@dataclass
class _Batch:
    """The runs of one ``grip fit --seeds/--folds``: started ``jobs`` at a time;
    ``running`` and ``failed`` stay current, so a signal can stop what runs."""

    argv: list[str]
    pending: list[tuple[str, list[str]]]
    jobs: int
    env: dict[str, str]
    root: Path
    name: str
    group: list[str]
    running: list[_Running] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)

    def start(self, suffix: str, flags: list[str]) -> None:
        cmd = [sys.executable, "-m", "grip_lightning.cli", "fit", *self.argv, *flags,
               f"--run.name_suffix={suffix}", *self.group]
        if self.jobs == 1:  # one at a time: its progress bar in this terminal
            out = None
        else:
            log = self.root / f"{self.name}{suffix}.log"
            out = open(log, "w")  # noqa: SIM115 - closed when the process ends
            print(f"  {suffix[1:]}: started, log {log}", flush=True)
        # its own session: a Ctrl-C in the terminal reaches this process alone, which
        # passes it on once (a second SIGINT would cut short the run's checkpointing)
        proc = subprocess.Popen(cmd, env=self.env, stdout=out, start_new_session=True,
                                stderr=subprocess.STDOUT if out else None)
        self.running.append(_Running(suffix, proc, out, time.monotonic()))

    def report(self) -> None:
        """Runs side by side write to their logs: a line for each new validation epoch
        (from their metrics.csv), so the terminal shows they are alive and how they do."""
        for r in self.running:
            now = latest_epoch(self.root / f"{self.name}{r.suffix}")
            if now is not None and now != r.seen:
                r.seen = now
                print(f"  {r.suffix[1:]}: epoch {now[0] + 1}, val/wsade {now[1]:.4f} "
                      f"({(time.monotonic() - r.t0) / 60:.1f} min)", flush=True)

    def run(self, poll_s: float = 30.0) -> None:
        polled = time.monotonic()
        while self.pending or self.running:
            while self.pending and len(self.running) < self.jobs:
                self.start(*self.pending.pop(0))
            time.sleep(0.2)
            if self.jobs > 1 and time.monotonic() - polled >= poll_s:
                polled = time.monotonic()
                self.report()
            for r in list(self.running):
                if r.proc.poll() is None:
                    continue
                self.running.remove(r)
                if r.out is not None:
                    r.out.close()
                took = time.monotonic() - r.t0
                code = r.proc.returncode
                state = "done" if code == 0 else f"FAILED (exit {code})"
                print(f"  {r.suffix[1:]}: {state} in {took / 60:.1f} min", flush=True)
                if code != 0:
                    self.failed.append(r.suffix)


class _Stopped(BaseException):
    """SIGTERM or Ctrl-C reached the parent of the runs."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = int(signum)
        self.what = "interrupted" if signum == signal.SIGINT else "terminated"


@contextlib.contextmanager
def signals_as_exceptions() -> Iterator[None]:
    """SIGTERM and SIGINT raise :class:`_Stopped` here (main thread only), so the runs
    are stopped with the same signal instead of being left to train as orphans."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        raise _Stopped(signum)

    before = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, h in before.items():
            signal.signal(sig, h)


def _pattern(seeds: list[int] | None, folds: int) -> str:
    return ("_fold<F>" if folds else "") + ("_seed<S>" if seeds is not None else "")
