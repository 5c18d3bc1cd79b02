"""``grip fit|validate|test``: LightningCLI with the run conventions of this project.

Each run lives in ``<run.dir>/<run.name>/`` (or ``trainer.default_root_dir`` when that is
set): ``metrics.csv`` (CSV logger, always), ``wandb/`` (offline unless WANDB_MODE=online) and
``tensorboard/`` when ``run.loggers`` names them, ``checkpoints/`` (best on val/wsade + last),
``config.yaml`` (the resolved config), ``versions.json``, ``figures/`` and ``wandb_id``: a
fresh fit draws a new wandb id and stores it there; only a resume (``--ckpt_path``) or a
validate/test of that run reuses it, so two runs never merge into one wandb run.
"""

from __future__ import annotations

import difflib
import inspect
import json
import math
import os
import platform
import re
import secrets
import sys
from dataclasses import dataclass, field, replace
from operator import attrgetter
from pathlib import Path
from typing import Any, Literal, NoReturn

import lightning as L
import torch
from lightning.fabric.plugins import TorchCheckpointIO
from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from grip_lightning.data.contract import ContractError
from grip_lightning.data.datamodule import ScenesDataModule
from grip_lightning.deploy.errors import first_line
from grip_lightning.models.registry import net_class
from grip_lightning.train import run_folder
from grip_lightning.train.checkpoint_io import AtomicCheckpointIO
from grip_lightning.train.csvlog import ResumableCSVLogger
from grip_lightning.train.dashboards import DashboardSummary, plain_tree
from grip_lightning.train.epoch_line import EpochLine
from grip_lightning.train.module import GripModule
from grip_lightning.util.atomic import atomic_write
from grip_lightning.util.errors import GripError

LoggerName = Literal["csv", "wandb", "tensorboard"]
#: the file in a run folder holding its wandb id
WANDB_ID_FILE = "wandb_id"


@dataclass
class RunOptions:
    """Where and how a run is recorded.

    Args:
        name: run name = folder name (and the wandb display name, after the group when
            it does not start with it: ``study/trial_0003``).
        dir: root folder of all runs.
        loggers: where metrics go: ``csv`` (``metrics.csv``, always: compare, sweeps and
            the ablation read it), ``wandb`` (offline unless WANDB_MODE=online; the
            ``wandb`` extra), ``tensorboard`` (``tensorboard/``; the ``tensorboard`` extra).
            Loggers given as ``trainer.logger`` are added to these.
        wandb_project: wandb project.
        wandb_group: wandb group (sweeps put the study name here).
        overwrite: allow a fresh fit into an existing run folder (its old files are removed).
        test_after_fit: after fit, test the best checkpoint on the test split and print it.
        name_suffix: appended to the name (``grip fit --seeds`` gives each seed ``_seedN``).
    """

    name: str = "grip_pp"
    dir: str = "runs"
    loggers: list[LoggerName] = field(default_factory=lambda: ["csv", "wandb"])
    wandb_project: str = "grip-lightning"
    wandb_group: str | None = None
    overwrite: bool = False
    test_after_fit: bool = False
    name_suffix: str = ""


class RunInfo(Callback):
    """Writes versions.json (packages, platform, threads) into the run folder at fit start."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        from importlib.metadata import PackageNotFoundError, version

        pkgs = {}
        for name in ("grip-lightning", "torch", "lightning", "torchmetrics", "polars",
                     "pyarrow", "numpy", "wandb", "optuna", "jsonargparse"):
            try:
                pkgs[name] = version(name)
            except PackageNotFoundError:
                pkgs[name] = None
        info = {
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.is_available(),
            "packages": pkgs,
            "argv": sys.argv,
        }
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "versions.json").write_text(json.dumps(info, indent=2) + "\n")


def _is_rank_zero_launch() -> bool:
    # DDP's subprocess launcher re-runs this command with LOCAL_RANK set in the children
    return os.environ.get("LOCAL_RANK", "0") == "0" and os.environ.get("NODE_RANK", "0") == "0"


#: trainer keys Lightning takes without a range check, and the range they need
_TRAINER_RANGES = {"gradient_clip_val": 0.0, "accumulate_grad_batches": 1,
                   "check_val_every_n_epoch": 1, "log_every_n_steps": 1}


def _check_trainer(trainer_cfg: dict[str, Any]) -> None:
    """Values Lightning would accept and act on wrongly (a negative clip, no logging)."""
    for key, low in _TRAINER_RANGES.items():
        value = trainer_cfg.get(key)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                math.isfinite(value) and value >= low):
            raise _usage_error(f"trainer.{key} {value!r}: expected a number >= {low}")


def _check_seed(seed: Any) -> None:
    """``seed_everything``: true, false or a whole number numpy accepts (0 .. 2**32 - 1)."""
    if isinstance(seed, bool) or seed is None:
        return
    if not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise GripError(f"seed_everything {seed!r}: expected true, false or a whole number "
                        "from 0 to 4294967295")


def read_checkpoint(path: Path, resuming: bool) -> dict[str, Any] | None:
    """The checkpoint a fit resumes from or a validate/test reads, loaded once up front so
    that a missing, truncated or foreign file is one line naming it, not a traceback after
    the data is loaded. ``None`` for a resume of a run with no checkpoint yet (Lightning
    then says so itself)."""
    if not path.is_file():
        if resuming and path.name == "last.ckpt" and not path.exists():
            return None
        what = "a folder" if path.is_dir() else "missing"
        raise GripError(f"{path}: {what} (expected a checkpoint file)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises RuntimeError, EOFError, UnpicklingError, ...
        raise GripError(f"{path}: not a readable checkpoint (truncated or not a torch "
                        f"checkpoint: {first_line(e)})") from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise GripError(f"{path}: not a Lightning checkpoint (no state_dict)")
    return ckpt


KEEP_ALL = 1 << 62
#: data-section keys the network takes too (GripPP's graph size), linked at parse time
LINKED_FROM_DATA = ("hops", "max_agents")
#: window lengths of the prepared dataset (its manifest), linked when the data is loaded
LINKED_FROM_MANIFEST = ("history", "future")


def run_dir_of(opts: RunOptions) -> Path:
    return Path(opts.dir) / opts.name


class GripArgumentParser(LightningArgumentParser):
    """LightningCLI's parser, whose refusals are one ``grip: error:`` line (exit 2) naming
    the closest valid key for a misspelt one, instead of 80 lines of usage."""

    def error(self, message: str, ex: Exception | None = None) -> NoReturn:
        if not self.exit_on_error:  # parsing for a check (a sweep's trial): raise as usual
            super().error(message, ex)
        parser = getattr(ex, "subcommand_parser", None) or self
        text = " ".join(str(message).split())
        hints = []
        known = [o for a in parser._actions for o in a.option_strings if o.startswith("--")]
        for flag in re.findall(r"--[\w.\-]+", text) if "nrecognized" in text else []:
            close = difflib.get_close_matches(flag, known, n=1, cutoff=0.75)
            if close:
                hints.append(f"did you mean {close[0]}?")
        # a misspelt argument of the net: its class's own parameters
        m = re.search(r"class_path '([\w.]+)': Option '(\w+)' is not accepted", text)
        if m:
            try:
                params = list(inspect.signature(net_class(m.group(1)).__init__).parameters)
            except ValueError:
                params = []
            close = difflib.get_close_matches(m.group(2), params, n=1, cutoff=0.75)
            if close:
                hints.append(f"did you mean {close[0]}?")
        prog = parser.prog.replace(" [options]", "")
        raise _usage_error(f"{prog.removeprefix('grip ')}: {text}"
                           + (f"; {' '.join(hints)}" if hints else "")
                           + f" ({prog} --help lists the options)")


class GripCLI(LightningCLI):
    """LightningCLI with run folders, loggers and checkpoints set up from ``run.*``.

    ``extra_callbacks`` (objects, not config) join the trainer's callbacks: how a sweep
    hands its pruning callback to an ordinary run.
    """

    def __init__(self, *args: Any, extra_callbacks: list[Callback] | None = None,
                 **kwargs: Any) -> None:
        self.extra_callbacks = list(extra_callbacks or [])
        self._checkpoint: dict[str, Any] | None = None
        super().__init__(*args, **kwargs)

    def parse_arguments(self, parser: Any, args: Any) -> None:
        _refuse_linked_keys(sys.argv[1:] if args is None else args)
        super().parse_arguments(parser, args)
        verb = self.config.get("subcommand")  # self.subcommand is set after this returns
        cfg = self.config[verb] if verb else self.config
        try:
            _check_seed(cfg.get("seed_everything"))
            self._checkpoint = self._read_given_checkpoint(cfg, verb)
        except GripError as e:
            raise _usage_error(str(e)) from None

    def _read_given_checkpoint(self, cfg: Any, verb: str | None) -> dict[str, Any] | None:
        """The ``ckpt_path`` checkpoint, read before LightningCLI reads its hyperparameters
        (``_parse_ckpt_path``), so that a bad file is one line."""
        ckpt = cfg.get("ckpt_path")
        if not ckpt or ckpt in ("best", "hpc") or str(ckpt).startswith("registry"):
            return None
        if ckpt == "last":
            root = (cfg.get("trainer") or {}).get("default_root_dir")
            opts = RunOptions(**dict(cfg["run"]))
            run_dir = Path(root) if root else Path(opts.dir) / (opts.name + opts.name_suffix)
            ckpt = run_dir / "checkpoints" / "last.ckpt"
        return read_checkpoint(Path(ckpt), resuming=verb == "fit")

    def add_arguments_to_parser(self, parser: Any) -> None:
        parser.add_class_arguments(RunOptions, "run")
        # The settings data and model share have one home, the data section (and the
        # prepared dataset's manifest): the net gets them from there, so they cannot disagree.
        for key in LINKED_FROM_DATA:
            parser.link_arguments(f"data.{key}", f"model.net.init_args.{key}")
        for key in LINKED_FROM_MANIFEST:
            parser.link_arguments("data", f"model.net.init_args.{key}",
                                  compute_fn=attrgetter(key), apply_on="instantiate")

    def after_instantiate_classes(self) -> None:
        cfg = self.config_init[self.subcommand] if self.subcommand else self.config_init
        if "weights_only" in cfg and cfg["weights_only"] is None:
            cfg["weights_only"] = True  # checkpoints never unpickle arbitrary objects

    def _run_options(self) -> RunOptions:
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        opts = RunOptions(**dict(cfg["run"]))
        return replace(opts, name=opts.name + opts.name_suffix, name_suffix="")

    def instantiate_trainer(self, **kwargs: Any) -> L.Trainer:
        opts = self._run_options()
        init = self.config_init[self.subcommand] if self.subcommand else self.config_init
        trainer_cfg = init.get("trainer") or {}
        root = trainer_cfg.get("default_root_dir")
        flag = "trainer.default_root_dir" if root else "run.name or run.dir"
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        resuming = self.subcommand == "fit" and cfg.get("ckpt_path")
        fresh = self.subcommand == "fit" and not resuming and _is_rank_zero_launch()
        try:
            if not root:
                run_folder.check_run_name(opts.name)
            run_dir = Path(root) if root else run_dir_of(opts)
            if _is_rank_zero_launch():
                run_folder.claim(run_dir, flag)
            if fresh and (run_dir / "checkpoints").exists():
                if not opts.overwrite:
                    raise run_folder.RunFolderError(
                        f"run folder {run_dir} already holds a run; resume it with "
                        f"--ckpt_path last, pick another {flag}, or pass --run.overwrite true")
                run_folder.clear(run_dir)
        except GripError as e:
            raise _usage_error(str(e)) from None
        checked = self._checkpoint
        keep = int(checked.get("epoch", -1)) if resuming and checked is not None else None
        if self.subcommand in ("validate", "test"):
            keep = KEEP_ALL  # evaluating a trained run adds rows, never wipes its curves
        loggers = run_loggers(opts, run_dir, keep, fresh=fresh,
                              evaluating=self.subcommand in ("fit", "validate", "test"))
        configured_logger = trainer_cfg.get("logger")
        if configured_logger is False:
            loggers = False  # the user's explicit "no loggers"
        elif configured_logger not in (None, True):
            more = configured_logger if isinstance(configured_logger, list) else [
                configured_logger]
            loggers = [*loggers, *more]
        validating = trainer_cfg.get("limit_val_batches") not in (0, 0.0)
        # last.ckpt is every epoch's weights, its own callback: Lightning 2.6's save_last
        # writes it only when a top-k file is written, so it was the best epoch, not the last
        # (a resume repeated every epoch since the best). Without validation (a final model
        # trained on every labelled split) there is nothing to select on: only last.ckpt,
        # never a "best" that was not chosen. With it, saved after validation, so the best
        # callback's state in it has seen that epoch.
        checkpoints = [ModelCheckpoint(
            dirpath=run_dir / "checkpoints", filename="last", save_top_k=1, monitor=None,
            enable_version_counter=False, save_on_train_epoch_end=not validating)]
        if validating:
            checkpoints.insert(0, ModelCheckpoint(  # first: trainer.checkpoint_callback, "best"
                dirpath=run_dir / "checkpoints", filename="best-epoch{epoch:03d}",
                monitor="val/wsade", mode="min", auto_insert_metric_name=False,
            ))
        full = plain_tree(cfg)
        full.pop("config", None)  # the config files' paths: the values are what counts
        callbacks = [*checkpoints, RunInfo(run_dir), DashboardSummary(full, run_dir)]
        if trainer_cfg.get("enable_progress_bar") is False:  # a log file: a line an epoch
            callbacks.append(EpochLine())
        configured = trainer_cfg.get("callbacks") or []
        if not isinstance(configured, list):
            configured = [configured]
        # the configured trainer.* values are merged here, never dropped: kwargs win over
        # the config in LightningCLI.instantiate_trainer
        kwargs.setdefault("callbacks", [*configured, *callbacks, *self.extra_callbacks])
        kwargs.setdefault("logger", loggers)
        kwargs.setdefault("default_root_dir", str(run_dir))
        _check_trainer(trainer_cfg)
        try:
            trainer = super().instantiate_trainer(**kwargs)
        except (MisconfigurationException, ValueError) as e:
            raise _usage_error(f"trainer: {_root_message(e)}") from None
        if type(trainer.strategy.checkpoint_io) is TorchCheckpointIO:
            # written beside and renamed into place: a full disk keeps the last good one
            trainer.strategy.checkpoint_io = AtomicCheckpointIO()
        return trainer

    def instantiate_classes(self) -> None:
        """Settings that the model or data refuse (a negative ``r``, ``batch_size 0``, a
        missing dataset) stop with their own message, not a traceback through jsonargparse."""
        try:
            super().instantiate_classes()
        except (ValueError, ContractError, FileNotFoundError) as e:
            raise _usage_error(_root_message(e)) from None

    def after_fit(self) -> None:
        opts = self._run_options()
        if opts.test_after_fit:
            best = self.trainer.checkpoint_callback.best_model_path or None
            results = self.trainer.test(self.model, datamodule=self.datamodule,
                                        ckpt_path=best, weights_only=True)
            print_summary(results[0] if results else {}, best)

    def after_test(self) -> None:
        print_summary(self.trainer.callback_metrics, None)


def _root_message(e: BaseException) -> str:
    """The innermost cause's message: jsonargparse wraps what a constructor or a link
    raised in its own ValueError ("Call to compute_fn of link ... failed: ...")."""
    while e.__cause__ is not None and isinstance(e.__cause__, Exception):
        e = e.__cause__
    return str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__


def wandb_id(run_dir: Path, name: str, fresh: bool) -> str:
    """The run's wandb id: drawn anew by a fresh fit and stored in the run folder; read back
    by a resume, a validate/test and DDP's other ranks. A run folder from before ids were
    stored (a ``wandb/`` folder, no id file) keeps the name, which was its id then."""
    path = run_dir / WANDB_ID_FILE
    if not fresh:
        if path.is_file():
            return path.read_text().strip()
        if (run_dir / "wandb").is_dir():
            return name
    new = secrets.token_hex(4)
    if _is_rank_zero_launch():
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda tmp: tmp.write_text(new + "\n"))
    return new


def wandb_display_name(name: str, group: str | None) -> str:
    """``study/trial_0003`` for a sweep trial; a name that already starts with its group
    (``apolloscape_grip_pp_seed1``, ``ablation_b01_grip``) stays as it is."""
    return name if not group or name.startswith(group) else f"{group}/{name}"


def run_loggers(opts: RunOptions, run_dir: Path, keep: int | None, fresh: bool,
                evaluating: bool) -> list[Any]:
    """The loggers ``run.loggers`` names, CSV first (its folder is the run folder, where
    LightningCLI writes config.yaml)."""
    names = list(dict.fromkeys(opts.loggers))
    if "csv" not in names:
        raise _usage_error(f"run.loggers {names}: keep csv (metrics.csv is what grip "
                           "compare, sweeps and the ablation read); add wandb / tensorboard")
    loggers: list[Any] = [
        ResumableCSVLogger(save_dir=str(run_dir.parent), name=run_dir.name, version="",
                           keep_through_epoch=keep)
    ]
    if "wandb" in names and evaluating:
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise _usage_error("run.loggers has wandb but wandb is not installed: pip "
                               "install 'grip-lightning[wandb]', or --run.loggers [csv]") from None
        os.environ.setdefault("WANDB_MODE", "offline")
        os.environ.setdefault("WANDB_SILENT", "true")
        from lightning.pytorch.loggers import WandbLogger

        run_dir.mkdir(parents=True, exist_ok=True)
        loggers.append(WandbLogger(
            project=opts.wandb_project, name=wandb_display_name(opts.name, opts.wandb_group),
            id=wandb_id(run_dir, opts.name, fresh), group=opts.wandb_group,
            save_dir=str(run_dir), resume="allow",
        ))
    if "tensorboard" in names:
        from lightning.pytorch.loggers import TensorBoardLogger

        try:
            loggers.append(TensorBoardLogger(save_dir=str(run_dir), name="tensorboard",
                                             version="", default_hp_metric=False))
        except ModuleNotFoundError:
            raise _usage_error("run.loggers has tensorboard but it is not installed: pip "
                               "install 'grip-lightning[tensorboard]'") from None
    return loggers


class UsageExit(SystemExit):
    """Exit status 2 after a printed ``grip: error:`` line; ``message`` keeps that line's
    text for callers that run the CLI in-process (a sweep records it on the failed trial)."""

    def __init__(self, message: str) -> None:
        super().__init__(2)
        self.message = message


def _usage_error(message: str) -> SystemExit:
    """``grip: error: <message>`` on stderr; the SystemExit (status 2) to raise."""
    print(f"grip: error: {message}", file=sys.stderr)
    return UsageExit(message)


def _check_net(where: str, class_path: Any) -> None:
    """Refuse a ``model.net`` class path that is not one of grip's nets *before*
    jsonargparse imports it (an import runs the module's code)."""
    if class_path is None:
        return
    try:
        net_class(class_path)
    except ValueError as e:
        raise _usage_error(f"{where}: model.{e}") from None


def _read_config(path: str) -> Any:
    """A ``--config`` file as YAML, or one line saying why it cannot be one."""
    import yaml

    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise _usage_error(f"{path}: no such config file") from None
    except IsADirectoryError:
        raise _usage_error(f"{path}: is a folder (expected a YAML config file)") from None
    except UnicodeDecodeError:
        raise _usage_error(f"{path}: not a text file (expected a YAML config)") from None
    except OSError as e:
        raise _usage_error(f"{path}: cannot be read ({e.strerror})") from None
    if "\x00" in text:
        raise _usage_error(f"{path}: not a text file (expected a YAML config)")
    try:
        cfg = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or "not valid YAML"
        raise _usage_error(f"{path}{line}: invalid YAML ({problem})") from None
    if cfg is not None and not isinstance(cfg, dict):
        raise _usage_error(f"{path}: expected a mapping of config keys, got a "
                           f"{type(cfg).__name__}")
    return cfg


def _refuse_linked_keys(args: Any) -> None:
    """Check the command line before LightningCLI parses it: config files readable YAML
    mappings, ``model.net`` one of grip's nets, and no linked key set in the model section
    (the link would silently replace it; the message says where to set it instead)."""
    if not isinstance(args, (list, tuple)):
        return
    homes = {**{k: f"data.{k}; set that instead" for k in LINKED_FROM_DATA},
             **{k: "the prepared data's manifest" for k in LINKED_FROM_MANIFEST}}
    args = [str(a) for a in args]
    for i, arg in enumerate(args):
        flag, eq, value = arg.partition("=")
        if not eq and i + 1 < len(args):
            value = args[i + 1]
        m = re.fullmatch(r"--model\.net\.(?:init_args\.)?(\w+)", flag)
        if m and m.group(1) in homes:
            raise _usage_error(f"{flag}: {m.group(1)} is taken from "
                             f"{homes[m.group(1)]}")
        if flag in ("--model.net.class_path", "--model.net") and not value.lstrip().startswith(
                ("{", "class_path")):
            _check_net(flag, value)
        if flag not in ("--config", "-c"):
            continue
        cfg = _read_config(value)
        cfg = cfg.get("fit", cfg) if isinstance(cfg, dict) else None  # a subcommand section
        model = cfg.get("model") if isinstance(cfg, dict) else None
        net = model.get("net") if isinstance(model, dict) else None
        _check_net(value, net.get("class_path") if isinstance(net, dict) else net)
        init = net.get("init_args") if isinstance(net, dict) else None
        for key in sorted(set(init if isinstance(init, dict) else {}) & set(homes)):
            raise _usage_error(f"{value}: remove model.net.init_args.{key}: it is "
                             f"taken from {homes[key]}")


def print_summary(metrics: Any, ckpt: str | None) -> None:
    """The official-rule figures, one line each (what `make train` ends with)."""
    vals = {k: float(v) for k, v in dict(metrics).items() if k.startswith("test/")}
    if not vals:
        return
    if not math.isfinite(vals.get("test/wsade", 0.0)):
        raise _usage_error("test: WSADE is a mean over no data (no scored agent of the test "
                           "split has a ground-truth future)")
    vals = {k: v for k, v in vals.items() if math.isfinite(v)}  # a class without data
    if ckpt:
        print(f"checkpoint: {ckpt}")
    keys = ["wsade", "wsfde", "ade_vehicle", "ade_pedestrian", "ade_bicycle", "fde_vehicle",
            "fde_pedestrian", "fde_bicycle"]
    print("test (official rule): " + "  ".join(
        f"{k.upper() if k.startswith('ws') else k}={vals[f'test/{k}']:.4f}"
        for k in keys if f"test/{k}" in vals
    ))
    secs = sorted(int(k[len("test/rmse_"):-1]) for k in vals
                  if k.startswith("test/rmse_") and k.endswith("s"))
    if secs:
        print("test RMSE (m) at " + "  ".join(f"{s} s={vals[f'test/rmse_{s}s']:.3f}"
                                              for s in secs))


def _config_name(argv: list[str]) -> str:
    verb = argv[0] if argv else "fit"
    return "config.yaml" if verb == "fit" else f"config_{verb}.yaml"


def run_lightning_cli(argv: list[str], extra_callbacks: list[Callback] | None = None,
                      cli_class: type[GripCLI] | None = None) -> GripCLI:
    """``grip fit|validate|test ARGV``; ``cli_class``: a GripCLI subclass (a sweep's
    parse-only check of its trials' options)."""
    if torch.cuda.is_available():
        torch.set_float32_matmul_precision("high")
    return (cli_class or GripCLI)(
        GripModule,
        ScenesDataModule,
        parser_class=GripArgumentParser,
        parser_kwargs={"prog": "grip"},  # not sys.argv[0] (python -m, a test runner)
        args=None if argv == sys.argv[1:] else argv,  # None: LightningCLI reads sys.argv
        # fit owns config.yaml; validate/test of the same run keep theirs beside it
        save_config_kwargs={"overwrite": True, "config_filename": _config_name(argv)},
        trainer_defaults={"use_distributed_sampler": False},
        extra_callbacks=extra_callbacks,
    )
