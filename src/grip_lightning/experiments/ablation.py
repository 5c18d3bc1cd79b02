"""The paper's ablation table (B1 GRIP ... B13 GRIP++), trained and scored row by row.

Each row is a small overlay ``configs/ablation/bNN_*.yaml`` on the base config
``configs/apolloscape_grip_pp.yaml`` (GRIP++ = B13): the overlay lists every key in which the
row differs from the base (not from the previous row). Where today's default goes beyond the
paper, ``configs/ablation/paper.yaml`` puts the paper's setting back, composed between the
two: ``grip fit --config BASE --config paper.yaml --config ROW`` alone is the row. Each row
is trained once per seed (``--seeds``, default 0, 1, 2), each an ordinary run of that
composition (``grip fit``, then a test of its best checkpoint), all with the same split and
schedule; the table gives mean ± std over the seeds and marks a
step whose change is inside the noise. Finished runs are reused when the command is run
again (same composed config, epochs and seed), so an interrupted ablation continues where it
stopped. The table and chart are rewritten after every run.
"""

from __future__ import annotations

import copy
import hashlib
import importlib
import inspect
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from grip_lightning.experiments.compare import read_run
from grip_lightning.experiments.progress import latest_epoch
from grip_lightning.experiments.seeds import SEED_FLAGS
from grip_lightning.util.atomic import atomic_write
from grip_lightning.util.errors import GripError
from grip_lightning.util.processes import child_env

#: the base config next to the overlay folder (``configs/ablation`` -> ``configs/...``)
BASE_NAME = "apolloscape_grip_pp.yaml"
#: in the overlay folder: the paper's settings where the base goes beyond it (optional)
PAPER_NAME = "paper.yaml"
#: epochs per row: ``short`` fits the whole table in under 45 min on a 2-core CPU
SCHEDULES = {"short": 7, "full": 45}
#: The paper's WSADE per row (ApolloScape leaderboard; see docs/ablation.md).
PAPER_WSADE = {
    "b01": 7.2352, "b02": 6.9971, "b03": 2.6679, "b04": 2.0743, "b05": 2.0034, "b06": 1.5207,
    "b07": 1.4839, "b08": 1.3936, "b09": 1.3863, "b10": 1.3245, "b11": 1.3227, "b12": 1.2803,
    "b13": 1.2588,
}


class AblationError(GripError):
    """A missing/odd ablation config folder or a row whose training failed."""


def compose(base: dict, overlay: dict, where: str = "") -> dict:
    """``overlay`` on ``base`` as jsonargparse composes two ``--config`` files.

    Nested sections merge key by key; a ``class_path`` + ``init_args`` node keeps the base's
    ``class_path`` and other ``init_args`` when the overlay gives only some ``init_args``.
    An overlay that switches a ``class_path`` is refused: jsonargparse then drops init_args
    that the new class lacks, which a plain merge would not reproduce.
    """
    out = copy.deepcopy(base)
    for k, v in overlay.items():
        path = f"{where}.{k}" if where else str(k)
        if k == "class_path" and "class_path" in out and v != out["class_path"]:
            raise AblationError(f"{path}: an overlay may not switch class_path "
                                f"({out['class_path']} -> {v})")
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = compose(out[k], v, path)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _load(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise AblationError(f"{path}: {e}") from e
    if not isinstance(data, dict):
        raise AblationError(f"{path}: not a mapping of config keys")
    return data


@dataclass
class Row:
    key: str  # b01 ... b13, b13t
    config: Path  # the overlay
    base: Path  # the config it is composed on
    label: str  # the changed setting, from the file's header comment
    change: str  # "model.net.init_args.batchnorm = True" or "" for the first row
    paper_overlay: Path | None = None  # composed between base and row (PAPER_NAME)

    @property
    def paper(self) -> float | None:
        return PAPER_WSADE.get(self.key)

    @property
    def config_args(self) -> list[str]:
        """What ``grip fit`` gets: ``--config BASE [--config paper.yaml] --config OVERLAY``."""
        paper = ["--config", str(self.paper_overlay)] if self.paper_overlay else []
        return ["--config", str(self.base), *paper, "--config", str(self.config)]

    def composed(self) -> dict[str, Any]:
        """The row's config: base, paper.yaml, overlay composed (what ``grip fit`` resolves)."""
        cfg = _load(self.base)
        if self.paper_overlay is not None:
            cfg = compose(cfg, _load(self.paper_overlay))
        return compose(cfg, _load(self.config))


def default_base(config_dir: str | Path) -> Path:
    return Path(config_dir).parent / BASE_NAME


def discover(config_dir: str | Path, base: str | Path | None = None) -> list[Row]:
    """The rows in ``config_dir`` (``bNN_*.yaml``), in file-name order, each an overlay on
    ``base`` (default: ``apolloscape_grip_pp.yaml`` in the folder above ``config_dir``)."""
    folder = Path(config_dir)
    files = sorted(folder.glob("b*.yaml"))
    if not files:
        raise AblationError(f"{folder}: no b*.yaml ablation configs found")
    base = Path(base) if base is not None else default_base(folder)
    if not base.is_file():
        raise AblationError(f"{base}: base config not found (the rows are overlays on it; "
                            "pass --base)")
    paper = folder / PAPER_NAME
    rows = []
    for f in files:
        header = [ln[2:] for ln in f.read_text().splitlines() if ln.startswith("# ")]
        label = header[0].split(": ", 1)[1].rstrip(".") if header and ": " in header[0] else f.stem
        change = next((h.split(": ", 1)[1].rstrip(".") for h in header
                       if h.startswith("Changed from the previous row")), "")
        rows.append(Row(f.stem.split("_")[0], f, base, label, change,
                        paper if paper.is_file() else None))
    for r in rows:
        r.composed()  # a broken overlay fails here, before any row trains
    return rows


def _without_defaults(cfg: Any) -> Any:
    """``cfg`` less each ``init_args`` entry equal to its class's default: a switch added
    to the net and set back to its default for the paper's rows is the same run."""
    if isinstance(cfg, list):
        return [_without_defaults(v) for v in cfg]
    if not isinstance(cfg, dict):
        return cfg
    out = {k: _without_defaults(v) for k, v in cfg.items()}
    args = out.get("init_args")
    if isinstance(out.get("class_path"), str) and isinstance(args, dict):
        module, _, name = out["class_path"].rpartition(".")
        try:
            params = inspect.signature(getattr(importlib.import_module(module), name)).parameters
        except (ImportError, AttributeError, ValueError, TypeError):
            return out  # not importable here: every entry counts
        out["init_args"] = {k: v for k, v in args.items()
                            if k not in params or params[k].default != v}
    return out


def _fingerprint(row: Row, epochs: int, extra: list[str], seed: int = 0) -> str:
    # the composed config, not the file bytes: a changed base retrains, a comment does not,
    # nor a net argument written out at its default
    h = hashlib.sha256(json.dumps(_without_defaults(row.composed()), sort_keys=True,
                                  default=str).encode())
    h.update(json.dumps([epochs, extra, seed]).encode())
    return h.hexdigest()


def run_name(row: Row, schedule: str, seed: int = 0) -> str:
    return f"ablation_{schedule}_{row.config.stem}_seed{seed}"


def _done(run_dir: Path, fingerprint: str) -> bool:
    marker = run_dir / "ablation.json"
    if not marker.is_file():
        return False
    try:
        return json.loads(marker.read_text()).get("fingerprint") == fingerprint
    except json.JSONDecodeError:
        return False


_SAY_LOCK = threading.Lock()


def _say(message: str) -> None:
    """One progress line, written whole: ``--jobs`` runs report from several threads, and
    ``print`` writes a line and its newline separately, so two lines could interleave."""
    with _SAY_LOCK:
        sys.stdout.write(message + "\n")
        sys.stdout.flush()


def train_row(row: Row, schedule: str, epochs: int, runs_dir: Path, extra: list[str],
              force: bool = False, seed: int = 0, threads: int | None = None,
              poll_s: float = 30.0, tag: str | None = None) -> tuple[dict[str, float], float, bool]:
    """Fit + test one row at one seed (or reuse a finished run); returns (test metrics and
    the best epoch's ``val/wsade``, seconds, reused). ``threads``: compute threads of the
    training process. Its output goes to ``runs_dir/NAME.log``; every ``poll_s`` a new
    validation epoch is printed."""
    name = run_name(row, schedule, seed)
    run_dir = runs_dir / name
    fp = _fingerprint(row, epochs, extra, seed)
    if not force and _done(run_dir, fp):
        info = json.loads((run_dir / "ablation.json").read_text())
        return _scores(run_dir), float(info.get("seconds", 0.0)), True
    cmd = [sys.executable, "-m", "grip_lightning.cli", "fit", *row.config_args,
           "--trainer.max_epochs", str(epochs), "--run.name", name, "--run.dir", str(runs_dir),
           "--run.overwrite", "true", "--run.test_after_fit", "true",
           "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false",
           *(x for flag in SEED_FLAGS for x in (flag, str(seed))),
           *extra]
    env = None
    if threads is not None:
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    # the run folder is wiped by --run.overwrite: the log sits beside it
    log = runs_dir / f"{name}.log"
    runs_dir.mkdir(parents=True, exist_ok=True)
    tag = tag or f"{row.key.upper()} seed {seed}"
    _say(f"  {tag}: started, log {log}")
    t0 = time.perf_counter()
    with open(log, "w") as out:
        # child_env: the row's training ends with this process (util.processes)
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, text=True,
                                env=child_env(env))
        seen = None
        while True:
            try:
                proc.wait(timeout=poll_s)
                break
            except subprocess.TimeoutExpired:
                now = latest_epoch(run_dir)
                if now is not None and now != seen:
                    seen = now
                    _say(f"  {tag}: epoch {now[0] + 1}/{epochs}, val/wsade {now[1]:.4f} "
                         f"({(time.perf_counter() - t0) / 60:.1f} min)")
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        lines = log.read_text(errors="replace").strip().splitlines()
        errors = [x for x in lines if x.startswith("grip: error:")] or lines[-1:]
        raise AblationError(f"{row.config} (seed {seed}): training failed "
                            f"(exit {proc.returncode}): {(errors or ['(no output)'])[-1]} "
                            f"(log: {log})")
    scores = _scores(run_dir)
    if "test/wsade" not in scores:
        raise AblationError(f"{run_dir}: finished without test metrics")
    text = json.dumps({"fingerprint": fp, "seconds": seconds, "epochs": epochs, "seed": seed})
    atomic_write(run_dir / "ablation.json", lambda tmp: tmp.write_text(text))
    return scores, seconds, False


def _scores(run_dir: Path) -> dict[str, float]:
    """A finished row's test metrics and the validation WSADE of its best epoch (the
    checkpoint tested): rows are compared on validation, test is reported beside it."""
    summary = read_run(run_dir)
    scores = dict(summary.test)
    if (best := summary.best_val.get("val/wsade")) is not None:
        scores["val/wsade"] = best
    return scores


@dataclass
class Stat:
    """One figure of a row over its seeds."""

    mean: float
    std: float  # sample std; 0 for one seed
    n: int

    @classmethod
    def of(cls, values: list[float]) -> Stat | None:
        if not values:
            return None
        std = statistics.stdev(values) if len(values) > 1 else 0.0
        return cls(statistics.fmean(values), std, len(values))

    def text(self) -> str:
        return f"{self.mean:.4f}" if self.n == 1 else f"{self.mean:.4f} ± {self.std:.4f}"


def step_in_noise(a: Stat, b: Stat) -> bool | None:
    """Whether the change of mean from ``b`` to ``a`` is within two standard errors of the
    difference (None with fewer than 2 seeds on either side: no noise estimate)."""
    if a.n < 2 or b.n < 2:
        return None
    se = (a.std**2 / a.n + b.std**2 / b.n) ** 0.5
    return abs(a.mean - b.mean) <= 2 * se


def changed_keys(rows: list[Row]) -> list[set[str]]:
    """Flattened config keys each row's composed config changes from the previous row's
    (run.name excluded)."""
    from grip_lightning.experiments.compare import flatten

    out: list[set[str]] = []
    prev: dict | None = None
    for r in rows:
        cfg = flatten(r.composed())
        cfg.pop("run.name", None)
        if prev is None:
            out.append(set())
        else:
            keys = set(cfg) | set(prev)
            out.append({k for k in keys if cfg.get(k, "<absent>") != prev.get(k, "<absent>")})
        prev = cfg
    return out


Results = dict[str, list[dict[str, float]]]  # row key -> test + best val metrics, per seed


def row_stat(results: Results, key: str, metric: str) -> Stat | None:
    return Stat.of([r[metric] for r in results.get(key, []) if metric in r])


def table_markdown(rows: list[Row], results: Results, schedule: str, epochs: int,
                   seconds: dict[str, float], seeds: list[int] | None = None) -> str:
    seeds = list(seeds if seeds is not None else [0])
    over = (f"mean ± std over seeds {', '.join(map(str, seeds))}" if len(seeds) > 1
            else f"seed {seeds[0]}")
    lines = [
        f"# Ablation, {schedule} schedule ({epochs} epochs per row, {over}, by-file split; "
        "WSADE / WSFDE on the test split, official rule; val: the best epoch's, the "
        "checkpoint tested)",
        "",
        "| row | change from the previous row | paper WSADE | our val WSADE | our WSADE "
        "| our WSFDE | ours Δ vs prev | paper Δ vs prev | train+test (s) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    prev_ours = prev_paper = None
    for r in rows:
        ours, fde = row_stat(results, r.key, "test/wsade"), row_stat(results, r.key, "test/wsfde")
        val = row_stat(results, r.key, "val/wsade")
        paper = r.paper if r.key != "b13t" else PAPER_WSADE["b13"]

        def f(v: float | None) -> str:
            return "-" if v is None else f"{v:.4f}"

        def d(a: Stat | None, b: Stat | None) -> str:
            if a is None or b is None:
                return "-"
            noise = step_in_noise(a, b)
            return f"{a.mean - b.mean:+.4f}" + (" (noise)" if noise else "")

        base_ours = row_stat(results, "b13", "test/wsade") if r.key == "b13t" else prev_ours
        base_paper = PAPER_WSADE["b12"] if r.key == "b13t" else prev_paper
        paper_d = "-" if r.key == "b13t" or paper is None or base_paper is None else \
            f"{paper - base_paper:+.4f}"
        lines.append(
            f"| {r.key.upper()} | {r.label} | {f(paper)} | {val.text() if val else '-'} | "
            f"{ours.text() if ours else '-'} | "
            f"{fde.text() if fde else '-'} | {d(ours, base_ours)} | {paper_d} | "
            f"{seconds.get(r.key, 0):.0f} |"
        )
        if r.key != "b13t":
            prev_ours, prev_paper = ours, paper
    lines += ["", "B13T (transductive: also trained on the official test input's observed "
              "frames) is compared with B13; the paper's B13 includes that step, ours by "
              "default does not."]
    if len(seeds) > 1:
        lines += ["", "(noise): the step's change of mean is within two standard errors of "
                  "the difference (sqrt(s1²/n1 + s2²/n2)): not told apart from seed noise."]
    lines.append("")
    return "\n".join(lines)


def row_tick(row: Row) -> str:
    """``B05`` over what the row changes (``3 blocks``), from its overlay's file name: a bare
    code says nothing to a reader of the chart."""
    _, _, what = row.config.stem.partition("_")
    return f"{row.key.upper()}\n{what.replace('_', ' ')}" if what else row.key.upper()


def chart(rows: list[Row], results: Results, schedule: str):  # noqa: ANN201
    """Paper against ours per row, on a bare ``Figure``: no pyplot, the caller's backend kept."""
    import numpy as np
    from matplotlib.figure import Figure

    keys = [r.key for r in rows]
    stats = [row_stat(results, k, "test/wsade") for k in keys]
    ours = [st.mean if st else np.nan for st in stats]
    err = [st.std if st else 0.0 for st in stats]
    paper = [PAPER_WSADE.get(k if k != "b13t" else "b13", np.nan) for k in keys]
    x = np.arange(len(keys))
    fig = Figure(figsize=(max(8, 0.8 * len(keys)), 4.2))
    ax = fig.subplots()
    ax.bar(x - 0.2, paper, 0.4, label="paper (leaderboard)", color="#9aa7b8")
    # a log axis has no zero: a whisker of mean - std <= 0 ran off the axis, so the lower one
    # stops at a tenth of the mean (the table has the exact std)
    lower = [min(e, 0.9 * o) if np.isfinite(o) else 0.0 for o, e in zip(ours, err, strict=True)]
    ax.bar(x + 0.2, ours, 0.4, yerr=[lower, err], capsize=2,
           label=f"ours ({schedule}, held-out test, ± std over seeds)", color="#d9822b")
    ax.set_yscale("log")
    ax.set_xticks(x, [row_tick(r) for r in rows], fontsize=7)
    ax.set_ylabel("WSADE (m, log scale)")
    ax.set_title("GRIP -> GRIP++ ablation: WSADE per row")
    for xi, v in zip(x, ours, strict=True):
        if np.isfinite(v):
            ax.text(xi + 0.2, v * 1.03, f"{v:.2f}", ha="center", fontsize=7)
    # explicit limits: on a log axis bars start at -inf, so autoscaling would crop to their
    # tops (with a few close rows the bars vanish and the value labels fall outside)
    tops = [v for v in (*(o + e for o, e in zip(ours, err, strict=True)), *paper)
            if np.isfinite(v) and v > 0]
    if tops:
        bottoms = [o - lo for o, lo in zip(ours, lower, strict=True)]
        low = min(v for v in (*ours, *paper, *bottoms) if np.isfinite(v) and v > 0)
        ax.set_ylim(low / 2, max(tops) * 1.4)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3, which="both")
    fig.tight_layout()
    return fig


def run(config_dir: str | Path = "configs/ablation", schedule: str = "short",
        rows: list[str] | None = None, runs_dir: str | Path = "runs", out: str | Path = "ablation",
        epochs: int | None = None, extra: list[str] | None = None, force: bool = False,
        base: str | Path | None = None, seeds: list[int] | None = None,
        jobs: int = 1) -> Path:
    """Train and score every row (``base`` + its overlay) at each seed, ``jobs`` trainings
    side by side; write ``out/ablation.md`` and ``out/ablation.png``."""
    if schedule not in SCHEDULES:
        raise AblationError(f"schedule must be one of {sorted(SCHEDULES)}, got {schedule!r}")
    seeds = list(seeds if seeds is not None else [0, 1, 2])
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise AblationError(f"seeds {seeds}: expected distinct integers >= 0")
    if jobs < 1:
        raise AblationError(f"jobs must be >= 1, got {jobs}")
    all_rows = discover(config_dir, base)
    chosen = all_rows
    if rows:
        unknown = sorted(set(rows) - {r.key for r in all_rows})
        if unknown:
            raise AblationError(f"{config_dir}: no rows {unknown} (have "
                                f"{[r.key for r in all_rows]})")
        chosen = [r for r in all_rows if r.key in rows]
    epochs = epochs or SCHEDULES[schedule]
    extra = list(extra or [])
    for flag in SEED_FLAGS:
        if any(a == flag or a.startswith(flag + "=") for a in extra):
            raise AblationError(f"{flag} is set per run by --seeds; leave it out of the "
                                "extra grip fit options")
    runs_dir, out = Path(runs_dir), Path(out)
    results: Results = {}
    seconds: dict[str, float] = {}
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    threads = max((cores or 1) // jobs, 1) if jobs > 1 else None
    work = [(r, s) for r in chosen for s in seeds]
    t_all = time.perf_counter()

    def one(item: tuple[Row, int]) -> tuple[Row, int, dict[str, float], float, bool]:
        r, s = item
        tag = f"[{work.index(item) + 1}/{len(work)}] {r.key.upper()} seed {s}"
        return (r, s, *train_row(r, schedule, epochs, runs_dir, extra, force, s, threads,
                                 tag=tag))

    _say(f"ablation: {len(chosen)} rows x {len(seeds)} seeds, {epochs} epochs each, "
         f"{jobs} at a time")
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        for i, (r, s, test, secs, reused) in enumerate(pool.map(one, work), start=1):
            results.setdefault(r.key, []).append(test)
            seconds[r.key] = seconds.get(r.key, 0.0) + secs
            _say(f"[{i}/{len(work)}] {r.key.upper()} seed {s} ({r.label}): WSADE "
                 f"{test['test/wsade']:.4f}  WSFDE {test['test/wsfde']:.4f}  "
                 f"({'reused' if reused else f'{secs:.0f} s'})")
            write_outputs(chosen, results, schedule, epochs, seconds, out, seeds)
    total = time.perf_counter() - t_all
    _say(f"ablation: {len(work)} runs in {total / 60:.1f} min -> {out / 'ablation.md'}, "
         f"{out / 'ablation.png'}")
    return out / "ablation.md"


def write_outputs(rows: list[Row], results: Results, schedule: str, epochs: int,
                  seconds: dict[str, float], out: Path, seeds: list[int] | None = None) -> None:
    md = table_markdown(rows, results, schedule, epochs, seconds, seeds)
    atomic_write(out / "ablation.md", lambda tmp: tmp.write_text(md))
    fig = chart(rows, results, schedule)
    atomic_write(out / "ablation.png", lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
