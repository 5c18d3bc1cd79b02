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

import functools
import inspect
import json
import logging
import math
import os
import re
import socket
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from grip_lightning.experiments.compare import flatten
from grip_lightning.experiments.seeds import FOLD_FLAGS, SEED_FLAGS, variant
from grip_lightning.util.errors import GripError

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
# The sweep file's schema as data: every key, what its value must be (a predicate and the
# words for it), its default. ``load_spec`` checks each section against its table, then the
# few rules that tie keys together (a range's bounds, flags set per run, ...). A refusal is
# one line: ``file:line: key: value: expected ...``.
def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an integer of 309+ digits: no float holds it
        return False


def _is_name(v: Any) -> bool:
    return (isinstance(v, str) or _is_int(v)) and bool(re.fullmatch(NAME, str(v))) \
        and str(v).strip(".") != ""


#: a study name (a folder under runs_dir, a wandb group): no path separators
NAME = r"[A-Za-z0-9._-]+"
NAME_WORDS = "a name of letters, digits, . _ - (a folder under runs_dir)"
SCALAR = "numbers, strings, true/false or null"
MAX_SEED = 2**32 - 1  # numpy's and Lightning's seeds


@dataclass(frozen=True)
class Field:
    """One key of a sweep-file section: ``test`` says whether a value is good, ``expected``
    says what a good one is; ``section`` (a table like this) makes it a nested mapping,
    whose missing keys take their defaults (a null section: all defaults)."""

    expected: str
    test: Any = None  # value -> bool
    default: Any = None
    required: bool = False
    section: dict[str, Field] | None = None


OBJECTIVE = {
    "metric": Field("a validation metric (val/...)", lambda v: isinstance(v, str)
                    and v.startswith("val/") and len(v) > 4, "val/wsade"),
    "direction": Field("minimize or maximize", lambda v: v in ("minimize", "maximize"),
                       "minimize"),
}
SAMPLER = {
    "name": Field(f"one of {', '.join(SAMPLERS)}", lambda v: v in SAMPLERS, "tpe"),
    "seed": Field(f"an integer from 0 to {MAX_SEED}", lambda v: _is_int(v)
                  and 0 <= v <= MAX_SEED, 0),
    "n_startup_trials": Field("an integer >= 0", lambda v: _is_int(v) and v >= 0, 5),
}
PRUNER = {
    "name": Field(f"one of {', '.join(PRUNERS)}", lambda v: v in PRUNERS, "median"),
    "n_startup_trials": Field("an integer >= 0", lambda v: _is_int(v) and v >= 0, 3),
    "n_warmup_steps": Field("an integer >= 0", lambda v: _is_int(v) and v >= 0, 1),
    "lower": Field("a finite number or null", lambda v: v is None or _is_num(v)),
    "upper": Field("a finite number or null", lambda v: v is None or _is_num(v)),
}
TOP = {
    "study": Field(NAME_WORDS, _is_name, required=True),
    "base_config": Field("a path to a YAML config file", lambda v: isinstance(v, str)
                         and v.strip() != "", required=True),
    "objective": Field("a mapping (metric, direction)", section=OBJECTIVE),
    "sampler": Field(f"a mapping (name: {'|'.join(SAMPLERS)}, seed, ...)", section=SAMPLER),
    "pruner": Field(f"a mapping (name: {'|'.join(PRUNERS)}, ...)", section=PRUNER),
    "epochs": Field("an integer >= 1", lambda v: _is_int(v) and v >= 1, 1),
    "n_trials": Field("an integer >= 1", lambda v: _is_int(v) and v >= 1, 1),
    "space": Field("a mapping of config keys to ranges (at least one)",
                   lambda v: isinstance(v, dict) and len(v) > 0, required=True),
    "fit_args": Field("a list of strings (grip fit options)", lambda v: v is None or (
        isinstance(v, list) and all(isinstance(a, str) for a in v)), []),
    "runs_dir": Field("a folder path", lambda v: isinstance(v, str) and v.strip() != "",
                      "runs"),
    "heartbeat_s": Field("an integer >= 1 (seconds)", lambda v: _is_int(v) and v >= 1, 30),
    "seeds": Field(f"a non-empty list of distinct integers from 0 to {MAX_SEED}",
                   lambda v: v is None or (isinstance(v, list) and len(v) > 0
                                           and all(_is_int(x) and 0 <= x <= MAX_SEED
                                                   for x in v)
                                           and len(set(v)) == len(v))),
    "folds": Field("an integer >= 2 (or 0: none)", lambda v: _is_int(v) and (v == 0 or v >= 2),
                   0),
}
#: the keys of one parameter of ``space``, by its type
RANGE = {
    "type": Field(f"one of {', '.join(TYPES)}", lambda v: v in TYPES, required=True),
    "low": Field("a finite number", _is_num, required=True),
    "high": Field("a finite number", _is_num, required=True),
    "log": Field("true or false", lambda v: isinstance(v, bool), False),
    "step": Field("a finite number > 0 or null", lambda v: v is None or (_is_num(v) and v > 0)),
}
PARAM = {
    "float": RANGE, "int": RANGE,
    "categorical": {
        "type": RANGE["type"],
        "choices": Field(f"a non-empty list of {SCALAR}", lambda v: isinstance(v, list)
                         and len(v) > 0 and all(c is None or isinstance(c, (bool, str))
                                                or _is_num(c) for c in v), required=True),
    },
}
#: every key a sweep file may hold, and those of its ``objective`` section
TOP_KEYS = tuple(TOP)
OBJECTIVE_KEYS = tuple(OBJECTIVE)


def _show(v: Any) -> str:
    """A value as the sweep file spells it (``.inf``, ``null``, ``[1, 2]``; strings quoted)."""
    if isinstance(v, str):
        text = repr(v)
    else:
        try:
            text = yaml.safe_dump(v, default_flow_style=True, width=10**6)
        except yaml.YAMLError:
            text = repr(v)
        text = text.removesuffix("\n").removesuffix("\n...").strip()
    return text if len(text) <= 200 else text[:197] + "..."  # a path stays whole


class _Where:
    """Turns a key's problem into the one-line ``SweepError`` (with the key's line)."""

    def __init__(self, path: Path, lines: dict[str, int]) -> None:
        self.path, self.lines = path, lines

    def line(self, key: str) -> int | None:
        while key:  # the key's own line, else its section's
            if key in self.lines:
                return self.lines[key]
            key = key.rpartition(".")[0]
        return None

    def __call__(self, key: str, value: Any, expected: str) -> SweepError:
        line = self.line(key)
        where = f"{self.path}:{line}" if line else str(self.path)
        shown = "missing" if value is _MISSING else _show(value)
        return SweepError(f"{where}: {key}: {shown}: {expected}")


_MISSING = object()


def _key_lines(text: str) -> dict[str, int]:
    """1-based line of every mapping key, by dotted path (``space.data.d_close``)."""
    return _compose(text)[0]


def _compose(text: str) -> tuple[dict[str, int], list[tuple[str, int, int]]]:
    """Every key's line, and the keys given twice in one mapping (path, line, first line):
    YAML would keep the last one silently."""
    lines: dict[str, int] = {}
    twice: list[tuple[str, int, int]] = []

    def walk(node: yaml.Node, prefix: str) -> None:
        if isinstance(node, yaml.MappingNode):
            seen: dict[str, int] = {}
            for k, v in node.value:
                if not isinstance(k, yaml.ScalarNode):
                    continue
                path, line = f"{prefix}{k.value}", k.start_mark.line + 1
                if path in seen and k.value != "<<":
                    twice.append((path, line, seen[path]))
                seen[path] = line
                lines.setdefault(path, line)
                walk(v, path + ".")

    try:
        root = yaml.compose(text)
    except yaml.YAMLError:
        return lines, twice
    if root is not None:
        walk(root, "")
    return lines, twice


def _section(raw: Any, fields: dict[str, Field], prefix: str, fail: _Where) -> dict[str, Any]:
    """``raw`` checked against ``fields``: unknown keys (with a "did you mean"), missing
    required ones, each value's type and range; the missing ones take their defaults."""
    import difflib

    raw = {} if raw is None else raw
    for key, value in raw.items():
        if key not in fields:
            near = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise fail(f"{prefix}{key}", value, f"unknown key (expected one of "
                       f"{', '.join(fields)}){hint}")
    out: dict[str, Any] = {}
    for key, f in fields.items():
        if key not in raw:
            if f.required:
                raise fail(f"{prefix}{key}", _MISSING, f"expected {f.expected}")
            out[key] = f.default if f.section is None else \
                _section(None, f.section, f"{prefix}{key}.", fail)
            continue
        value = raw[key]
        if f.section is not None:
            if value is not None and not isinstance(value, dict):
                raise fail(f"{prefix}{key}", value, f"expected {f.expected}")
            out[key] = _section(value, f.section, f"{prefix}{key}.", fail)
        elif not f.test(value):
            raise fail(f"{prefix}{key}", value, f"expected {f.expected}")
        else:
            out[key] = f.default if value is None else value
    return out


class _NotYaml(Exception):
    """A file that is no YAML text: ``problem`` (one line) and its 1-based ``line``."""

    def __init__(self, problem: str, line: int | None = None) -> None:
        super().__init__(problem)
        self.problem, self.line = problem, line


def _read_yaml(path: Path) -> tuple[str, Any]:
    """The text of ``path`` and its YAML, or ``_NotYaml`` saying why there is none."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise _NotYaml(f"cannot read it ({e.strerror or e})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise _NotYaml(f"not a UTF-8 text file (byte {data[e.start]:#04x} at offset "
                       f"{e.start})") from None
    try:
        return text, yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        said = getattr(e, "problem", None) or getattr(e, "context", None) or str(e)
        raise _NotYaml(f"not valid YAML ({str(said).splitlines()[0]})",
                       mark.line + 1 if mark else None) from None


def _signature_params(class_path: str) -> set[str]:
    import importlib

    module, _, name = class_path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as e:
        raise _Unknown(f"its class {class_path!r} cannot be imported ({type(e).__name__})") \
            from None
    return {n for n in inspect.signature(cls.__init__).parameters if n != "self"}


class _Unknown(Exception):
    """A parameter's section class that cannot be looked up (its message says why)."""


def _known(path: str, base: dict[str, Any]) -> bool:
    """A path exists in the base config or is a constructor argument of its section."""
    flat = flatten(base)
    if path in flat:
        return True
    head, _, rest = path.partition(".")
    if head == "model" and rest.startswith("net.init_args."):
        cp = flat.get("model.net.class_path")
        return isinstance(cp, str) and rest.split(".", 2)[2] in _signature_params(cp)
    if head in SECTION_CLASSES and rest and "." not in rest:
        return rest in _signature_params(SECTION_CLASSES[head])
    return False


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a sweep file; every problem is a one-line ``SweepError``
    (``file:line: key: value: expected ...``), raised before anything is written."""
    path = Path(path)
    if not path.is_file():
        raise SweepError(f"{path}: sweep file not found" if not path.exists() else
                         f"{path}: not a file (expected a YAML sweep file)")
    try:
        text, raw = _read_yaml(path)
    except _NotYaml as e:
        where = f"{path}:{e.line}" if e.line else str(path)
        raise SweepError(f"{where}: {e.problem}: expected a YAML sweep file") from None
    lines, twice = _compose(text)
    fail = _Where(path, lines)
    if twice:
        key, line, first = twice[0]
        raise SweepError(f"{path}:{line}: {key}: given twice (first at line {first}): "
                         "expected each key once")
    if not isinstance(raw, dict):
        raise SweepError(f"{path}: {'empty' if raw is None else _show(raw)}: expected a "
                         "mapping with study, base_config, space, ...")
    top = _section(raw, TOP, "", fail)
    base_path = Path(top["base_config"])
    if not base_path.is_file():
        raise fail("base_config", top["base_config"], "expected a path to a YAML config file "
                   "(not found)" if not base_path.exists() else "expected a file, not a folder")
    try:
        base = _read_yaml(base_path)[1] or {}
    except _NotYaml as e:
        at = f" at line {e.line}" if e.line else ""
        raise fail("base_config", top["base_config"], f"{e.problem}{at}: expected a YAML "
                   "config (data:, model:, trainer:)") from None
    if not isinstance(base, dict):
        raise fail("base_config", top["base_config"], f"holds {_show(base)}: expected a "
                   "YAML config mapping (data:, model:, trainer:)")
    sampler, pruner, fit_args = top["sampler"], top["pruner"], top["fit_args"]
    params = [_param(name, spec, base, fail) for name, spec in _flat_space(top["space"], fail)]
    if sampler["name"] == "grid":
        ranged = next((p for p in params if p.type != "categorical"), None)
        if ranged is not None:
            raise fail("sampler.name", "grid", f"expected categorical parameters only with "
                       f"the grid sampler ({ranged.path} is type: {ranged.type})")
    if pruner["name"] == "threshold":
        lo, hi = pruner["lower"], pruner["upper"]
        if lo is None and hi is None:
            raise fail("pruner.name", "threshold", "expected pruner.lower or pruner.upper "
                       "(the threshold pruner needs a bound)")
        if lo is not None and hi is not None and lo > hi:
            raise fail("pruner.upper", hi, f"expected a number >= pruner.lower ({_show(lo)})")
    searched = {p.path for p in params}
    for key, flags in (("seeds", SEED_FLAGS), ("folds", FOLD_FLAGS)):
        for flag in flags if top[key] else ():
            given = next((a for a in fit_args if a == flag or a.startswith(flag + "=")), None)
            if given is not None:
                raise fail("fit_args", given, f"{flag} is set per run by {key}; expected it "
                           "left out of fit_args")
            if key == "folds" and flag[2:] in searched:
                raise fail(f"space.{flag[2:]}", flag[2:], f"{flag[2:]} is set per run by "
                           "folds; it cannot also be searched")
    return SweepSpec(
        file=path, study=str(top["study"]), base_config=base_path,
        metric=top["objective"]["metric"], direction=top["objective"]["direction"],
        epochs=top["epochs"], n_trials=top["n_trials"], sampler=sampler, pruner=pruner,
        params=params, fit_args=list(fit_args), runs_dir=Path(top["runs_dir"]),
        heartbeat_s=top["heartbeat_s"], seeds=top["seeds"], folds=top["folds"],
    )


#: the keys of any parameter (a mapping holding only these is a parameter, not a section)
PARAM_KEYS = set(RANGE) | set(PARAM["categorical"])


def _is_param(v: Any) -> bool:
    return isinstance(v, dict) and ("type" in v or (
        bool(v) and all(k in PARAM_KEYS and not isinstance(x, dict) for k, x in v.items())))


def _flat_space(space: dict[str, Any], fail: _Where, prefix: str = "") -> list[tuple[str, Any]]:
    """(dotted config key, its parameter) of every parameter of ``space``, whose keys are
    dotted (``data.d_close: ...``) or nested (``data: {d_close: ...}``)."""
    out: list[tuple[str, Any]] = []
    for k, v in space.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and v and not _is_param(v):
            found = _flat_space(v, fail, name + ".")
        else:
            found = [(name, v)]
        for n, p in found:
            if any(n == m for m, _ in out):
                raise fail(f"space.{n}", p, "given twice (dotted and nested): expected each "
                           "parameter once")
            out.append((n, p))
    return out


def _param(name: str, spec: Any, base: dict[str, Any], fail: _Where) -> Param:
    """One parameter of ``space``, checked against its table and the base config."""
    key = f"space.{name}"
    try:
        known = _known(name, base)
    except _Unknown as e:
        raise fail(key, spec, f"expected a key of the base config; {e}") from None
    if not known:
        raise fail(key, spec, "unknown parameter (expected a key of the base config or an "
                   "argument of its section)")
    if not isinstance(spec, dict):
        raise fail(key, spec, "expected a mapping: type: float|int with low and high, or "
                   "type: categorical with choices")
    kind = spec.get("type", _MISSING)
    if kind not in TYPES:
        raise fail(f"{key}.type", kind, f"expected {RANGE['type'].expected}")
    p = _section(spec, PARAM[kind], f"{key}.", fail)
    current = flatten(base).get(name)
    if kind == "categorical":
        numeric = isinstance(current, (int, float)) and not isinstance(current, bool)
        bad = [c for c in p["choices"] if numeric and not _is_num(c)]
        if bad:
            raise fail(f"{key}.choices", bad[0], f"not a number: expected numbers, like the "
                       f"base config's value {_show(current)}")
        return Param(name, kind, choices=p["choices"])
    low, high, step, log = p["low"], p["high"], p["step"], p["log"]
    if isinstance(current, (str, bool)):
        raise fail(f"{key}.type", kind, f"a {kind} range for a {type(current).__name__} "
                   f"setting ({_show(current)}): expected type: categorical")
    for k in ("low", "high", "step") if kind == "int" else ():
        if p[k] is not None and not float(p[k]).is_integer():
            raise fail(f"{key}.{k}", p[k], "expected an integer (an int range)")
    if not low < high:
        raise fail(f"{key}.high", high, f"expected a number above low ({_show(low)}): the "
                   "range is empty")
    if log and low <= 0:
        raise fail(f"{key}.low", low, "expected a number > 0 (a log range)")
    if step is not None and log and not (kind == "int" and step == 1):
        raise fail(f"{key}.step", step, "expected no step with log: true (optuna samples a "
                   "log range without one)")
    if step is not None and step > high - low:
        raise fail(f"{key}.step", step, f"expected at most high - low ({high - low:.6g})")
    num = float if kind == "float" else int
    return Param(name, kind, num(low), num(high), log, None if step is None else num(step))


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


# -- storage and the study -------------------------------------------------------------------
def make_storage(url: str, heartbeat_s: int = 30) -> Any:
    import optuna

    kwargs: dict[str, Any] = {}
    db = _check_sqlite_path(url)
    if db is not None:
        db.parent.mkdir(parents=True, exist_ok=True)
    if url.startswith("sqlite:///"):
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


def sqlite_file(url: str) -> Path | None:
    """The file of an ``sqlite:///PATH`` storage URL; None for others and in-memory ones."""
    if not url.startswith("sqlite:///"):
        return None
    name = url[len("sqlite:///"):].split("?", 1)[0]
    return None if name in ("", ":memory:") else Path(name)


def _check_sqlite_path(url: str) -> Path | None:
    """The file of an SQLite storage, if it can be one (not a folder, no file in the way)."""
    from grip_lightning.deploy.paths import OutPathError, check_out_file

    db = sqlite_file(url)
    if db is not None:
        try:
            check_out_file(db)
        except OutPathError as e:
            raise SweepError(f"storage: {url!r}: expected an SQLite file path ({e})") from None
    return db


def _storage_error(url: str, e: Exception) -> SweepError:
    msg = str(e).splitlines()[0] if str(e) else ""
    return SweepError(f"storage: {url!r}: {type(e).__name__}: {msg}")


def _trial_seeded(make: Any, seed: int) -> Any:
    """A sampler that, before each trial, is ``make(seed=...)`` afresh, seeded from (seed,
    trial number); every other call goes to it (optuna's public ``BaseSampler`` API only).

    One seeded RNG per process would make parallel workers draw the same values for their
    first trials; seeding by trial number keeps workers apart and a study reproducible. A
    fresh TPE / random sampler holds nothing but its RNGs (the trials are the study's), so
    this is that sampler with its RNGs reseeded per trial.
    """
    import optuna

    class TrialSeeded(optuna.samplers.BaseSampler):
        def __init__(self) -> None:
            self.inner = make(seed=seed)

        def before_trial(self, study: Any, trial: Any) -> None:
            self.inner = make(seed=(seed * 1_000_003 + trial.number) % 2**32)
            self.inner.before_trial(study, trial)

        def infer_relative_search_space(self, study: Any, trial: Any) -> Any:
            return self.inner.infer_relative_search_space(study, trial)

        def sample_relative(self, study: Any, trial: Any, search_space: Any) -> Any:
            return self.inner.sample_relative(study, trial, search_space)

        def sample_independent(self, study: Any, trial: Any, name: str, dist: Any) -> Any:
            return self.inner.sample_independent(study, trial, name, dist)

        def after_trial(self, study: Any, trial: Any, state: Any, values: Any) -> None:
            self.inner.after_trial(study, trial, state, values)

        def reseed_rng(self) -> None:
            self.inner.reseed_rng()

    name = getattr(make, "func", make).__name__  # functools.partial: the sampler it builds
    TrialSeeded.__name__ = TrialSeeded.__qualname__ = name
    return TrialSeeded()


def _sampler(spec: SweepSpec) -> Any:
    import optuna

    name, seed = spec.sampler.get("name", "tpe"), int(spec.sampler.get("seed", 0))
    if name == "grid":
        return optuna.samplers.GridSampler({p.path: p.choices for p in spec.params}, seed=seed)
    if name == "random":
        return _trial_seeded(optuna.samplers.RandomSampler, seed)
    startup = int(spec.sampler.get("n_startup_trials", 5))
    return _trial_seeded(functools.partial(optuna.samplers.TPESampler,
                                           n_startup_trials=startup), seed)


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
    db = sqlite_file(url)
    if not create and db is not None and not db.is_file():  # an SQLite file is made on opening
        raise SweepError(f"storage: {url!r}: no such file: expected the storage of a study "
                         "that has run (grip sweep FILE [--storage URL])")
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
        names = optuna.get_all_study_names(storage=st)
        held = ", ".join(map(repr, names[:10])) if names else "no study"
        raise SweepError(f"storage: {url!r}: no study named {study_name!r} (it holds {held}; "
                         "--study picks one)") from None


def fail_dead_trials(study: Any) -> list[int]:
    """Mark RUNNING trials whose worker (this host, gone pid) died as FAIL; their numbers.
    ``study.tell`` by trial number: the public way to finish a trial another process began."""
    from optuna.trial import TrialState

    from grip_lightning.util.processes import pid_alive

    host = socket.gethostname()
    failed = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        pid = t.user_attrs.get("pid")  # None: its worker is between two set_user_attr
        if t.user_attrs.get("host") == host and pid is not None and not pid_alive(int(pid)):
            study.tell(t.number, state=TrialState.FAIL, skip_if_finished=True)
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


class _TrialFailed(Exception):
    """A trial's run failed; ``said``: why (the first line is what the trial prints)."""

    def __init__(self, said: str) -> None:
        super().__init__(said)
        self.said = said


def _objective(spec: SweepSpec, study_name: str, storage: str, total: int,
               ran: list[int] | None = None) -> Any:
    """The trial function; it appends each trial's number to ``ran`` (this worker's), and
    a trial that fails for any reason prints why (``failed: ...``) and records it."""
    import optuna
    from optuna_integration import PyTorchLightningPruningCallback

    from grip_lightning.train.cli import run_lightning_cli

    def objective(trial: Any) -> float:
        if ran is not None:
            ran.append(trial.number)
        try:
            trial.set_user_attr("host", socket.gethostname())
            trial.set_user_attr("pid", os.getpid())
            return run_trial(trial)
        except optuna.TrialPruned:
            raise
        except Exception as e:  # recorded as FAIL by optuna (catch=): say why here
            said = e.said if isinstance(e, _TrialFailed) else f"{type(e).__name__}: {e}"
            print(f"  failed: {said.splitlines()[0] if said.strip() else type(e).__name__}",
                  flush=True)
            trial.set_user_attr("error", said[:300])
            raise RuntimeError(f"trial {trial.number} failed: {said}") from None

    def run_trial(trial: Any) -> float:
        params = {p.path: suggest(trial, p) for p in spec.params}
        first = variant(*spec.repeats()[0], spec.folds)[0]
        run_dir = spec.runs_dir / study_name / f"trial_{trial.number:04d}{first}"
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
            raise _TrialFailed(str(said)) from None
        finally:
            _finish_wandb()  # else the next trial's logger would reuse this trial's wandb run
        finite = [v for v in track.values if math.isfinite(v)]
        if not finite:
            raise _TrialFailed(f"no finite {spec.metric} was logged ({len(track.values)} "
                               "validation epochs)")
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
    check_study_name(name)
    _check_study_dir(spec, name)  # cheap checks first: the next ones import Lightning
    _check_sqlite_path(url)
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
    ran: list[int] = []  # the trials this worker ran (the objective adds each)
    states = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)
    study.optimize(
        _objective(spec, name, url, total, ran), n_trials=None, timeout=timeout,
        catch=(Exception,), callbacks=[MaxTrialsCallback(total, states=states)],
        gc_after_trial=True,
    )
    mine = [t for t in study.get_trials(deepcopy=False) if t.number in set(ran)]
    if mine and all(t.state == TrialState.FAIL for t in mine):
        said = str(mine[0].user_attrs.get("error") or "").strip()
        first = said.splitlines()[0] if said else "see the trial lines above"
        raise SweepFailed(f"study {name}: all {len(mine)} trials this worker ran failed; "
                          f"trial {mine[0].number}: {first}")
    return study


def check_study_name(name: str) -> None:
    """A study name from the command line (``--study``): a folder under runs_dir."""
    if not _is_name(name):
        raise SweepError(f"--study: {_show(name)}: expected {NAME_WORDS}")


def _check_study_dir(spec: SweepSpec, name: str) -> None:
    """The study's folder (trials' runs, the default SQLite file) can be made, before any
    trial: a file in the way is one line naming runs_dir, not a failure of every trial."""
    from grip_lightning.deploy.paths import OutPathError, check_out_dir

    try:
        check_out_dir(spec.runs_dir / name)
    except OutPathError as e:
        fail = _Where(spec.file, _key_lines(spec.file.read_text(errors="replace")))
        raise fail("runs_dir", str(spec.runs_dir), f"expected a folder for the study's runs "
                   f"({e})") from None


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


def check_args(args: Any) -> None:
    """``grip sweep``'s options, before the sweep file is read: an option that would do
    nothing, a ``--study`` that is no folder name, a ``--out`` that cannot be a folder."""
    from grip_lightning.deploy.paths import OutPathError, check_out_dir

    if args.study is not None:
        check_study_name(args.study)
    given = {"--out": args.out} if not args.report else \
        {"--n_trials": args.n_trials, "--timeout": args.timeout}
    for flag, value in given.items():
        if value is not None:
            raise SweepError(f"{flag}: {_show(value)}: expected "
                             + ("--report with it (the folder for the report's plots)"
                                if flag == "--out" else "no --report (it trains nothing)"))
    if args.out is not None:
        try:
            check_out_dir(args.out)
        except OutPathError as e:
            raise SweepError(f"--out: {e}") from None


def main_entry(args: Any) -> int:
    """``grip sweep`` (called from the CLI): a bad option, file or storage is one line
    (status 2), a worker whose every trial failed status 1."""
    try:
        check_args(args)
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
