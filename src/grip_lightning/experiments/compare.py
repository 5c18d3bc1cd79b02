"""``grip compare``: several training runs side by side, so nobody diffs YAML and CSV by eye.

A run folder (``runs/<name>/``, written by ``grip fit``/``grip test``) holds the Lightning
CSV log ``metrics.csv`` and the resolved ``config.yaml``. From each we take the validation
metrics at the epoch with the lowest ``val/wsade`` (the metric the checkpoints are chosen
by), the metrics of the last test row, and the config keys in which the runs differ: the
differences are usually what the comparison is about.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl
import yaml
from matplotlib.figure import Figure  # the object API: no pyplot, the caller's backend kept
from matplotlib.ticker import MaxNLocator

from grip_lightning.train.run_summary import BEST_BY, flatten, last_test, read_metrics
from grip_lightning.train.run_summary import best as _best
from grip_lightning.train.run_summary import val_rows as _val_rows
from grip_lightning.util.atomic import atomic_write
from grip_lightning.util.errors import GripError

EXPECTED_RUN = "expected a run folder written by grip fit/test"
TRAIN_LOSS = "train/loss_epoch"
#: Logged by GripModule at the end of each training epoch (its wall seconds).
EPOCH_TIME = "time/epoch_s"

#: Config keys that differ between any two runs without saying anything about them
#: (names, output folders, loggers and callbacks the CLI fills in). A key also covers
#: everything below it, e.g. ``trainer.logger.init_args.save_dir``.
IGNORED_KEYS = (
    "run.name",
    "run.name_suffix",
    "run.dir",
    "run.overwrite",
    "ckpt_path",
    "trainer.logger",
    "trainer.callbacks",
    "trainer.default_root_dir",
)

#: What differs between runs of one config over several seeds (``grip fit --seeds``): runs
#: whose configs differ in nothing else are one group, shown as mean ± std.
#: ``data.fold`` too (``grip fit --folds``): the K folds of one config are one group.
SEED_KEYS = ("seed_everything", "model.seed", "data.seed", "data.fold", "run.wandb_group")

#: Summary columns: (header, where the value comes from).
_SUMMARY = (
    ("val/wsade", "best_val"),
    ("val/wsfde", "best_val"),
    ("test/wsade", "test"),
    ("test/wsfde", "test"),
    ("test/ade_vehicle", "test"),
    ("test/ade_pedestrian", "test"),
    ("test/ade_bicycle", "test"),
)
_MAX_VALUE = 24
MISSING = "-"


class CompareError(GripError):
    """An expected failure (missing folder, no or unreadable metrics.csv): one line for users."""


@dataclass
class RunSummary:
    """What one run folder says, reduced to what a comparison needs."""

    name: str
    path: Path
    best_val: dict[str, float] = field(default_factory=dict)
    best_epoch: int | None = None
    test: dict[str, float] = field(default_factory=dict)
    epochs: int = 0
    config: dict[str, Any] = field(default_factory=dict)
    #: (epoch, val/wsade) per validated epoch, sorted; the last row wins for a repeated epoch.
    val_curve: list[tuple[int, float]] = field(default_factory=list)
    #: (epoch, train/loss_epoch) per epoch, sorted, same rule.
    train_curve: list[tuple[int, float]] = field(default_factory=list)
    #: Wall minutes of the counted epochs (training + validation, ``time/epoch_s`` summed);
    #: None for runs logged before that column existed.
    wall_min: float | None = None


def _first_line(e: BaseException) -> str:
    lines = [s.strip() for s in str(e).splitlines() if s.strip()]
    return lines[0] if lines else type(e).__name__


def _read_metrics(csv_path: Path) -> pl.DataFrame:
    return read_metrics(csv_path, CompareError)


def _last_per_epoch(df: pl.DataFrame, column: str) -> pl.DataFrame:
    """Rows that have ``column``, the last one for each epoch (a resumed run repeats epochs)."""
    if column not in df.columns:
        return df.clear()
    rows = df.filter(pl.col(column).is_not_null() & pl.col("epoch").is_not_null())
    return rows.group_by("epoch", maintain_order=True).last().sort("epoch")


def _curve(rows: pl.DataFrame, column: str) -> list[tuple[int, float]]:
    if column not in rows.columns:
        return []
    return [(int(e), float(v)) for e, v in rows.select("epoch", column).iter_rows()]


def _read_config(path: Path) -> dict[str, Any]:
    cfg_path = path / "config.yaml"
    if not cfg_path.is_file():
        return {}  # an older or hand-made run: compare its metrics, know nothing of its config
    try:
        cfg = yaml.safe_load(cfg_path.read_text())
    except (yaml.YAMLError, OSError, UnicodeDecodeError) as e:
        raise CompareError(f"{cfg_path}: cannot be read as YAML ({_first_line(e)})") from None
    if cfg is None:
        return {}
    if not isinstance(cfg, dict):
        raise CompareError(f"{cfg_path}: not a mapping (expected the config LightningCLI saved)")
    return flatten(cfg)


def read_run(path: str | os.PathLike[str], through_epoch: int | None = None) -> RunSummary:
    """Summarise one run folder; :class:`CompareError` when it is not one.

    ``through_epoch``: only epochs 0..N count (runs of different lengths on one schedule
    compared at the same point); the test figures are then kept only when the checkpoint
    they were taken at (the run's best epoch) lies within those epochs.
    """
    p = Path(path)
    if not p.exists():
        raise CompareError(f"{p}: no such folder ({EXPECTED_RUN})")
    if not p.is_dir():
        raise CompareError(f"{p}: not a folder ({EXPECTED_RUN})")
    csv_path = p / "metrics.csv"
    if not csv_path.is_file():
        raise CompareError(f"{p}: no metrics.csv ({EXPECTED_RUN})")
    df = _read_metrics(csv_path)
    if through_epoch is not None:
        full_best = _best(_val_rows(df))[1]
        is_test = pl.any_horizontal(
            [pl.col(c).is_not_null() for c in df.columns if c.startswith("test/")] or
            [pl.lit(False)])
        cut = df.filter(~is_test & pl.col("epoch").is_not_null()
                        & (pl.col("epoch") <= through_epoch))
        keep_test = full_best is not None and full_best <= through_epoch
        df = pl.concat([cut, df.filter(is_test)], how="vertical") if keep_test else cut
    val = _val_rows(df)
    best_val, best_epoch = _best(val)

    test = last_test(df)

    name = p.resolve().name or str(p)
    val_curve = _curve(_last_per_epoch(df, BEST_BY), BEST_BY)
    train_curve = _curve(_last_per_epoch(df, TRAIN_LOSS), TRAIN_LOSS)
    return RunSummary(
        name=name,
        path=p,
        best_val=best_val,
        best_epoch=best_epoch,
        test=test,
        # trained epochs: a run without validation (configs/refit.yaml) still has them
        epochs=len({*val["epoch"].to_list(), *(e for e, _ in train_curve)}),
        config=_read_config(p),
        val_curve=val_curve,
        train_curve=train_curve,
        wall_min=_wall_min(df),
    )


def _wall_min(df: pl.DataFrame) -> float | None:
    if EPOCH_TIME not in df.columns:
        return None
    per_epoch = _curve(_last_per_epoch(df, EPOCH_TIME), EPOCH_TIME)
    return sum(s for _, s in per_epoch) / 60 if per_epoch else None


def run_labels(runs: Sequence[RunSummary]) -> list[str]:
    """One distinct label per run: the folder name, with parents added only where names clash.

    ``a/run`` and ``b/run`` become ``a/run`` and ``b/run``; the same folder given twice gets
    ``name (2)``.
    """
    parts = [r.path.resolve().parts for r in runs]
    depth = [1] * len(runs)

    def label(i: int) -> str:
        return "/".join(parts[i][-depth[i]:]) if parts[i][-depth[i]:] else runs[i].name

    while True:
        labels = [label(i) for i in range(len(runs))]
        grew = False
        for i, lab in enumerate(labels):
            clash = [j for j, other in enumerate(labels) if other == lab and parts[j] != parts[i]]
            if clash and depth[i] < len(parts[i]):
                depth[i] += 1
                grew = True
        if not grew:
            break
    seen: dict[str, int] = {}
    out = []
    for lab in labels:
        seen[lab] = seen.get(lab, 0) + 1
        out.append(lab if seen[lab] == 1 else f"{lab} ({seen[lab]})")
    return out


def _ignored(key: str) -> bool:
    return any(key == k or key.startswith(k + ".") for k in IGNORED_KEYS)


def _same(a: Any, b: Any) -> bool:
    # 1 == True in Python; a config that says `true` where another says `1` differs
    return a == b and isinstance(a, bool) == isinstance(b, bool)


#: Where a flattened key's default lives, by prefix: (prefix, the key holding the class
#: path or None, the class when that key is absent).
_DEFAULT_HOMES = (
    ("model.net.init_args.", "model.net.class_path", None),
    ("model.", None, "grip_lightning.train.module.GripModule"),
    ("data.", None, "grip_lightning.data.datamodule.ScenesDataModule"),
)


@functools.cache
def _constructor_defaults(path: str) -> dict[str, Any]:
    """Keyword defaults of the class at ``path`` (imported once: a net's module imports
    torch, so only a comparison that needs a default pays for it); {} if it won't load."""
    import importlib
    import inspect

    module, _, cls = path.rpartition(".")
    try:
        params = inspect.signature(getattr(importlib.import_module(module), cls)).parameters
    except (ImportError, AttributeError, TypeError, ValueError):
        return {}
    return {k: p.default for k, p in params.items() if p.default is not inspect.Parameter.empty}


def _default(key: str, config: dict[str, Any]) -> tuple[bool, Any]:
    """(found, value): today's constructor default of a setting a run's config lacks, so
    that a run saved before a switch existed compares as having it as it ran: off, for
    every switch so far, since new switches default to the old behaviour."""
    for prefix, class_key, fallback in _DEFAULT_HOMES:
        name = key[len(prefix):]
        if not key.startswith(prefix) or "." in name:
            continue
        path = config.get(class_key) if class_key else fallback
        if not isinstance(path, str) or "." not in path:
            return False, None
        defaults = _constructor_defaults(path)
        return (True, defaults[name]) if name in defaults else (False, None)
    return False, None


def with_defaults(runs: Sequence[RunSummary]) -> list[dict[str, Any]]:
    """The runs' configs, a key some runs lack filled in with its constructor default where
    there is one (runs saved by an older version, before the setting existed)."""
    configs = [dict(r.config) if r.config else {} for r in runs]
    keys: set[str] = set().union(*(c for c in configs if c)) if configs else set()
    for c in configs:
        if not c:
            continue
        for k in keys - c.keys():
            if _ignored(k):
                continue
            found, value = _default(k, c)
            if found:
                c[k] = value
    return configs


def differing_keys(runs: Sequence[RunSummary]) -> list[str]:
    """Flattened config keys whose values differ, or that only some runs have; sorted.

    Runs without a config.yaml are left out: their config is unknown, not empty, and would
    otherwise make every key look different. Keys in :data:`IGNORED_KEYS` never count.
    """
    configs = [c for c in with_defaults(runs) if c]
    if len(configs) < 2:
        return []
    keys: set[str] = set().union(*configs)
    out = []
    for k in keys:
        if _ignored(k):
            continue
        missing = any(k not in c for c in configs)
        if missing or any(not _same(c[k], configs[0][k]) for c in configs[1:]):
            out.append(k)
    return sorted(out)


def _fmt_num(v: float | int | str | None) -> str:
    if v is None:
        return MISSING
    if isinstance(v, int | str):
        return str(v)
    return MISSING if math.isnan(v) else f"{v:.4f}"  # nan: over no data, never a figure


def _fmt_value(v: Any) -> str:
    """A config value as YAML would show it (null, true), compound values as compact JSON."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, dict)):
        return json.dumps(v, separators=(",", ":"), default=str)
    return str(v)


def _shorten(s: str, n: int = _MAX_VALUE) -> str:
    """At most ``n`` characters; dotted names and paths keep their informative end."""
    if len(s) <= n:
        return s
    if not any(ch.isspace() for ch in s) and ("." in s or "/" in s):
        return "…" + s[-(n - 1):]
    return s[: n - 1] + "…"


def _summary_rows(runs: Sequence[RunSummary], labels: list[str]) -> list[list[Any]]:
    rows = []
    for r, lab in zip(runs, labels, strict=True):
        src = {"best_val": r.best_val, "test": r.test}
        rows.append(
            [lab, r.epochs, r.best_epoch] + [src[where].get(key) for key, where in _SUMMARY]
            + [None if r.wall_min is None else f"{r.wall_min:.1f}"]
        )
    return rows


_SUMMARY_HEADER = ["run", "epochs", "best_epoch"] + [key for key, _ in _SUMMARY] + ["wall_min"]
_SUMMARY_NOTE = "val/* at the epoch with the lowest val/wsade; test/* from the last test row"


def _config_rows(runs: Sequence[RunSummary], keys: list[str]) -> list[list[str]]:
    configs = with_defaults(runs)
    return [[k] + [_fmt_value(c[k]) if k in c else MISSING for c in configs] for k in keys]


def _text_table(header: list[str], rows: list[list[str]], left: int = 1) -> str:
    """Monospace table: the first ``left`` columns left-aligned, the rest right-aligned."""
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]

    def line(cells: list[str]) -> str:
        out = [
            c.ljust(w) if i < left else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ]
        return "  ".join(out).rstrip()

    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def _md_cell(s: str) -> str:
    return s.replace("|", "\\|")


def _md_table(header: list[str], rows: list[list[str]], left: int = 1) -> str:
    align = [":--" if i < left else "--:" for i in range(len(header))]
    lines = [header, align] + rows
    return "\n".join("| " + " | ".join(_md_cell(c) for c in cells) + " |" for cells in lines)


def _tables(runs: Sequence[RunSummary], markdown: bool) -> str:
    labels = run_labels(runs)
    summary = [[row[0]] + [_fmt_num(v) for v in row[1:]] for row in _summary_rows(runs, labels)]
    seeds = _seed_rows(runs, labels)
    keys = [k for k in differing_keys(runs) if not (seeds and k in SEED_KEYS)]
    cfg = [[k] + [_shorten(v) for v in vals] for k, *vals in _config_rows(runs, keys)]
    if markdown:
        parts = []
        if seeds:
            parts += ["## Over seeds", "", f"{_SEED_NOTE}.", "",
                      _md_table(_SEED_HEADER, seeds, left=3), ""]
        parts += ["## Runs", "", f"{_SUMMARY_NOTE}.", "", _md_table(_SUMMARY_HEADER, summary), ""]
        parts.append("## Config keys that differ")
        parts.append("")
        if keys:
            cfg = [[f"`{row[0]}`"] + row[1:] for row in cfg]
            parts.append(_md_table(["key"] + labels, cfg, left=len(labels) + 1))
        else:
            parts.append("None: the runs' configs are the same (names and paths aside).")
        return "\n".join(parts) + "\n"
    parts = []
    if seeds:
        parts += [f"over seeds ({_SEED_NOTE})", _text_table(_SEED_HEADER, seeds, left=3), ""]
    parts += [f"runs ({_SUMMARY_NOTE})", _text_table(_SUMMARY_HEADER, summary), ""]
    if keys:
        parts.append("config keys that differ")
        parts.append(_text_table(["key"] + labels, cfg, left=len(labels) + 1))
    else:
        parts.append("config keys that differ: none (names and paths aside)")
    return "\n".join(parts)


def seed_groups(runs: Sequence[RunSummary]) -> list[list[int]]:
    """Indices of runs whose configs differ only in their seeds (and names), in order of
    first appearance; runs without a saved config are never grouped."""
    groups: dict[str, list[int]] = {}
    out: list[list[int]] = []
    for i, config in enumerate(with_defaults(runs)):
        if not config:
            out.append([i])
            continue
        key = repr(sorted((k, repr(v)) for k, v in config.items()
                          if not _ignored(k) and k not in SEED_KEYS))
        if key not in groups:
            groups[key] = []
            out.append(groups[key])
        groups[key].append(i)
    return out


def group_label(label: str) -> str:
    """A run's label without its ``_fold<F>`` / ``_seed<S>`` suffix: its group's name."""
    return re.sub(r"(_fold\d+)?(_seed\d+)?$", "", label) or label


def _repeat_id(config: dict[str, Any]) -> str:
    """A run's place in its group: its seed, and ``f<F>`` its fold (``grip fit --folds``)."""
    seed = str(config.get("seed_everything", "?"))
    return f"f{config.get('data.fold', 0)}s{seed}" if config.get("data.folds") else seed


def _mean_std(values: list[float], digits: int = 4) -> str:
    if not values:
        return MISSING
    mean = sum(values) / len(values)
    if len(values) == 1:
        return f"{mean:.{digits}f}"
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _seed_rows(runs: Sequence[RunSummary], labels: list[str]) -> list[list[str]]:
    """One row per group of two or more seeds: n, the seeds, mean ± std (sample std)."""
    rows = []
    for group in seed_groups(runs):
        if len(group) < 2:
            continue
        cells = [group_label(labels[group[0]]), str(len(group)),
                 ",".join(_repeat_id(runs[i].config) for i in group)]
        for key, where in _SUMMARY:
            vals = [getattr(runs[i], where).get(key) for i in group]
            vals = [float(v) for v in vals if v is not None and not math.isnan(float(v))]
            cells.append(_mean_std(vals) if len(vals) == len(group) else MISSING)
        walls = [runs[i].wall_min for i in group if runs[i].wall_min is not None]
        cells.append(_mean_std(walls, digits=1) if len(walls) == len(group) else MISSING)
        rows.append(cells)
    return rows


_SEED_HEADER = ["config", "n", "seeds"] + [key for key, _ in _SUMMARY] + ["wall_min"]
_SEED_NOTE = ("runs that differ only in their seeds (or validation folds, f<F>s<S>): "
              "mean ± sample std")


def seed_summary(runs: Sequence[RunSummary]) -> str:
    """The mean ± std table of ``runs`` taken as one config over seeds (``grip fit
    --seeds``), and the per-run rows below it."""
    labels = run_labels(runs)
    rows = _seed_rows(runs, labels)
    per_run = [[row[0]] + [_fmt_num(v) for v in row[1:]] for row in _summary_rows(runs, labels)]
    parts = []
    if rows:
        parts += [f"over seeds ({_SEED_NOTE})", _text_table(_SEED_HEADER, rows, left=3), ""]
    parts += [f"runs ({_SUMMARY_NOTE})", _text_table(_SUMMARY_HEADER, per_run)]
    return "\n".join(parts)


def compare_table(runs: Sequence[RunSummary]) -> str:
    """The summary table (one row per run) and the table of differing config keys, as text."""
    return _tables(runs, markdown=False)


def curves_figure(runs: Sequence[RunSummary]) -> Figure:
    """val/wsade and train/loss_epoch against epoch, to see how runs learn: one line per run,
    or, for runs that differ only in their seeds, one line per group (the mean over the
    seeds at each epoch they all reached) with a band of ± one sample std."""
    labels = run_labels(runs)
    groups = seed_groups(runs)
    fig = Figure(figsize=(12, 4.5))
    ax_val, ax_train = fig.subplots(1, 2)
    panels = (
        (ax_val, "val_curve", BEST_BY, "val/wsade (m)", "no val rows"),
        (ax_train, "train_curve", TRAIN_LOSS, "train/loss_epoch", "no train/loss_epoch"),
    )
    for ax, attr, title, ylabel, none_note in panels:
        missing = []
        for i, group in enumerate(groups):
            lab = labels[group[0]]
            if len(group) > 1:
                folded = any(runs[j].config.get("data.folds") for j in group)
                lab = f"{group_label(lab)} ({len(group)} {'runs' if folded else 'seeds'})"
            curves = [dict(getattr(runs[j], attr)) for j in group]
            epochs = sorted(set.intersection(*(set(c) for c in curves)))
            if not epochs:
                missing.append(lab)
                continue
            values = [[c[e] for c in curves] for e in epochs]
            mean = [sum(v) / len(v) for v in values]
            # colour by group, not by line, so a group has the same colour in both panels
            ax.plot(epochs, mean, color=f"C{i % 10}", marker="o", markersize=3, label=lab)
            if len(group) > 1:
                std = [math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1))
                       for v, m in zip(values, mean, strict=True)]
                ax.fill_between(epochs, [m - d for m, d in zip(mean, std, strict=True)],
                                [m + d for m, d in zip(mean, std, strict=True)],
                                color=f"C{i % 10}", alpha=0.2, linewidth=0)
        if missing:
            # an invisible entry, so the legend says why a run has no line here
            ax.plot([], [], " ", label=f"({none_note}: {', '.join(missing)})")
        ax.set_title(title)
        ax.set_xlabel("epoch")
        ax.set_ylabel(ylabel)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _csv_text(runs: Sequence[RunSummary]) -> str:
    """One row per run: summary metrics at full precision, then the differing config keys."""
    labels = run_labels(runs)
    keys = differing_keys(runs)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_SUMMARY_HEADER[:1] + ["path"] + _SUMMARY_HEADER[1:] + keys)
    for r, c, row in zip(runs, with_defaults(runs), _summary_rows(runs, labels), strict=True):
        metrics = ["" if v is None else repr(v) if isinstance(v, float) else v for v in row[1:]]
        cfg = [_fmt_value(c[k]) if k in c else "" for k in keys]
        w.writerow([row[0], str(r.path)] + metrics + cfg)
    return buf.getvalue()


def compare(paths: Sequence[str | os.PathLike[str]], out: str | None = None,
            through_epoch: int | None = None) -> str:
    """Read the runs, return both tables as text; with ``out``, also write md, csv and png.
    ``through_epoch``: see :func:`read_run`."""
    if not paths:
        raise CompareError("no run folders given (expected one or more runs/<name> folders)")
    if through_epoch is not None and through_epoch < 0:
        raise CompareError(f"--through_epoch {through_epoch}: expected an epoch >= 0")
    runs = [read_run(p, through_epoch) for p in paths]
    text = compare_table(runs)
    if out is None:
        return text
    out_dir = Path(out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CompareError(f"{out_dir}: cannot create the output folder ({e.strerror})") from None
    # render everything before writing anything, so a failing figure leaves no partial set
    md = _tables(runs, markdown=True)
    table_csv = _csv_text(runs)
    png = io.BytesIO()
    curves_figure(runs).savefig(png, format="png", dpi=120)
    files = [
        (out_dir / "compare.md", lambda tmp: tmp.write_text(md)),
        (out_dir / "compare.csv", lambda tmp: tmp.write_text(table_csv, newline="")),
        (out_dir / "val_curves.png", lambda tmp: tmp.write_bytes(png.getvalue())),
    ]
    for target, write in files:
        atomic_write(target, write)
    return text + "\n\n" + "\n".join(f"wrote {target}" for target, _ in files)
