"""Optuna sweeps: a search space over any config key, each trial an ordinary ``grip fit`` run.

A sweep file (``sweeps/*.yaml``) names the base config, the objective, the sampler/pruner,
the budget and the space; everything is checked before the first trial. Trials write their
own run folder under ``runs/<study>/trial_NNNN`` (resolved config, CSV + wandb logs grouped
by study), so ``grip compare`` and dashboards line them up. Storage is any SQLAlchemy URL:
by default an SQLite file in the study's folder; PostgreSQL lets many workers on many
machines share one study.

Robustness: a trial that raises is recorded as FAIL and the study goes on; a worker killed
mid-trial leaves a RUNNING trial that the next worker on the same host marks FAIL at once
(its process is gone), and that any worker marks FAIL after the heartbeat grace period.
"""

from __future__ import annotations

import inspect
import json
import logging
import math
import os
import socket
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from grip_lightning.experiments.compare import flatten
from grip_lightning.train.seeds import FOLD_FLAGS, SEED_FLAGS, variant
from grip_lightning.util.errors import GripError

#: every key a sweep file may hold, and those of its ``objective`` section
TOP_KEYS = ("study", "base_config", "objective", "sampler", "pruner", "epochs", "n_trials",
            "space", "fit_args", "runs_dir", "heartbeat_s", "seeds", "folds")
OBJECTIVE_KEYS = ("metric", "direction")
SAMPLERS = ("tpe", "random", "grid")
PRUNERS = ("median", "threshold", "none")
TYPES = ("float", "int", "categorical")
SECTION_CLASSES = {
    "data": "grip_lightning.data.datamodule.ScenesDataModule",
    "model": "grip_lightning.train.module.GripModule",
    "trainer": "lightning.pytorch.Trainer",
}


class SweepError(GripError):
    """A bad sweep file or storage: one line, ``file:line: what was expected``."""


class SweepFailed(Exception):
    """Every trial a worker ran failed: the sweep measured nothing (exit status 1)."""


@dataclass
class Param:
    path: str  # dotted config key, e.g. data.d_close
    type: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    choices: list[Any] | None = None


@dataclass
class SweepSpec:
    file: Path
    study: str
    base_config: Path
    metric: str
    direction: str
    epochs: int
    n_trials: int
    sampler: dict[str, Any]
    pruner: dict[str, Any]
    params: list[Param]
    fit_args: list[str] = field(default_factory=list)
    runs_dir: Path = Path("runs")
    heartbeat_s: int = 30
    seeds: list[int] | None = None  # each trial trained once per seed; objective: the mean
    folds: int = 0  # each trial trained once per validation fold (and seed); the mean

    def repeats(self) -> list[tuple[int | None, int | None]]:
        """(fold, seed) of each run of one trial: every fold at every seed."""
        folds: list[int | None] = list(range(self.folds)) if self.folds else [None]
        seeds: list[int | None] = list(self.seeds) if self.seeds else [None]
        return [(f, s) for f in folds for s in seeds]

    @property
    def study_dir(self) -> Path:
        return self.runs_dir / self.study

    def default_storage(self) -> str:
        return f"sqlite:///{(self.study_dir / 'optuna.db').as_posix()}"


# -- reading and checking a sweep file --------------------------------------------------------
def _key_lines(text: str) -> dict[str, int]:
    """1-based line of every mapping key, by dotted path (``space.data.d_close``)."""
    lines: dict[str, int] = {}

    def walk(node: yaml.Node, prefix: str) -> None:
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                path = f"{prefix}{k.value}"
                lines[path] = k.start_mark.line + 1
                walk(v, path + ".")

    try:
        root = yaml.compose(text)
    except yaml.YAMLError:
        return lines
    if root is not None:
        walk(root, "")
    return lines


def _signature_params(class_path: str) -> set[str]:
    import importlib

    module, _, name = class_path.rpartition(".")
    cls = getattr(importlib.import_module(module), name)
    return {n for n in inspect.signature(cls.__init__).parameters if n != "self"}


def _known(path: str, base: dict[str, Any]) -> bool:
    """A path exists in the base config or is a constructor argument of its section."""
    flat = flatten(base)
    if path in flat:
        return True
    head, _, rest = path.partition(".")
    if head == "model" and rest.startswith("net.init_args."):
        cp = flat.get("model.net.class_path")
        return bool(cp) and rest.split(".", 2)[2] in _signature_params(cp)
    if head in SECTION_CLASSES and rest and "." not in rest:
        return rest in _signature_params(SECTION_CLASSES[head])
    return False


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a sweep file; every problem is a one-line ``SweepError``."""
    path = Path(path)
    if not path.is_file():
        raise SweepError(f"{path}: sweep file not found")
    text = path.read_text()
    lines = _key_lines(text)
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark else str(path)
        raise SweepError(f"{where}: not valid YAML ({getattr(e, 'problem', e)})") from None

    def fail(key: str, msg: str) -> SweepError:
        line = lines.get(key)
        return SweepError(f"{path}:{line}: {msg}" if line else f"{path}: {msg}")

    if not isinstance(raw, dict):
        raise SweepError(f"{path}: expected a mapping with study, base_config, space, ...")
    _refuse_unknown(raw, TOP_KEYS, "", fail)
    if isinstance(raw.get("objective"), dict):
        _refuse_unknown(raw["objective"], OBJECTIVE_KEYS, "objective.", fail)
    for key in ("study", "base_config", "space"):
        if key not in raw:
            raise SweepError(f"{path}: missing required key {key!r}")
    base_path = Path(raw["base_config"])
    if not base_path.is_file():
        raise fail("base_config", f"base_config {str(base_path)!r} not found")
    base = yaml.safe_load(base_path.read_text()) or {}
    objective = raw.get("objective", {}) or {}
    direction = objective.get("direction", "minimize")
    if direction not in ("minimize", "maximize"):
        raise fail("objective.direction", f"direction must be minimize or maximize, got "
                   f"{direction!r}")
    metric = objective.get("metric", "val/wsade")
    if not str(metric).startswith("val/"):
        raise fail("objective.metric", f"metric must be a validation metric (val/...), got "
                   f"{metric!r}")
    sampler = dict(raw.get("sampler", {}) or {"name": "tpe"})
    seed = sampler.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise fail("sampler.seed", f"sampler seed must be a non-negative integer, got {seed!r}")
    if sampler.get("name", "tpe") not in SAMPLERS:
        raise fail("sampler.name", f"sampler must be one of {list(SAMPLERS)}, got "
                   f"{sampler.get('name')!r}")
    pruner = dict(raw.get("pruner", {}) or {"name": "median"})
    if pruner.get("name", "median") not in PRUNERS:
        raise fail("pruner.name", f"pruner must be one of {list(PRUNERS)}, got "
                   f"{pruner.get('name')!r}")
    for key in ("epochs", "n_trials"):
        v = raw.get(key, 1)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise fail(key, f"{key} must be a positive integer, got {v!r}")
    space = raw["space"]
    if not isinstance(space, dict) or not space:
        raise fail("space", "space must map config keys to ranges (at least one)")
    flat_space = {}
    for k, v in space.items():  # nested (data: {d_close: ...}) or dotted keys
        if isinstance(v, dict) and "type" not in v:
            flat_space.update(_nested_params(k, v))
        else:
            flat_space[k] = v
    params = [_param(name, spec, base, lambda m, n=name: fail(f"space.{n}", m))
              for name, spec in flat_space.items()]
    if sampler.get("name") == "grid" and any(p.type != "categorical" for p in params):
        raise fail("sampler.name", "the grid sampler needs categorical parameters only")
    fit_args = raw.get("fit_args", []) or []
    if not isinstance(fit_args, list) or not all(isinstance(a, str) for a in fit_args):
        raise fail("fit_args", "fit_args must be a list of strings (grip fit options)")
    study = str(raw["study"])
    if not study.replace("-", "").replace("_", "").replace(".", "").isalnum():
        raise fail("study", f"study {study!r}: use letters, digits, . _ -")
    seeds = raw.get("seeds")
    for flag in SEED_FLAGS if seeds else ():
        if any(a == flag or a.startswith(flag + "=") for a in fit_args):
            raise fail("fit_args", f"{flag} is set per run by seeds; leave it out of fit_args")
    if seeds is not None and (
            not isinstance(seeds, list) or not seeds or len(set(seeds)) != len(seeds)
            or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in seeds)):
        raise fail("seeds", f"seeds must be a list of distinct integers >= 0, got {seeds!r}")
    folds = raw.get("folds", 0)
    if not isinstance(folds, int) or isinstance(folds, bool) or folds == 1 or folds < 0:
        raise fail("folds", f"folds must be an integer >= 2 (or 0: none), got {folds!r}")
    for flag in FOLD_FLAGS if folds else ():
        if any(a == flag or a.startswith(flag + "=") for a in fit_args):
            raise fail("fit_args", f"{flag} is set per run by folds; leave it out of fit_args")
        if flag[2:] in {p.path for p in params}:
            raise fail(f"space.{flag[2:]}", f"{flag[2:]} is set per run by folds; it cannot "
                       "also be searched")
    return SweepSpec(
        file=path, study=study, base_config=base_path, metric=str(metric), direction=direction,
        epochs=int(raw.get("epochs", 1)), n_trials=int(raw.get("n_trials", 1)),
        sampler=sampler, pruner=pruner, params=params, fit_args=list(fit_args),
        runs_dir=Path(raw.get("runs_dir", "runs")),
        heartbeat_s=int(raw.get("heartbeat_s", 30)), seeds=seeds, folds=folds,
    )


def _refuse_unknown(section: dict[str, Any], known: tuple[str, ...], prefix: str,
                    fail: Any) -> None:
    """A misspelt key (``epoch: 3``) would silently leave its setting at the default."""
    import difflib

    for key in section:
        if key not in known:
            near = difflib.get_close_matches(str(key), known, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise fail(f"{prefix}{key}", f"unknown key {prefix}{key!r} (expected one of "
                       f"{', '.join(known)}){hint}")


def check_fit_args(spec: SweepSpec) -> None:
    """Parse one trial's ``grip fit`` command line (the first value of each parameter) with
    the real parser before any trial runs: a bad flag in ``fit_args`` would otherwise fail
    every trial, one by one."""
    import contextlib
    import io

    from grip_lightning.train import cli as train_cli

    class Parsed(Exception):
        pass

    class ParseOnly(train_cli.GripCLI):
        def parse_arguments(self, parser: Any, args: Any) -> None:
            super().parse_arguments(parser, args)
            raise Parsed

    first = {p.path: p.choices[0] if p.type == "categorical" else p.low for p in spec.params}
    argv = trial_argv(spec, spec.study, 0, first, "", *spec.repeats()[0][::-1])
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            train_cli.run_lightning_cli(argv, cli_class=ParseOnly)
    except Parsed:
        return
    except SystemExit:
        lines = [x.strip() for x in err.getvalue().splitlines() if x.strip()]
        said = [x.split("error:", 1)[1].strip() for x in lines if "error:" in x] or lines[-1:]
        line = _key_lines(spec.file.read_text()).get("fit_args")
        where = f"{spec.file}:{line}" if line else str(spec.file)
        # the parser's own message was captured (stderr redirected): it goes into this line
        raise SweepError(f"{where}: grip fit refuses a trial's options (fit_args or space): "
                         f"{said[-1] if said else 'no message'}") from None


def _nested_params(prefix: str, d: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and "type" not in v:
            out.update(_nested_params(f"{prefix}.{k}", v))
        else:
            out[f"{prefix}.{k}"] = v
    return out


def _param(name: str, spec: Any, base: dict[str, Any], fail: Any) -> Param:
    if not _known(name, base):
        raise fail(f"unknown parameter {name!r} (not in the base config nor an argument of "
                   "its section)")
    if not isinstance(spec, dict) or spec.get("type") not in TYPES:
        raise fail(f"{name}: expected type: float|int|categorical with low/high or choices")
    kind = spec["type"]
    current = flatten(base).get(name)
    if kind == "categorical":
        choices = spec.get("choices")
        if not isinstance(choices, list) or not choices:
            raise fail(f"{name}: empty choices (expected a non-empty list)")
        if isinstance(current, (int, float)) and not isinstance(current, bool):
            bad = [c for c in choices
                   if not isinstance(c, (int, float)) or isinstance(c, bool)]
            if bad:
                raise fail(f"{name}: choice {bad[0]!r} is not a number like the base value "
                           f"{current!r}")
        return Param(name, kind, choices=choices)
    low, high = spec.get("low"), spec.get("high")
    nums = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (low, high))
    if not nums:
        raise fail(f"{name}: low and high must be numbers, got {low!r}, {high!r}")
    if isinstance(current, (str, bool)):
        raise fail(f"{name}: a {kind} range for a {type(current).__name__} setting "
                   f"({current!r}); use type: categorical")
    if kind == "int" and not (float(low).is_integer() and float(high).is_integer()):
        raise fail(f"{name}: int range needs integer bounds, got {low!r}, {high!r}")
    if not low < high:
        raise fail(f"{name}: empty range: low {low!r} must be below high {high!r}")
    log = bool(spec.get("log", False))
    if log and low <= 0:
        raise fail(f"{name}: a log range needs low > 0, got {low!r}")
    return Param(name, kind, float(low) if kind == "float" else int(low),
                 float(high) if kind == "float" else int(high), log, spec.get("step"))


# -- storage and the study -------------------------------------------------------------------
def make_storage(url: str, heartbeat_s: int = 30) -> Any:
    import optuna

    kwargs: dict[str, Any] = {}
    if url.startswith("sqlite:///"):
        Path(url[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)
        kwargs["engine_kwargs"] = {"connect_args": {"timeout": 60}}
    from sqlalchemy.exc import IntegrityError, OperationalError, ProgrammingError

    for attempt in range(6):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # heartbeats are "experimental" in optuna
                return optuna.storages.RDBStorage(
                    url, heartbeat_interval=heartbeat_s, grace_period=4 * heartbeat_s, **kwargs
                )
        except (IntegrityError, ProgrammingError, OperationalError) as e:
            # two workers creating the schema at once (PostgreSQL: a unique violation;
            # SQLite: "table ... already exists"): the loser retries and finds it
            if isinstance(e, OperationalError) and "already exists" not in str(e):
                raise _storage_error(url, e) from e  # e.g. server down
            if attempt == 5:
                raise
            time.sleep(0.2 * (attempt + 1))
        except Exception as e:  # bad URL, missing driver: one line
            raise _storage_error(url, e) from e
    raise AssertionError("unreachable")


def _storage_error(url: str, e: Exception) -> SweepError:
    msg = str(e).splitlines()[0] if str(e) else ""
    return SweepError(f"storage {url!r}: {type(e).__name__}: {msg}")


def _trial_seeded(cls: type, seed: int) -> type:
    """``cls`` with its random state reseeded from (seed, trial number) before each trial.

    One seeded RNG per process would make parallel workers draw the same values for their
    first trials; seeding by trial number keeps workers apart and a study reproducible.
    """
    from optuna.samplers._lazy_random_state import LazyRandomState

    class TrialSeeded(cls):  # type: ignore[misc, valid-type]
        def before_trial(self, study: Any, trial: Any) -> None:
            for obj in (self, getattr(self, "_random_sampler", None)):
                if obj is not None and hasattr(obj, "_rng"):
                    obj._rng = LazyRandomState((seed * 1_000_003 + trial.number) % 2**32)
            super().before_trial(study, trial)

    TrialSeeded.__name__ = cls.__name__
    return TrialSeeded


def _sampler(spec: SweepSpec) -> Any:
    import optuna

    name, seed = spec.sampler.get("name", "tpe"), int(spec.sampler.get("seed", 0))
    if name == "grid":
        return optuna.samplers.GridSampler({p.path: p.choices for p in spec.params}, seed=seed)
    if name == "random":
        return _trial_seeded(optuna.samplers.RandomSampler, seed)(seed=seed)
    return _trial_seeded(optuna.samplers.TPESampler, seed)(
        seed=seed, n_startup_trials=int(spec.sampler.get("n_startup_trials", 5))
    )


def _pruner(spec: SweepSpec) -> Any:
    import optuna

    p = spec.pruner
    name = p.get("name", "median")
    if name == "none":
        return optuna.pruners.NopPruner()
    if name == "threshold":
        return optuna.pruners.ThresholdPruner(lower=p.get("lower"), upper=p.get("upper"))
    return optuna.pruners.MedianPruner(
        n_startup_trials=int(p.get("n_startup_trials", 3)),
        n_warmup_steps=int(p.get("n_warmup_steps", 1)),
    )


def open_study(spec: SweepSpec, storage: str | None = None, name: str | None = None,
               create: bool = True) -> Any:
    import optuna

    url = storage or spec.default_storage()
    st = make_storage(url, spec.heartbeat_s)
    study_name = name or spec.study
    if create:
        return optuna.create_study(study_name=study_name, storage=st, sampler=_sampler(spec),
                                   pruner=_pruner(spec), direction=spec.direction,
                                   load_if_exists=True)
    try:
        return optuna.load_study(study_name=study_name, storage=st, sampler=_sampler(spec),
                                 pruner=_pruner(spec))
    except KeyError:
        raise SweepError(f"storage {url!r}: no study named {study_name!r}") from None


def fail_dead_trials(study: Any) -> list[int]:
    """Mark RUNNING trials whose worker (this host, gone pid) died as FAIL; their numbers."""
    from optuna.trial import TrialState

    from grip_lightning.util.processes import pid_alive

    host = socket.gethostname()
    failed = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        pid = t.user_attrs.get("pid")  # None: its worker is between two set_user_attr
        if t.user_attrs.get("host") == host and pid is not None and not pid_alive(int(pid)):
            study._storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL)
            failed.append(t.number)
    return failed


# -- trials ----------------------------------------------------------------------------------
def suggest(trial: Any, p: Param) -> Any:
    if p.type == "categorical":
        return trial.suggest_categorical(p.path, p.choices)
    if p.type == "int":
        return trial.suggest_int(p.path, int(p.low), int(p.high), log=p.log,
                                 step=int(p.step or 1))
    return trial.suggest_float(p.path, float(p.low), float(p.high), log=p.log, step=p.step)


def trial_argv(spec: SweepSpec, study_name: str, number: int, params: dict[str, Any],
               storage: str, seed: int | None = None, fold: int | None = None) -> list[str]:
    """The ``grip fit`` command line of one trial (an ordinary run); with ``seed``, the
    trial's run at that seed (``trial_NNNN_seedS``, all three seeds set); with ``fold``, on
    that validation fold of ``spec.folds`` (``trial_NNNN_foldF[_seedS]``)."""
    argv = ["fit", "--config", str(spec.base_config)]
    for k, v in params.items():  # JSON for non-strings: null/true/false reach jsonargparse
        argv.append(f"--{k}={v if isinstance(v, str) else json.dumps(v)}")
    suffix, flags = variant(fold, seed, spec.folds)
    name = f"trial_{number:04d}{suffix}"
    return [*argv, *flags, "--trainer.max_epochs", str(spec.epochs),
            "--run.dir", str(spec.runs_dir / study_name), "--run.name", name,
            "--run.wandb_group", study_name, "--run.test_after_fit", "false",
            "--run.overwrite", "true", "--trainer.enable_progress_bar", "false",
            "--trainer.enable_model_summary", "false", *spec.fit_args]


def _tracker(metric: str, tag: str = "") -> Any:
    """A Lightning callback recording ``metric`` after each validation epoch (``.values``)
    and printing it (with ``tag``): the trials' own progress bars are off."""
    from lightning.pytorch.callbacks import Callback

    class Track(Callback):
        def __init__(self) -> None:
            self.values: list[float] = []
            self.t0 = time.perf_counter()

        def on_validation_end(self, trainer: Any, pl_module: Any) -> None:
            if not trainer.sanity_checking and metric in trainer.callback_metrics:
                self.values.append(float(trainer.callback_metrics[metric]))
                print(f"  {tag}epoch {trainer.current_epoch + 1}/{trainer.max_epochs} "
                      f"{metric} {self.values[-1]:.4f} "
                      f"({time.perf_counter() - self.t0:.0f} s)", flush=True)

    return Track()


def _objective(spec: SweepSpec, study_name: str, storage: str, total: int) -> Any:
    import optuna
    from optuna_integration import PyTorchLightningPruningCallback

    from grip_lightning.train.cli import run_lightning_cli

    def objective(trial: Any) -> float:
        params = {p.path: suggest(trial, p) for p in spec.params}
        first = variant(*spec.repeats()[0], spec.folds)[0]
        run_dir = spec.runs_dir / study_name / f"trial_{trial.number:04d}{first}"
        trial.set_user_attr("host", socket.gethostname())
        trial.set_user_attr("pid", os.getpid())
        trial.set_user_attr("run_dir", str(run_dir))
        shown = " ".join(f"{k.rsplit('.', 1)[-1]}={_fmt(v)}" for k, v in params.items())
        print(f"trial {trial.number} ({counted(trial.study) + 1} of {total}): {shown}; run "
              f"{run_dir}", flush=True)
        repeats = spec.repeats()
        bests = []
        for i, (fold, seed) in enumerate(repeats):
            # the pruner sees the first run's curve only (one value per epoch and trial)
            bests.append(fit_one(trial, params, seed, fold, prune=i == 0))
        if len(repeats) > 1:
            # keyed by seed ("0") or fold and seed ("f1s0"); the report's ± reads the values
            keys = [str(s) if f is None else f"f{f}" if s is None else f"f{f}s{s}"
                    for f, s in repeats]
            trial.set_user_attr("seed_values", dict(zip(keys, bests, strict=True)))
            mean = sum(bests) / len(bests)
            std = math.sqrt(sum((b - mean) ** 2 for b in bests) / max(len(bests) - 1, 1))
            print(f"  {spec.metric} over {_over(spec)}: {mean:.4f} ± {std:.4f}", flush=True)
            return mean
        return bests[0]

    def fit_one(trial: Any, params: dict[str, Any], seed: int | None, fold: int | None,
                prune: bool) -> float:
        at = variant(fold, seed, spec.folds)[0][1:].replace("_", " ")
        at = f"{at}: " if at else ""
        track = _tracker(spec.metric, at)
        callbacks = [PyTorchLightningPruningCallback(trial, spec.metric), track] if prune \
            else [track]
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                run_lightning_cli(trial_argv(spec, study_name, trial.number, params, storage,
                                             seed, fold), extra_callbacks=callbacks)
        except optuna.TrialPruned:
            print(f"  pruned after {len(track.values)} epochs ({_last(track.values)}, "
                  f"{time.perf_counter() - t0:.0f} s)", flush=True)
            raise
        except (Exception, SystemExit) as e:  # LightningCLI exits on a bad argument value
            said = getattr(e, "message", None) or f"{type(e).__name__}: {e}"
            print(f"  failed: {said.splitlines()[0] if said else type(e).__name__}", flush=True)
            trial.set_user_attr("error", said[:300])
            raise RuntimeError(f"trial {trial.number} failed: {e}") from None
        finally:
            _finish_wandb()  # else the next trial's logger would reuse this trial's wandb run
        finite = [v for v in track.values if math.isfinite(v)]
        if not finite:
            raise RuntimeError(f"trial {trial.number}: no finite {spec.metric} was logged")
        best = min(finite) if spec.direction == "minimize" else max(finite)
        print(f"  {at}{spec.metric} {best:.4f} ({len(track.values)} epochs, "
              f"{time.perf_counter() - t0:.0f} s)", flush=True)
        return best

    return objective


def _over(spec: SweepSpec) -> str:
    """What a trial's value is the mean over: ``seeds [0, 1]``, ``3 folds`` or both."""
    parts = ([f"{spec.folds} folds"] if spec.folds else []) + \
        ([f"seeds {spec.seeds}"] if spec.seeds else [])
    return " x ".join(parts)


def _seed_spread(trial: Any) -> str:
    """`` ± std`` over a trial's seeds (sweeps with ``seeds``), else empty."""
    vals = list((trial.user_attrs.get("seed_values") or {}).values())
    if len(vals) < 2:
        return ""
    mean = sum(vals) / len(vals)
    return f" ± {math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)):.4f}"


def _finish_wandb() -> None:
    wandb = sys.modules.get("wandb")
    if wandb is not None and getattr(wandb, "run", None) is not None:
        wandb.finish()


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _last(values: list[float]) -> str:
    return f"last {values[-1]:.4f}" if values else "no value"


def counted(study: Any) -> int:
    from optuna.trial import TrialState

    states = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)
    return len(study.get_trials(deepcopy=False, states=states))


def run_sweep(spec: SweepSpec, storage: str | None = None, study_name: str | None = None,
              n_trials: int | None = None, timeout: float | None = None) -> Any:
    """Run trials until the study holds ``n_trials`` finished ones (any worker's)."""
    import optuna
    from optuna.study import MaxTrialsCallback
    from optuna.trial import TrialState

    url = storage or spec.default_storage()
    name = study_name or spec.study
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # trials print their own lines
    import lightning.pytorch  # noqa: F401  (sets its loggers to INFO on import: quiet them after)

    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    logging.getLogger("lightning.fabric").setLevel(logging.WARNING)
    check_fit_args(spec)  # before the study exists: a refused option creates nothing
    study = open_study(spec, url, name)
    study.set_user_attr("sweep_file", str(spec.file))
    dead = fail_dead_trials(study)
    if dead:
        print(f"{name}: marked interrupted trials {dead} as failed", flush=True)
    total = n_trials or spec.n_trials
    done = counted(study)
    print(f"study {name} on {url}: {done}/{total} trials finished", flush=True)
    if done >= total:
        return study
    before = {t.number for t in study.get_trials(deepcopy=False)}
    states = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)
    study.optimize(
        _objective(spec, name, url, total), n_trials=None, timeout=timeout,
        catch=(Exception,), callbacks=[MaxTrialsCallback(total, states=states)],
        gc_after_trial=True,
    )
    mine = [t for t in study.get_trials(deepcopy=False) if t.number not in before
            and t.user_attrs.get("pid") == os.getpid()
            and t.user_attrs.get("host") == socket.gethostname()]
    if mine and all(t.state == TrialState.FAIL for t in mine):
        first = mine[0].user_attrs.get("error", "see the trial lines above")
        raise SweepFailed(f"study {name}: all {len(mine)} trials this worker ran failed; "
                          f"trial {mine[0].number}: {first}")
    return study


# -- report -----------------------------------------------------------------------------------
def report(spec: SweepSpec, storage: str | None = None, study_name: str | None = None,
           out: str | Path | None = None) -> str:
    """Best trial, per-state counts, importances, per-choice summaries; PNG plots in ``out``."""
    import optuna
    from optuna.trial import TrialState

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = open_study(spec, storage, study_name, create=False)
    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    lines = [f"study {study.study_name}: {len(trials)} trials (" + ", ".join(
        f"{s.name.lower()} {sum(t.state == s for t in trials)}"
        for s in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL, TrialState.RUNNING)
    ) + f"); objective {spec.metric} ({spec.direction})"]
    if not complete:
        lines.append("no completed trial yet")
        return "\n".join(lines)
    best = study.best_trial
    spread = _seed_spread(best)
    lines.append(f"best: trial {best.number}  {spec.metric} = {best.value:.4f}{spread}  "
                 f"({best.user_attrs.get('run_dir', '')})")
    for k, v in best.params.items():
        lines.append(f"  {k} = {_fmt(v)}")
    lines.append("")
    over = ([f"{spec.folds} folds"] if spec.folds else []) + \
        (["seeds " + ",".join(map(str, spec.seeds))] if spec.seeds else [])
    lines.append("trials (value = best epoch" + (", mean over " + " x ".join(over)
                                                 + " ± sample std" if over else "")
        + "; pruned/failed show their last reported value):")
    keys = [p.path for p in spec.params]
    short = [k.rsplit(".", 1)[-1] for k in keys]
    lines.append(f"  {'#':>3} {'state':<8} {'value':>8}{'':>10}  "
                 + "  ".join(f"{s:>10}" for s in short))
    for t in trials:
        v = t.value if t.value is not None else (
            list(t.intermediate_values.values())[-1] if t.intermediate_values else None)
        lines.append(f"  {t.number:>3} {t.state.name.lower():<8} "
                     f"{'-' if v is None else f'{v:.4f}':>8}{_seed_spread(t):>10}  "
                     + "  ".join(f"{_fmt(t.params.get(k, '-')):>10}" for k in keys))
    for p in spec.params:
        if p.type != "categorical":
            continue
        lines.append("")
        lines.append(f"{p.path}: completed trials per choice (mean / best {spec.metric})")
        for c in p.choices or []:
            vals = [t.value for t in complete if t.params.get(p.path) == c]
            if vals:
                best_v = min(vals) if spec.direction == "minimize" else max(vals)
                lines.append(f"  {_fmt(c):>8}: n={len(vals)}  mean {sum(vals) / len(vals):.4f}"
                             f"  best {best_v:.4f}")
            else:
                lines.append(f"  {_fmt(c):>8}: n=0")
    if len(complete) >= 2:
        try:
            imp = optuna.importance.get_param_importances(study)
            lines.append("")
            lines.append("parameter importances (fANOVA):")
            lines += [f"  {k}: {v:.3f}" for k, v in imp.items()]
        except (RuntimeError, ValueError) as e:
            lines.append(f"importances unavailable: {e}")
    if out:
        lines += ["", *_plots(study, Path(out))]
    return "\n".join(lines)


def _plots(study: Any, out: Path) -> list[str]:
    """Optuna's plots as PNGs. Optuna draws them with pyplot (it takes no Figure), so pyplot
    is imported here, but the backend is left as the caller has it (a notebook keeps its
    own; a headless shell gets matplotlib's Agg fallback) and every figure is closed."""
    import matplotlib.pyplot as plt
    import optuna.visualization.matplotlib as vis

    from grip_lightning.util.atomic import atomic_write

    out.mkdir(parents=True, exist_ok=True)
    written = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # optuna's matplotlib plots are "experimental"
        for name, fn in (("optimization_history", vis.plot_optimization_history),
                         ("parallel_coordinate", vis.plot_parallel_coordinate),
                         ("slice", vis.plot_slice),
                         ("param_importances", vis.plot_param_importances),
                         ("intermediate_values", vis.plot_intermediate_values)):
            try:
                ax = fn(study)
            except (ValueError, RuntimeError) as e:
                written.append(f"skipped {name}: {e}")
                continue
            first = ax.flat[0] if hasattr(ax, "flat") else ax
            fig = first.figure
            fig.set_size_inches(max(fig.get_size_inches()[0], 9), 5)
            fig.tight_layout()
            path = out / f"{name}.png"
            atomic_write(path, lambda tmp, f=fig: f.savefig(tmp, dpi=100, format="png"))
            plt.close(fig)
            written.append(f"wrote {path}")
    return written


def main_entry(args: Any) -> int:
    """``grip sweep`` (called from the CLI)."""
    try:
        spec = load_spec(args.sweep)
        if args.report:
            print(report(spec, args.storage, args.study, args.out))
        else:
            run_sweep(spec, args.storage, args.study, args.n_trials, args.timeout)
            print(report(spec, args.storage, args.study, None).split("\n\n")[0])
    except SweepError as e:
        print(f"grip: error: {e}", file=sys.stderr)
        return 2
    except SweepFailed as e:
        print(f"grip: error: {e}", file=sys.stderr)
        return 1
    return 0
