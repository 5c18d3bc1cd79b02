"""``grip bench``: reproducible speed figures beside the authors' (docs/performance.md).

Each part runs a warm-up, then ``repeats`` timed runs, and reports the median. Threads are
pinned and printed so figures from different machines can be read side by side.

The authors' figures are a stored reference from one earlier sitting, printed in their own
labelled column with that sitting's 1024² matmul rate beside today's. No ratio is computed
against them: this host's speed drifts 2-4x between sittings, so a ratio of today's figure
to a stored one would look current and be wrong (measured: 5x printed where the same-sitting
ratio was 13x). Ratios come only from figures measured in the same run.
"""

from __future__ import annotations

import contextlib
import os
import resource
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from grip_lightning.experiments import flops
from grip_lightning.util.errors import GripError

T = TypeVar("T")


class BenchError(GripError):
    """A bad ``grip bench`` request (a part, an input, the ``--json`` path): one line,
    before any part runs."""


#: The authors' public code measured on the development machine kind, 2026-12-14 (sitting A
#: of docs/performance.md): a reference, never divided by today's figures.
AUTHORS_SITTING = {"date": "2026-12-14", "matmul_gflops": 330.0}
AUTHORS = {
    "prepare_seconds": 15.4,
    "prepare_output_mb": 1290.0,
    "train_scenes_per_s": 44.5,
    "infer_s_per_1000_b1": 4.86,
    "infer_s_per_1000_b128": 0.586,
}


#: The loss of configs/apolloscape_grip_pp.yaml (``make train``); a test keeps them equal.
TRAIN_LOSS = "wsade"

#: ``make train``'s config (the net users train), timed beside the paper-size net
DEFAULT_CONFIG = Path(__file__).resolve().parents[3] / "configs" / "apolloscape_grip_pp.yaml"
#: the rows' names of the two nets: ``GripPP()``'s defaults (the paper's final model) ...
PAPER = "paper-size"
#: ... or, with ``--ckpt``, the checkpoint's net in its place (infer, latency)
CHECKPOINT = "checkpoint"
#: test scenes (spread over the split) whose batch-1 forwards are counted: counting all of
#: them one at a time takes ~7x the pass itself (FlopCounterMode's Python per op)
B1_FLOP_SCENES = 64
#: model-section keys of the config that change nothing in a step's work: the learning-rate
#: schedule (stepped per epoch, and needs a Trainer) and the validation figures
_MODULE_KEYS_UNTIMED = ("net", "lr_schedule", "plot_scenes")


def config_label(config: str | Path) -> str:
    """The rows' name of the net of ``config``: ``default config`` for ``DEFAULT_CONFIG``,
    else the file's name."""
    path = Path(config)
    return "default config" if path.resolve() == DEFAULT_CONFIG else path.name


def read_config(config: str | Path) -> dict[str, Any]:
    """``config`` as YAML (``grip fit --config``'s file), with a ``model.net.class_path``;
    ``BenchError`` (one line) if it is not one."""
    import yaml

    path = Path(config)
    try:
        cfg = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise BenchError(f"config: {path}: cannot be read ({e.strerror or e})") from None
    except (UnicodeDecodeError, yaml.YAMLError) as e:
        raise BenchError(f"config: {path}: not a YAML config ({type(e).__name__})") from None
    net = ((cfg.get("model") or {}) if isinstance(cfg, dict) else {}).get("net")
    if not isinstance(net, dict) or "class_path" not in net:
        raise BenchError(f"config: {path}: no model.net.class_path")
    return cfg


def config_changes(config: str | Path) -> dict[str, Any]:
    """The ``model.net.init_args`` of ``config`` that differ from its class's defaults
    (what makes it another net than the paper-size one), from the file alone."""
    import inspect

    from grip_lightning.models.registry import net_class

    net = read_config(config)["model"]["net"]
    params = inspect.signature(net_class(net["class_path"]).__init__).parameters
    return {k: v for k, v in (net.get("init_args") or {}).items()
            if k not in params or params[k].default != v}


@dataclass
class ConfigNet:
    """What ``grip fit --config`` would train: the net, its DataModule, GripModule's
    arguments (less those that change nothing in a step: ``_MODULE_KEYS_UNTIMED``)."""

    label: str
    net: Any
    datamodule: Any
    module: dict[str, Any]


def config_net(config: str | Path, data_dir: str | Path) -> ConfigNet:
    """The net, DataModule and module arguments of ``config`` on the prepared ``data_dir``,
    linked as ``grip fit`` links them (``train.cli``): ``hops`` / ``max_agents`` from the
    data section (``LINKED_FROM_DATA``), ``history`` / ``future`` from the prepared data's
    manifest (``LINKED_FROM_MANIFEST``). The net's weights are fresh (the cost does not
    depend on them)."""
    from grip_lightning.data import ScenesDataModule
    from grip_lightning.models.registry import build_net
    from grip_lightning.train.cli import LINKED_FROM_DATA, LINKED_FROM_MANIFEST

    cfg = read_config(config)
    data = {k: v for k, v in (cfg.get("data") or {}).items() if k != "data_dir"}
    try:
        dm = ScenesDataModule(str(data_dir), **data)
        init = dict(cfg["model"]["net"].get("init_args") or {})
        init.update({k: dm.hparams[k] for k in LINKED_FROM_DATA})
        init.update({k: getattr(dm, k) for k in LINKED_FROM_MANIFEST})
        net = build_net({"class_path": cfg["model"]["net"]["class_path"], "init_args": init})
    except (TypeError, ValueError) as e:
        raise BenchError(f"config: {config}: {e}") from None
    module = {k: v for k, v in cfg["model"].items() if k not in _MODULE_KEYS_UNTIMED}
    return ConfigNet(config_label(config), net, dm, module)


def _dir_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def _remove_own(folder: Path, own: Path) -> None:
    """Remove ``folder``, which bench made directly inside its own temporary folder ``own``
    (a ``mkdtemp``); anything else, a link included, is refused: bench never deletes a
    path a user gave it."""
    folder, own = Path(folder), Path(own)
    if folder.is_symlink() or folder.parent != own or \
            Path(os.path.realpath(folder)).parent != Path(os.path.realpath(own)):
        raise AssertionError(f"bench: refusing to remove {folder} (not inside its own "
                             f"temporary folder {own})")
    shutil.rmtree(folder)


def bench_prepare(raw: str, repeats: int) -> list[dict[str, Any]]:
    """Full training set + test input, from raw text to Parquet, forced rebuild each time
    (each into a fresh folder inside bench's own temporary one, removed after)."""
    from grip_lightning.prep import apolloscape

    times = []
    with tempfile.TemporaryDirectory(prefix="grip-bench-") as tmp:
        own = Path(tmp)
        for i in range(repeats + 1):
            out = own / f"run{i}"
            t0 = time.perf_counter()
            apolloscape.prepare(raw, out, progress=False, force=True)
            dt = time.perf_counter() - t0
            if i > 0:  # the first run is the warm-up
                times.append(dt)
            size = _dir_bytes(out / "apolloscape")
            _remove_own(out, own)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    med = statistics.median(times)
    return [
        {"metric": "prepare wall (s, median)", "ours": round(med, 3),
         "authors": AUTHORS["prepare_seconds"], "speedup": None},
        {"metric": "prepare output (MB)", "ours": round(size / 1e6, 2),
         "authors": AUTHORS["prepare_output_mb"], "speedup": None},
        {"metric": "prepare peak RSS (MB)", "ours": round(peak_mb, 1), "authors": None,
         "speedup": None},
    ]


class _TrainLoop:
    """Training steps of ``module`` (forward + loss + backward + Adam, the optimizer
    training uses) on batches its DataModule serves (collate included; on a GPU each batch
    is moved there, as Lightning does, and a run's time waits for the GPU).

    Every run starts at the first batch of the same epoch (the sampler's order and each
    batch's augmentation depend only on the seed and the epoch), so every run, the counted
    one included, takes the same batches: the counted FLOPs are those of each timed run."""

    def __init__(self, module: Any, dm: Any, device: Any) -> None:
        self.module = module.to(device)
        self.opt = module.configure_optimizers()  # fused Adam
        self.loader, self.device = dm.train_dataloader(), device
        if len(self.loader) == 0:
            raise BenchError(f"{dm.data_dir}: no training batch (an empty train split?)")
        self.batch_size = int(dm.hparams.batch_size)
        self.mflop = 0.0  # counted MFLOP a scene (``count``), over this many scenes:
        self.counted_scenes = 0

    def _batches(self) -> Any:
        while True:  # the epoch from its start, again if a run outlasts it
            yield from self.loader

    def _steps(self, n: int) -> int:
        scenes, batches = 0, self._batches()
        for _ in range(n):
            batch = next(batches)
            if self.device.type != "cpu":
                batch = batch.to(self.device)
            loss = self.module.training_loss(batch)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            scenes += int(batch.pos.shape[0])
        return scenes

    def run(self, n: int) -> tuple[int, float]:
        """``n`` steps: (scenes, seconds)."""
        from grip_lightning.util.device import synchronize

        t0 = time.perf_counter()
        scenes = self._steps(n)
        synchronize(self.device)
        return scenes, time.perf_counter() - t0

    def count(self, n: int) -> None:
        """``n`` steps under ``FlopCounterMode``: MFLOP a scene of forward + loss +
        backward (Adam's update counts none)."""
        scenes = [0]

        def steps() -> None:
            scenes[0] = self._steps(n)

        self.mflop = flops.counted(steps) / max(scenes[0], 1) / 1e6
        self.counted_scenes = scenes[0]


def _train_loops(folder: Path, config: str | Path, device: Any) -> dict[str, _TrainLoop]:
    """The ``train`` part's two nets on the prepared ``folder``, each seeded alike: the
    paper-size GRIP++ at batch 64 (``rotate_p`` 0.5, ``make train``'s loss) and
    ``config``'s net with its own DataModule and loss (:func:`config_net`)."""
    import torch

    from grip_lightning.data import ScenesDataModule
    from grip_lightning.models import GripPP
    from grip_lightning.train.module import GripModule

    dm = ScenesDataModule(str(folder), batch_size=64, rotate_p=0.5)
    torch.manual_seed(0)
    loops = {PAPER: _TrainLoop(GripModule(GripPP(), loss=TRAIN_LOSS), dm, device)}
    torch.manual_seed(0)
    c = config_net(config, folder)
    loops[c.label] = _TrainLoop(GripModule(c.net, **c.module), c.datamodule, device)
    return loops


def bench_train(raw: str, repeats: int, steps: int = 20, device: Any = None,
                config: str | Path = DEFAULT_CONFIG, data: str | Path | None = None,
                warmup: int = 3) -> list[dict[str, Any]]:
    """Training throughput of two nets, taking turns each repeat (one sitting for both):
    the paper-size GRIP++ (``GripPP()``'s defaults: r 30, trainable graph) at batch 64,
    ``rotate_p`` 0.5, and the net ``make train`` trains (``config``: its ``model.net``, data
    section and loss, history / future / hops / max_agents linked in as ``grip fit`` links
    them, :func:`config_net`) at the config's batch size. Forward + loss + backward + Adam
    step, batches served by the DataModule (collate included; on a GPU each batch is moved
    there, as Lightning does, and the time waits for the GPU). ``data``: a prepared folder
    instead of ``raw``.

    The paper-size net's loss is ``make train``'s (``TRAIN_LOSS``, the config's
    ``model.loss``): which predictions a step must make depends on it
    (``GripModule.loss_horizon``). Each row's FLOPs: counted over one extra run of
    ``steps`` steps after the warm-up (the batches of each timed run, ``_TrainLoop``),
    per scene; its GFLOP/s is that times its scenes/s."""
    import torch

    device = torch.device(device or "cpu")
    if device.type == "cuda":
        torch.set_float32_matmul_precision("high")  # as grip fit on a GPU (train/cli.py)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(data) if data is not None else _prepared(raw, tmp)
        loops = _train_loops(folder, config, device)
        losses = {name: loop.module.hparams.loss for name, loop in loops.items()}
        for loop in loops.values():
            loop.run(warmup)
        for loop in loops.values():
            loop.count(steps)
        rates: dict[str, list[float]] = {name: [] for name in loops}
        probes = {name: MatmulProbe(device) for name in loops}
        for _ in range(repeats):
            for name, loop in loops.items():
                scenes, dt = loop.run(steps)
                rates[name].append(scenes / dt)
                probes[name].sample()
    rows = []
    for name, loop in loops.items():
        med = statistics.median(rates[name])
        rows.append({"metric": f"train scenes/s ({name}, batch {loop.batch_size}, "
                               f"{losses[name]})",
                     "ours": round(med, 1),
                     "authors": AUTHORS["train_scenes_per_s"] if name == PAPER else None,
                     "speedup": None, **flops.rate(loop.mflop, med),
                     "matmul_during": probes[name].gflops(),
                     "note": f"{loop.mflop:.2f} MFLOP a scene, counted by FlopCounterMode "
                             f"over one run of the {steps} batches every timed run takes "
                             "(forward + loss + backward); GFLOP/s = that x scenes/s"})
    return rows


def bench_profile(raw: str, repeats: int, steps: int = 10,
                  config: str | Path = DEFAULT_CONFIG, data: str | Path | None = None,
                  warmup: int = 3, infer_batch: int = 128) -> list[dict[str, Any]]:
    """Where each net's time goes: ``steps`` training steps of the paper-size net and of
    ``config``'s (the ``train`` part's loops, the same batches), then one inference pass of
    each over the test split at ``infer_batch`` (the ``infer`` part's batch-128 row: collate,
    graph and forward), under ``torch.profiler``, their operators' self time sorted into
    groups (``experiments.op_profile``), what ran outside any operator the rest of the wall
    time. Two rows a net and kind: the profiled step's (or batch's) time with the groups'
    shares, and its matrix products' own rate (their counted FLOPs over their own time:
    what the ``train`` / ``infer`` row would reach if nothing else took time). ``repeats``
    is not used: one profiled run each, after ``warmup`` steps (a warm-up pass for
    inference; a profile's shares, not a median). On the CPU whatever ``--device`` says: the
    groups are CPU operators."""
    import torch

    from grip_lightning.data.contract import load_split
    from grip_lightning.experiments import op_profile

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(data) if data is not None else _prepared(raw, tmp)
        loops = _train_loops(folder, config, torch.device("cpu"))
        arrays = load_split(folder, "test")
        nets = _nets(None, config, folder, None)
    rows = []
    for name, loop in loops.items():
        loop.run(warmup)
        loop.count(steps)
        events, (scenes, wall) = _profiled(lambda loop=loop: loop.run(steps))
        rows.extend(_profile_rows("train", "step", f"{name}, batch {loop.batch_size}",
                                  op_profile.group_self_times(events, steps, wall * 1e6),
                                  loop.mflop, scenes))
    for name, by in nets.items():
        p = by["32"]

        def whole(p: Any = p) -> None:
            for _ in p.iter_split(arrays, infer_batch):
                pass

        whole()
        mflop, _ = _split_mflop(p, arrays, infer_batch)
        batches = -(-arrays.num_scenes // infer_batch)
        with _kernels_recorded():
            events, wall = _profiled(lambda whole=whole: _timed(whole))
        rows.extend(_profile_rows("infer", "batch", f"{name}, batch {infer_batch}",
                                  op_profile.group_self_times(events, batches, wall * 1e6),
                                  mflop, arrays.num_scenes))
    return rows


def _profiled(run: Callable[[], T]) -> tuple[list[tuple[str, float]], T]:
    """``run()`` under ``torch.profiler`` (CPU): each operator's (name, self time in µs)
    and what ``run`` returned."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        out = run()
    return [(e.key, e.self_cpu_time_total) for e in prof.key_averages()], out


@contextlib.contextmanager
def _kernels_recorded() -> Any:
    """While an inference pass is profiled: grip's C kernels, which inference calls
    straight through ctypes (``native.call``; no torch operator around them without
    autograd), as profiler events named ``grip::KERNEL``, so that their time counts as
    theirs and not as outside any operator."""
    from torch.profiler import record_function

    from grip_lightning.models.fast import native

    plain = native.call

    def recorded(kernel: str, *args: Any) -> None:
        with record_function(f"grip::{kernel}"):
            plain(kernel, *args)

    native.call = recorded
    try:
        yield
    finally:
        native.call = plain


def _profile_rows(kind: str, unit: str, label: str, prof: Any, mflop: float,
                  scenes: int) -> list[dict[str, Any]]:
    """The profile part's two rows of one net: the profiled ``unit``'s time with its
    groups' shares, and the products' share of it with their own rate (``mflop`` a scene,
    over ``scenes``)."""
    products_s = prof.group_us["matrix products"] / 1e6
    one, many = ("batch", "batches") if kind == "infer" else ("step", "steps")
    what = (many if prof.steps > 1 else one) + (" of the test split" if kind == "infer" else "")
    return [{"metric": f"{kind} {unit} ms ({label}, profiled)",
             "ours": round(prof.step_ms(), 2), "authors": None, "speedup": None,
             "note": f"time over {prof.steps} {what}: {prof.describe()}"},
            {"metric": f"{kind} products, % of the {unit} ({label})",
             "ours": round(100 * prof.share("matrix products"), 1), "authors": None,
             "speedup": None,
             **flops.rate(mflop, scenes / products_s if products_s else 0.0),
             "note": f"ours: their % of the {unit}; GFLOP/s: the counted FLOPs over the "
                     f"products' own time, the {kind} row's ceiling if nothing else took "
                     "time"}]


def _prepared(raw: str, tmp: str) -> Path:
    from grip_lightning.prep import apolloscape

    apolloscape.prepare(raw, tmp, progress=False)
    return Path(tmp) / "apolloscape"


def _predictor(ckpt: str | None, device: Any = None, precision: str = "32"):  # noqa: ANN202
    """The trained model when given, else a fresh paper-size GRIP++ (``GripPP()``; same
    cost), on ``device`` (default the CPU) in ``precision``."""
    import torch

    from grip_lightning.deploy.predictor import Predictor
    from grip_lightning.models import GripPP

    if ckpt:
        p = Predictor.from_checkpoint(ckpt, device=device)
    else:
        torch.manual_seed(0)
        p = Predictor(GripPP(), name="grip_pp", device=device)
    p.precision = precision
    return p


def _config_predictors(config: str | Path, folder: Path, device: Any = None,
                       precisions: Sequence[str] = ("32",)) -> dict[str, Any]:
    """A Predictor of the net of ``config`` (:func:`config_net`, fresh weights: same cost)
    with the config's graph, for each of ``precisions`` (the same weights)."""
    import copy

    import torch

    from grip_lightning.deploy.predictor import Predictor

    torch.manual_seed(0)
    c = config_net(config, folder)
    return {prec: Predictor(copy.deepcopy(c.net), graph=c.datamodule.graph, name=c.label,
                            device=device, precision=prec) for prec in precisions}


def _nets(ckpt: str | None, config: str | Path, folder: Path, device: Any,
          precisions: Sequence[str] = ("32",)) -> dict[str, dict[str, Any]]:
    """net name -> precision -> Predictor: the paper-size net (``--ckpt``'s in its place)
    and the net of ``config``."""
    first = {prec: _predictor(ckpt, device, prec) for prec in precisions}
    return {CHECKPOINT if ckpt else PAPER: first,
            config_label(config): _config_predictors(config, folder, device, precisions)}


def _split_mflop(p: Any, arrays: Any, batch_size: int) -> tuple[float, str]:
    """MFLOP a scene of ``p`` over the test split at ``batch_size`` (collate + graph +
    forward, as timed), and how it was counted: every scene at batch > 1 (one forward a
    batch, as the timed pass), else the ``B1_FLOP_SCENES`` scenes spread over the split."""
    import numpy as np

    n = arrays.num_scenes
    if batch_size > 1 or n <= B1_FLOP_SCENES:
        how = f"one forward of each batch of the {n} test scenes"
    else:
        keep = np.zeros(n, dtype=bool)
        keep[np.linspace(0, n - 1, B1_FLOP_SCENES).round().astype(int)] = True
        arrays, n = arrays.select_scenes(keep), int(keep.sum())
        how = f"the forwards of {n} test scenes spread over the split"

    def whole() -> None:
        for _ in p.iter_split(arrays, batch_size):
            pass

    with _products_counted(p):
        return flops.counted(whole) / n / 1e6, how


def bench_infer(raw: str, repeats: int, ckpt: str | None = None, device: Any = None,
                precision: str = "32", config: str | Path = DEFAULT_CONFIG,
                data: str | Path | None = None) -> list[dict[str, Any]]:
    """Inference time per 1000 predicted (scored) objects on the test split, at batch 1
    (one scene per call) and batch 128; collate + graph + forward, as ``grip predict``
    (on a GPU: the forward there, the forecast back in host memory). Two nets, taking
    turns each repeat: the paper-size GRIP++ (``--ckpt``'s net in its place) and the net of
    ``config`` (``make train``'s, fresh weights). ``data``: a prepared folder instead of
    ``raw``.

    Each row's FLOPs (:func:`_split_mflop`, counted in float32) per scene; its GFLOP/s is
    that times its scenes/s. A mixed ``precision`` is timed in turns with float32 (the same
    weights; every repeat runs each once, so their ratio is of one sitting) and checked
    against it on the same split: the largest forecast difference and the change of the
    official WSADE (with ``--ckpt``, a trained model's; a fresh net's forecasts are not
    meaningful ones), for the first net."""
    from grip_lightning.data.contract import load_split

    precisions = ("32",) if precision == "32" else ("32", precision)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(data) if data is not None else _prepared(raw, tmp)
        arrays = load_split(folder, "test")
        nets = _nets(ckpt, config, folder, device, precisions)
    variants = {(name, prec): p for name, by in nets.items() for prec, p in by.items()}
    first = next(iter(nets))  # the net the authors' stored figures stand beside
    objects = int(arrays.scored.sum())
    rows = []
    for bs, key in ((1, "infer_s_per_1000_b1"), (128, "infer_s_per_1000_b128")):
        probes = {key: MatmulProbe(device) for key in variants}
        per = _seconds_per_1000(variants, arrays, bs, repeats, probes)
        for name, by in nets.items():
            mflop, how = _split_mflop(by["32"], arrays, bs)
            for prec in by:
                seconds = per[name, prec] * objects / 1000  # the whole split
                note = (f"{mflop:.2f} MFLOP a scene, counted by FlopCounterMode over {how}"
                        f"{' (in float32)' if prec != '32' else ''}; GFLOP/s = that x "
                        "scenes/s")
                if prec != "32":
                    note = f"speed-up over float32, in turns in this run; {note}"
                rows.append({"metric": f"infer s/1000 objects ({name}, batch {bs}"
                                       + ("" if prec == "32" else f", {prec}") + ")",
                             "ours": round(per[name, prec], 4),
                             "authors": AUTHORS[key] if (name, prec) == (first, "32") else None,
                             "speedup": None if prec == "32" else
                             round(per[name, "32"] / per[name, prec], 2),
                             **flops.rate(mflop, arrays.num_scenes / seconds),
                             "matmul_during": probes[name, prec].gflops(), "note": note})
    if precision != "32":
        by = nets[first]
        rows.extend(_against_float32(by[precision], by["32"], arrays, precision))
    return rows


def _against_float32(p: Any, ref: Any, arrays: Any, precision: str) -> list[dict[str, Any]]:
    """``p`` (a mixed precision) against ``ref`` (the same weights in float32) on
    ``arrays``: the largest forecast gap over scored objects, and the WSADE change."""
    from grip_lightning.eval.evaluate import evaluate_predictor

    gap = max(float((a.pred - b.pred)[a.batch.scored].abs().max())
              for a, b in zip(p.iter_split(arrays), ref.iter_split(arrays), strict=True))
    d = evaluate_predictor(p, arrays).metrics["wsade"] - \
        evaluate_predictor(ref, arrays).metrics["wsade"]
    return [{"metric": f"infer {precision}: max |forecast - float32's| m", "ours": round(gap, 4),
             "authors": None, "speedup": None},
            {"metric": f"infer {precision}: test WSADE - float32's", "ours": round(d, 5),
             "authors": None, "speedup": None}]


def _seconds_per_1000(predictors: dict[Any, Any], arrays: Any, batch_size: int,
                      repeats: int, probes: dict[Any, MatmulProbe] | None = None
                      ) -> dict[Any, float]:
    """Median seconds per 1000 predicted (scored) objects of each predictor over the whole
    split, ``batch_size`` scenes per call (collate + graph + forward): a warm-up pass of
    each, then ``repeats`` rounds in which each runs once in turn (one sitting for all).
    ``probes``: a predictor's probe is sampled after each of its passes."""
    def whole(p: Any) -> None:
        for _ in p.iter_split(arrays, batch_size):
            pass

    for p in predictors.values():
        whole(p)
    times: dict[Any, list[float]] = {name: [] for name in predictors}
    for _ in range(repeats):
        for name, p in predictors.items():
            times[name].append(_timed(lambda p=p: whole(p)))
            if probes is not None and name in probes:
                probes[name].sample()
    objects = int(arrays.scored.sum())
    return {n: statistics.median(t) / objects * 1000 for n, t in times.items()}


#: GRIP (the ablation's B1, configs/ngsim_grip.yaml) as GripPP switches
GRIP_B1 = {"input": "position", "batchnorm": False, "rnn": "lstm", "num_blocks": 10,
           "decoder_residual": False, "trainable_graph": False, "num_seq2seq": 1, "r": 2}
NGSIM_RAW = "../shared/data/ngsim_us101_subset/us101_subset.csv.gz"


def bench_models(raw: str, repeats: int, ngsim_raw: str = NGSIM_RAW) -> list[dict[str, Any]]:
    """The paper's computation-time table: CS-LSTM, GRIP and GRIP++ inference per 1000
    predicted objects at batch 1 and 128, on the same NGSIM test scenes in one run (fresh
    nets: the cost does not depend on the weights), and each model's time as a ratio to
    CS-LSTM's, as the paper prints it (same run, so the ratio is meaningful)."""
    import torch

    from grip_lightning.data.contract import load_split
    from grip_lightning.data.graph import GraphConfig
    from grip_lightning.deploy.predictor import Predictor
    from grip_lightning.models import CSLSTM, GripPP
    from grip_lightning.prep import ngsim

    with tempfile.TemporaryDirectory() as tmp:
        ngsim.prepare([ngsim_raw], tmp, progress=False)
        arrays = load_split(Path(tmp) / "ngsim", "test")
    h, f = arrays.history, arrays.steps - arrays.history
    torch.manual_seed(0)
    nets = {"CS-LSTM": CSLSTM(history=h, future=f),
            "GRIP": GripPP(history=h, future=f, max_agents=32, **GRIP_B1),
            "GRIP++": GripPP(history=h, future=f, max_agents=32)}
    per: dict[tuple[str, int], float] = {}
    graph = GraphConfig(d_close=7.62, max_agents=32)  # configs/ngsim_grip_pp.yaml's
    for name, net in nets.items():
        p = Predictor(net, graph=graph, name=name)
        for bs in (1, 128):
            per[name, bs] = _seconds_per_1000({name: p}, arrays, bs, repeats)[name]
    return [{"metric": f"NGSIM {name} s/1000 obj, batch {bs}",
             "ours": round(per[name, bs], 4), "authors": None,
             "speedup": None if name == "CS-LSTM" else round(per["CS-LSTM", bs] / per[name, bs],
                                                             1)}
            for bs in (128, 1) for name in nets]


def _scene_of(arrays: Any, agents: int) -> Any:
    """A Polars history frame of one real scene with exactly ``agents`` agents: a real scene of
    that size if there is one, else real scenes side by side (200 m apart) cut to size; with
    each agent's ``length`` and ``width`` where the data has them (a size net reads them)."""
    import numpy as np
    import polars as pl

    arrays = arrays.with_history_only()  # every agent has observed rows
    sizes = arrays.sizes
    order = [int(i) for i in np.flatnonzero(sizes == agents)[:1]] or \
        [int(i) for i in np.argsort(-sizes)]
    parts, total = [], 0
    for k, s in enumerate(order):
        lo, hi = arrays.offsets[s], arrays.offsets[s + 1]
        take = min(hi - lo, agents - total)
        h = arrays.history
        for a in range(lo, lo + take):
            t = np.flatnonzero(arrays.valid[a, :h])
            rows = {"agent_id": np.full(len(t), total + a - lo, np.int64), "frame": t,
                    "agent_type": np.full(len(t), arrays.agent_type[a]),
                    "x": arrays.pos[a, t, 0].astype(np.float64) + 200.0 * k,
                    "y": arrays.pos[a, t, 1].astype(np.float64)}
            if arrays.agent_size is not None:
                rows["length"] = np.full(len(t), float(arrays.agent_size[a, 0]))
                rows["width"] = np.full(len(t), float(arrays.agent_size[a, 1]))
            parts.append(pl.DataFrame(rows))
        total += take
        if total >= agents:
            break
    return pl.concat(parts)


def bench_latency(raw: str, repeats: int, ckpt: str | None = None, device: Any = None,
                  config: str | Path = DEFAULT_CONFIG, data: str | Path | None = None
                  ) -> list[dict[str, Any]]:
    """On-line latency of ``Predictor.predict`` (rows in -> futures out) for one scene of
    12 and of 120 agents, for the paper-size GRIP++ (``--ckpt``'s net in its place) and the
    net of ``config`` (``make train``'s, fresh weights). ``data``: a prepared folder
    instead of ``raw``.

    Each row gives the call's counted FLOPs (one call under FlopCounterMode) and the rate
    they ran at at the median, to set beside the run's 1024^2 matmul rate: how much of a
    latency is arithmetic, and how much is the per-op overhead of small products."""
    from grip_lightning.data.contract import load_split

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(data) if data is not None else _prepared(raw, tmp)
        arrays = load_split(folder, "train")
        nets = _nets(ckpt, config, folder, device)
    rows = []
    for name, by in nets.items():
        p = by["32"]
        for agents in (12, 120):
            scene = _scene_of(arrays, agents)
            mflop = _counted_mflop(p, scene)  # (its calls run the op-by-op products)
            for _ in range(20):  # then warm again: the C calls' threads, caches, buffers
                p.predict(scene)
            times, probe = [], MatmulProbe(device)
            for i in range(max(repeats, 5) * 20):
                t0 = time.perf_counter()
                p.predict(scene)
                times.append(time.perf_counter() - t0)
                if i % 20 == 19:  # then one call untimed: the product left the caches cold
                    probe.sample()
                    p.predict(scene)
            med, fastest = statistics.median(times), min(times)
            rows.append({"metric": f"latency ms ({name}, 1 scene, {agents} agents)",
                         "ours": round(med * 1000, 2), "authors": None, "speedup": None,
                         **flops.rate(mflop, 1 / med), "matmul_during": probe.gflops(),
                         "note": f"{mflop:.1f} MFLOP a call, counted by FlopCounterMode over "
                                 f"one call; GFLOP/s at the median; fastest of {len(times)} "
                                 f"calls {fastest * 1000:.2f} ms; {_latency_path(p)}"})
    return rows


@contextlib.contextmanager
def _products_counted(p: Any) -> Any:
    """While FLOPs are counted: the one-scene path's fused Seq2Seq call runs its products
    in C, where FlopCounterMode cannot see them, so ``p``'s one-scene path runs them as
    its step-by-step torch products instead (the same arithmetic)."""
    lean = p.lean()
    fused = lean.sgemm if lean is not None else None
    if lean is not None:
        lean.sgemm = None
    try:
        yield
    finally:
        if lean is not None:
            lean.sgemm = fused


def _counted_mflop(p: Any, scene: Any) -> float:
    """MFLOP of one ``p.predict(scene)``, counted by FlopCounterMode."""
    with _products_counted(p):
        return flops.counted(lambda: p.predict(scene)) / 1e6


def _latency_path(p: Any) -> str:
    """Which code answered ``p.predict``: the one-scene path (its Seq2Seq and each block as
    one C call, or op by op where torch has no MKL ``sgemm_``) or the batch path."""
    lean = p.lean()
    if lean is None:
        return "the batch path"
    return "the one-scene path, its Seq2Seq and blocks " + (
        "in C calls (MKL sgemm_)" if lean.sgemm is not None else "op by op")


def bench_startup(raw: str, repeats: int) -> list[dict[str, Any]]:
    """Wall time of whole ``grip`` processes, as a user starts them: ``grip --help`` and
    ``grip prepare apolloscape`` on the full data when it is up to date (the verb's own work
    is then a fingerprint check, so what is left is imports and start-up)."""
    import subprocess
    import sys

    def wall(args: list[str]) -> float:
        times = []
        for i in range(repeats + 1):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "grip_lightning.cli", *args], check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            if i > 0:  # the first run warms the page cache
                times.append(time.perf_counter() - t0)
        return statistics.median(times)

    with tempfile.TemporaryDirectory() as tmp:
        prep = ["prepare", "apolloscape", "--raw", raw, "--out", tmp, "--quiet"]
        subprocess.run([sys.executable, "-m", "grip_lightning.cli", *prep], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        rows = [("start-up s: grip --help", ["--help"]),
                ("start-up s: prepare (up to date)", prep),
                ("start-up s: prepare --force", [*prep, "--force"])]
        return [{"metric": name, "ours": round(wall(args), 3), "authors": None,
                 "speedup": None} for name, args in rows]


def matmul_peak_gflops(n: int = 1024, repeats: int = 20, device: Any = None) -> float:
    """The float32 matrix-multiply rate of ``device`` (default this CPU, at the current
    thread count; on a GPU under the run's matmul precision), best of runs."""
    probe = MatmulProbe(device, n)
    probe.rate(3)  # warm-up
    return probe.rate(repeats)


class MatmulProbe:
    """The 1024² matmul rate sampled between a row's own timed runs (``sample``: the best of
    ``burst`` products, about 15 ms each on 2 threads of this CPU), so that the row's
    fraction of it is of the same minutes: this host's speed drifts up to 2x within
    minutes, and a run's single matmul figure is taken after its rows, minutes later
    (docs/performance.md). ``gflops``: the median of the samples, as a row is the median of
    its runs."""

    def __init__(self, device: Any = None, n: int = 1024, burst: int = 3) -> None:
        import torch

        self.device = torch.device(device or "cpu")
        self.n, self.burst = n, burst
        self.a = torch.randn(n, n, device=self.device)
        self.b = torch.randn(n, n, device=self.device)
        self.samples: list[float] = []

    def rate(self, burst: int) -> float:
        """GFLOP/s of the fastest of ``burst`` products, not recorded."""
        from grip_lightning.util.device import synchronize

        def mm() -> None:
            self.a @ self.b
            synchronize(self.device)

        return 2 * self.n**3 / min(_timed(mm) for _ in range(burst)) / 1e9

    def sample(self) -> None:
        self.samples.append(self.rate(self.burst))

    def gflops(self) -> float | None:
        return round(statistics.median(self.samples), 1) if self.samples else None


def _timed(fn) -> float:  # noqa: ANN001
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def bench_flops(raw: str, repeats: int, ckpt: str | None = None) -> list[dict[str, Any]]:
    """Counted FLOPs per scene (torch.utils.flop_counter) for inference and for a training
    step, and the achieved fraction of the measured matmul peak."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from grip_lightning.data.datamodule import ScenesDataModule
    from grip_lightning.models import GripPP
    from grip_lightning.train.module import GripModule

    with tempfile.TemporaryDirectory() as tmp:
        data = _prepared(raw, tmp)
        dm = ScenesDataModule(str(data), batch_size=64, rotate_p=0.5)
        train_batches = [b for _, b in zip(range(10), dm.train_dataloader(), strict=False)]
        test = dm.arrays("test")
    p = _predictor(ckpt)
    batch = p.collator(test)(list(range(min(128, test.num_scenes))))
    with FlopCounterMode(display=False) as fc:
        p.predict_batch(batch)
    infer_flops = fc.get_total_flops() / batch.pos.shape[0]
    t_inf = statistics.median(_timed(lambda: p.predict_batch(batch)) for _ in range(repeats))
    torch.manual_seed(0)
    module = GripModule(GripPP(), loss=TRAIN_LOSS)
    opt = module.configure_optimizers()

    def step(b: Any) -> None:
        loss = module.training_loss(b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    with FlopCounterMode(display=False) as fc:
        for b in train_batches:
            step(b)
    scenes = sum(b.pos.shape[0] for b in train_batches)
    train_flops = fc.get_total_flops() / scenes
    t_train = statistics.median(
        _timed(lambda: [step(b) for b in train_batches]) for _ in range(repeats))
    peak = matmul_peak_gflops()
    achieved_inf = infer_flops * batch.pos.shape[0] / t_inf / 1e9
    achieved_train = train_flops * scenes / t_train / 1e9
    return [
        {"metric": "matmul peak GFLOP/s (1024^2)", "ours": round(peak, 1), "authors": None,
         "speedup": None},
        {"metric": "MFLOP/scene inference", "ours": round(infer_flops / 1e6, 2),
         "authors": None, "speedup": None},
        {"metric": "MFLOP/scene train step", "ours": round(train_flops / 1e6, 2),
         "authors": None, "speedup": None},
        {"metric": "inference % of matmul peak", "ours": round(100 * achieved_inf / peak, 1),
         "authors": None, "speedup": None},
        {"metric": "training % of matmul peak", "ours": round(100 * achieved_train / peak, 1),
         "authors": None, "speedup": None},
    ]


#: How the ``compile`` part compiles the plain model (``backend="torch"``): dynamic shapes
#: from the first call (scenes hold any number of agents, so B, N and the real-agent count
#: M vary; sizes 0 and 1 are still specialised, so batch 1 and one-agent scenes add
#: graphs), and the GRUs traced into the graph (Dynamo otherwise leaves them eager behind a
#: graph break). Hitting the recompile limit raises, so the part reports a failure instead
#: of timing the eager code Dynamo would fall back to. ``nonzero`` (the data-dependent M)
#: splits the graph: tracing through it (``capture_dynamic_output_shape_ops``) fails in
#: training (AOTAutograd's cumsum backward guards on the unbacked size) and, in inference,
#: inductor then miscompiles the decoder (every future step equal to the last: 97 m off,
#: torch 2.13), which the part's own comparison with (a) caught.
COMPILE_DYNAMO = {"allow_rnn": True, "fail_on_recompile_limit_hit": True}
#: Largest forecast difference (m) from the fused path that still counts as the same model
GAP_TOLERANCE = 1e-3
FUSED, PLAIN, COMPILED = "fused (a)", "plain torch (b)", "torch.compile (c)"


def bench_compile(raw: str, repeats: int, data: str | Path | None = None,
                  net: dict[str, Any] | None = None, compiler: Any = None,
                  steps: int = 8, b1_scenes: int = 64, b128_scenes: int = 256,
                  ) -> list[dict[str, Any]]:
    """``torch.compile`` against the fused kernels, in one run: the default GRIP++ (a), the
    same net and weights on plain torch ops (b, ``backend="torch"``) and ``torch.compile``
    of (b) (c). Training: ``steps`` real batches of 64, forward + loss + backward + Adam;
    inference: the first ``b128_scenes`` / ``b1_scenes`` test scenes at batch 128 / 1. The
    batches are collated beforehand (the collate is the same for every variant, so the
    ratios are of the model's cost alone) and the variants take turns each repeat, so the
    host's drift hits them alike.

    Each variant's first pass is a warm-up; (c)'s, with a cold compile cache, is where it
    compiles: its compile time is that pass less a steady one, reported apart. Ratios are
    speeds relative to (a), from this run's figures. A failed compile (no C++ compiler, an
    untraceable op, the recompile limit) is a labelled row. ``data``: a prepared folder
    instead of ``raw``; ``net``: GripPP arguments; ``compiler``: module -> compiled module
    (default ``torch.compile(m, dynamic=True)``, inductor)."""
    import copy

    import torch
    from torch._inductor.runtime.cache_dir_utils import temporary_cache_dir

    from grip_lightning.data import ScenesDataModule
    from grip_lightning.deploy.predictor import Predictor
    from grip_lightning.models import GripPP
    from grip_lightning.train.module import GripModule

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(data) if data is not None else _prepared(raw, tmp)
        dm = ScenesDataModule(str(folder), batch_size=64, rotate_p=0.5)
        train_batches = [x for _, x in zip(range(steps), dm.train_dataloader(), strict=False)]
        test = dm.arrays("test")  # the history-only layout, as the Predictor lays it out
    torch.manual_seed(0)
    fused = GripPP(**(net or {}))
    plain = GripPP(**{**fused.init_args, "backend": "torch"})
    plain.load_state_dict(fused.state_dict())

    def compiled(model: torch.nn.Module) -> Any:
        return compiler(model) if compiler else torch.compile(model, dynamic=True)

    def trainer(model: torch.nn.Module, compile_it: bool = False) -> Any:
        module = GripModule(copy.deepcopy(model), loss=TRAIN_LOSS)
        opt = module.configure_optimizers()
        if compile_it:
            module.net = compiled(module.net)

        def train_pass() -> None:
            for x in train_batches:
                loss = module.training_loss(x)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        return train_pass

    # one compiled predictor for both batch sizes, as a process serving both would hold
    predictors = {FUSED: Predictor(copy.deepcopy(fused)), PLAIN: Predictor(copy.deepcopy(plain)),
                  COMPILED: Predictor(compiled(copy.deepcopy(plain)))}
    collate = predictors[FUSED].collator(test)
    infer = {bs: [collate(list(range(lo, min(lo + bs, n)))) for lo in range(0, n, bs)]
             for bs, n in ((128, min(b128_scenes, test.num_scenes)),
                           (1, min(b1_scenes, test.num_scenes)))}
    work = {"train": ({FUSED: trainer(fused), PLAIN: trainer(plain),
                       COMPILED: trainer(plain, compile_it=True)},
                      sum(x.pos.shape[0] for x in train_batches))}
    for bs, batches in infer.items():
        work[f"infer b{bs}"] = (
            {k: (lambda p=p, bb=batches: [p.predict_batch(x) for x in bb])
             for k, p in predictors.items()},
            int(sum(int(x.scored.sum()) for x in batches)))

    # forecasts compared with (a): the first batch of 128, and every batch-1 graph
    checks = {"infer b128": infer[128][:1], "infer b1": infer[1]}
    rows: list[dict[str, Any]] = []
    gaps: list[float] = []
    torch.compiler.reset()  # nothing compiled before counts, nothing of ours stays after
    try:
        with tempfile.TemporaryDirectory() as cache, temporary_cache_dir(cache):
            for name, (passes, count) in work.items():
                with torch._dynamo.config.patch(**COMPILE_DYNAMO):
                    raced = _race(passes, repeats, COMPILED)
                    rows.extend(_compile_rows(name, count, *raced))
                    if name in checks and COMPILED not in raced[2]:
                        gaps += [_max_gap(predictors[FUSED], predictors[COMPILED], x)
                                 for x in checks[name]]
    finally:
        torch.compiler.reset()
    gap: dict[str, Any] = {"ours": float(f"{max(gaps):.2g}") if gaps else "n/a"}
    if gaps and max(gaps) > GAP_TOLERANCE:
        gap["note"] = "(c) computes another function: its figures do not count"
    rows.append({"metric": "compiled (c) vs fused: max |pred diff| m", "authors": None,
                 "speedup": None, **gap})
    return rows


def _max_gap(p: Any, q: Any, batch: Any) -> float:
    """Largest difference (m) between two predictors' forecasts of the batch's agents."""
    mask = batch.agent_mask
    return float((p.predict_batch(batch)[mask] - q.predict_batch(batch)[mask]).abs().max())


def _race(passes: dict[str, Any], repeats: int, fallible: str
          ) -> tuple[dict[str, float], dict[str, float], dict[str, str], tuple[int, int]]:
    """One warm-up pass of each variant, then ``repeats`` rounds in which every variant runs
    once in turn. Returns first-pass times, median steady times, the failures of the
    ``fallible`` variant (any other's error is raised), and the graphs Dynamo compiled in
    the warm-up and in the timed passes."""
    from torch._dynamo.utils import counters

    from grip_lightning.deploy.errors import first_line

    first: dict[str, float] = {}
    times: dict[str, list[float]] = {}
    failed: dict[str, str] = {}
    graphs = [0, 0]

    def attempt(name: str, phase: int) -> float | None:
        before = counters["stats"]["unique_graphs"]
        try:
            return _timed(passes[name])
        except Exception as e:  # torch.compile's errors (dynamo, inductor, gcc) share no base
            if name != fallible:
                raise
            failed[name] = first_line(e)
            return None
        finally:
            graphs[phase] += counters["stats"]["unique_graphs"] - before

    for name in passes:
        if (t := attempt(name, 0)) is not None:
            first[name], times[name] = t, []
    for _ in range(repeats):
        for name in [n for n in times if n not in failed]:
            if (t := attempt(name, 1)) is not None:
                times[name].append(t)
    steady = {n: statistics.median(t) for n, t in times.items() if n not in failed and t}
    return first, steady, failed, (graphs[0], graphs[1])


def _compile_rows(name: str, count: int, first: dict[str, float], steady: dict[str, float],
                  failed: dict[str, str], graphs: tuple[int, int]) -> list[dict[str, Any]]:
    """One setting's rows: each variant's steady figure and its speed relative to the fused
    path (a), then the compile time of (c)."""
    train = name == "train"

    def figure(seconds: float) -> float:
        return count / seconds if train else seconds / count * 1000

    unit = "train scenes/s b64" if train else f"infer s/1000 obj {name.split()[1]}"
    rows = []
    for variant in (FUSED, PLAIN, COMPILED):
        row: dict[str, Any] = {"metric": f"{unit}: {variant}", "authors": None,
                               "speedup": None}
        if variant in failed:
            row.update(ours="failed", note=failed[variant])
        else:
            row["ours"] = round(figure(steady[variant]), 1 if train else 4)
            if variant != FUSED:
                row["speedup"] = round(steady[FUSED] / steady[variant], 3)
        rows.append(row)
    compile_row: dict[str, Any] = {"metric": f"compile s: {name} (c)", "authors": None,
                                   "speedup": None}
    if COMPILED in failed:
        compile_row.update(ours="failed", note=failed[COMPILED])
    else:
        note = (f"first pass {first[COMPILED]:.1f} s = compile + one pass; "
                f"{graphs[0]} graph(s) compiled")
        if graphs[1]:
            note += f", {graphs[1]} more in the timed passes (their time includes compiling)"
        seconds = round(first[COMPILED] - steady[COMPILED], 1) + 0.0  # no "-0"
        compile_row.update(ours=seconds, note=note)
    return [*rows, compile_row]


PARTS = {"startup": bench_startup, "prepare": bench_prepare, "train": bench_train,
         "profile": bench_profile, "infer": bench_infer, "latency": bench_latency,
         "flops": bench_flops, "models": bench_models, "compile": bench_compile}
MODEL_PARTS = ("infer", "latency", "flops")
#: the parts that run on ``--device``; the others time the CPU (flops divides by the CPU's
#: matmul rate, models and compile are the CPU comparisons of their docs)
DEVICE_PARTS = ("train", "infer", "latency")
#: the parts that time the net of the config (``make train``'s) beside the paper-size one
CONFIG_PARTS = ("train", "profile", "infer", "latency")


def check_inputs(what: list[str], raw: str, ckpt: str | None = None,
                 ngsim_raw: str = NGSIM_RAW, config: str | Path = DEFAULT_CONFIG) -> None:
    """``BenchError`` before any part runs: an unknown part, or an input a requested part
    reads that is not there or not readable (else it would surface only when that part
    starts, minutes in)."""
    unknown = [w for w in what if w not in PARTS]
    if unknown:
        raise BenchError(f"part: {unknown[0]!r}: expected one of {', '.join(PARTS)}")
    needs = [("--raw", raw, "the raw ApolloScape folder",
              any(w != "models" for w in what)),
             ("--ngsim_raw", ngsim_raw, "the raw NGSIM file", "models" in what),
             ("--ckpt", ckpt, "a checkpoint or run folder",
              ckpt is not None and any(w in MODEL_PARTS for w in what)),
             ("--config", config, "the config whose net is timed beside the paper-size one",
              any(w in CONFIG_PARTS for w in what))]
    for flag, value, what_it_is, needed in needs:
        if needed and not Path(value).exists():
            raise BenchError(f"{flag}: {str(value)!r}: expected {what_it_is} (not found)")
    if any(w in CONFIG_PARTS for w in what):
        config_changes(config)  # a YAML config naming one of grip's nets


def check_json(path: str | None, inputs: Sequence[str | None] = ()) -> None:
    """``--json``: a path that can become a file (not a folder, no file in the way, a
    folder this user may write in) and is none of ``inputs`` (a checkpoint, the raw data):
    checked before the parts run, not after."""
    from grip_lightning.deploy.paths import OutPathError, check_out_apart, check_out_file

    if path is None:
        return
    try:
        check_out_file(path)
        check_out_apart(path, inputs)
    except OutPathError as e:
        raise BenchError(f"--json: {e}") from None


def write_json(path: str | Path, results: dict[str, Any]) -> Path:
    """``results`` as JSON at ``path``, whole or not at all (``util.atomic``)."""
    import json

    from grip_lightning.util.atomic import atomic_write

    text = json.dumps(results, indent=2) + "\n"  # a value JSON cannot hold fails before
    try:
        return atomic_write(path, lambda tmp: tmp.write_text(text))
    except OSError as e:
        raise BenchError(f"--json: {path}: cannot write ({e.strerror or e})") from None


def _shown(config: str | Path) -> str:
    """``config`` as the table names it: relative to the repository when inside it."""
    try:
        return str(Path(config).resolve().relative_to(DEFAULT_CONFIG.parents[1]))
    except ValueError:
        return str(config)


def describe_nets(ckpt: str | None, config: str | Path) -> dict[str, str]:
    """The table's line per net of the train / infer / latency rows: row name -> what it is."""
    changed = ", ".join(f"{k} {str(v).lower() if isinstance(v, bool) else v}"
                        for k, v in config_changes(config).items())
    batch = (read_config(config).get("data") or {}).get("batch_size", "the DataModule's")
    nets = {PAPER: "GripPP()'s defaults, the paper's final model: r 30, trainable graph "
                   "(train batch 64)"}
    if ckpt:
        nets[CHECKPOINT] = f"{ckpt} in the paper-size net's place (infer, latency)"
    nets[config_label(config)] = (f"{_shown(config)}'s net (make train's): "
                                  f"{changed or 'its class defaults'} (train batch {batch})")
    return nets


def run(what: list[str], raw: str, repeats: int = 5, threads: int = 2,
        ckpt: str | None = None, ngsim_raw: str = NGSIM_RAW, device: str | None = "cpu",
        precision: str = "32", config: str | Path = DEFAULT_CONFIG) -> dict[str, Any]:
    """The parts ``what``, in order; ``device``: where train / infer / latency run
    (``util.device.resolve_device``: ``auto`` is a GPU when torch sees one);
    ``precision``: the infer part's (``Predictor.precision``); ``config``: whose net
    train / infer / latency time beside the paper-size one (``make train``'s).

    The train / infer / latency rows' ``of_matmul``: their counted GFLOP/s over the 1024²
    matmul rate measured at the end of this run where they ran (on a GPU: the GPU's)."""
    import torch

    from grip_lightning.util.allocator import keep_freed_memory
    from grip_lightning.util.device import describe, resolve_device

    check_inputs(what, raw, ckpt, ngsim_raw, config)
    dev = resolve_device(device)
    torch.set_num_threads(threads)
    kept = keep_freed_memory()  # as every grip command does: time what training runs with
    rows: list[dict[str, Any]] = []
    device_rows: list[dict[str, Any]] = []
    cpu_rows: list[dict[str, Any]] = []  # profile's products: the CPU's matmul rate
    for w in what:
        on: dict[str, Any] = {"device": dev} if w in DEVICE_PARTS else {}
        if w == "infer":
            on["precision"] = precision
        if w in CONFIG_PARTS:
            on["config"] = config
        if w in MODEL_PARTS:
            part = PARTS[w](raw, repeats, ckpt, **on)
        elif w == "models":
            part = bench_models(raw, repeats, ngsim_raw)
        else:
            part = PARTS[w](raw, repeats, **on)
        rows.extend(part)
        (device_rows if w in DEVICE_PARTS else cpu_rows).extend(part)
    from grip_lightning.models import GripPP

    on_gpu = dev.type != "cpu" and any(w in DEVICE_PARTS for w in what)
    results: dict[str, Any] = {
        "threads": torch.get_num_threads(), "repeats": repeats, "rows": rows,
        "device": describe(dev) + (" (train, infer, latency; the rest and the first matmul "
                                   "rate: the CPU)" if on_gpu else ""),
        "malloc": "freed memory kept" if kept else "default",
        "path": "plain torch ops on the GPU (the fused C kernels are CPU-only)" if on_gpu
        else GripPP().execution_path(),
        "matmul_gflops": round(matmul_peak_gflops(), 1),
        "authors_sitting": AUTHORS_SITTING}
    if on_gpu:
        results["device_matmul_gflops"] = round(matmul_peak_gflops(device=dev), 1)
    flops.add_fractions(cpu_rows, results["matmul_gflops"])
    flops.add_fractions(device_rows, results["device_matmul_gflops" if on_gpu
                                             else "matmul_gflops"])
    if any(w in CONFIG_PARTS for w in what):
        results["nets"] = describe_nets(ckpt, config)
    return results


def format_table(results: dict[str, Any]) -> str:
    """The table: our figures of this run; the authors' stored reference in its own column
    (with its sitting's matmul rate beside today's); the counted FLOP rate of each timed
    train / infer / latency row and its fraction of this run's matmul rate; a ratio only
    between figures of this run (``models``: CS-LSTM's time / the model's, the paper's
    speed-up; ``infer --precision``: float32's time / the mixed precision's, timed in
    turns)."""
    sitting = results.get("authors_sitting", AUTHORS_SITTING)
    ref = f"authors {sitting['date']}"
    rows = results["rows"]
    ratios = any(r["speedup"] is not None for r in rows)
    rates = any(r.get("gflops") is not None for r in rows)
    width = max([34, *(len(r["metric"]) for r in rows)])
    head = (f"{'metric':<{width}} {'ours':>10} {ref:>18}"
            + (f" {'GFLOP/s':>8} {'of matmul':>9} {'while':>6}" if rates else "")
            + (f" {'ratio':>8}" if ratios else ""))
    device_mm = results.get("device_matmul_gflops")
    lines = [f"torch threads: {results['threads']}   repeats: {results['repeats']} (median)"
             f"   malloc: {results.get('malloc', 'default')}"
             + (f"   device: {results['device']}" if results.get("device") else ""),
             *([f"GRIP++ training path: {results['path']}"] if results.get("path") else []),
             f"1024^2 matmul: {results.get('matmul_gflops', '?')} GFLOP/s in this run"
             + (f" (CPU), {device_mm} GFLOP/s on the GPU" if device_mm is not None else "")
             + f"; {sitting['matmul_gflops']:g} GFLOP/s when the authors' code was measured",
             f"('{ref}': the authors' code measured then, a stored reference; this host's "
             "speed drifts 2-4x between sittings, so no ratio is taken against it)",
             *(f"{name}: {what}" for name, what in (results.get("nets") or {}).items()),
             *(["(GFLOP/s: the FLOPs torch's FlopCounterMode counts (matrix products) over "
                "the row's time; of matmul: that over the 1024^2 matmul rate of this run"
                + (" on the GPU" if device_mm is not None else "") + ", taken after the "
                "rows; while: over the 1024^2 rate sampled between the row's own timed runs "
                "(the median of those samples))"] if rates else []),
             head, "-" * len(head)]
    for r in rows:
        ours = r["ours"] if isinstance(r["ours"], str) else f"{r['ours']:g}"  # "failed"
        a = "-" if r["authors"] is None else f"{r['authors']:g}"
        s = "-" if r["speedup"] is None else f"{r['speedup']:g}x"
        line = f"{r['metric']:<{width}} {ours:>10} {a:>18}"
        if rates:
            g, f, w = r.get("gflops"), r.get("of_matmul"), r.get("of_matmul_during")
            line += (f" {'-' if g is None else f'{g:.1f}':>8}"
                     f" {'-' if f is None else f'{100 * f:.3g}%':>9}"
                     f" {'-' if w is None else f'{100 * w:.3g}%':>6}")
        lines.append(line + (f" {s:>8}" if ratios else ""))
        if r.get("note"):  # what a figure is made of, or why there is none
            lines.append(f"    ({r['note']})")
    return "\n".join(lines)
