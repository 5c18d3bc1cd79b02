"""``grip bench``: reproducible speed figures beside the authors' (REFERENCE.md §7).

Each part runs a warm-up, then ``repeats`` timed runs, and reports the median. Threads are
pinned and printed so figures from different machines can be read side by side.
"""

from __future__ import annotations

import resource
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

#: The authors' public code on this machine kind (REFERENCE.md §7).
AUTHORS = {
    "prepare_seconds": 15.4,
    "prepare_output_mb": 1290.0,
    "train_scenes_per_s": 44.5,
}


def _dir_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def bench_prepare(raw: str, repeats: int) -> list[dict[str, Any]]:
    """Full training set + test input, from raw text to Parquet, forced rebuild each time."""
    from data_prep import apolloscape

    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats + 1):
            out = Path(tmp) / f"run{i}"
            t0 = time.perf_counter()
            apolloscape.prepare(raw, out, progress=False, force=True)
            dt = time.perf_counter() - t0
            if i > 0:  # the first run is the warm-up
                times.append(dt)
            size = _dir_bytes(out / "apolloscape")
            shutil.rmtree(out)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    med = statistics.median(times)
    return [
        {"metric": "prepare wall (s, median)", "ours": round(med, 3),
         "authors": AUTHORS["prepare_seconds"],
         "speedup": round(AUTHORS["prepare_seconds"] / med, 1)},
        {"metric": "prepare output (MB)", "ours": round(size / 1e6, 2),
         "authors": AUTHORS["prepare_output_mb"],
         "speedup": round(AUTHORS["prepare_output_mb"] / (size / 1e6), 1)},
        {"metric": "prepare peak RSS (MB)", "ours": round(peak_mb, 1), "authors": None,
         "speedup": None},
    ]


def bench_train(raw: str, repeats: int, steps: int = 20) -> list[dict[str, Any]]:
    """Training throughput: batch 64, history 6 / future 6, GRIP++ defaults, forward +
    loss + backward + Adam step, batches served by the DataModule (collate included)."""
    import torch

    from data_prep import apolloscape
    from grip_lightning.data import ScenesDataModule
    from grip_lightning.models import GripPP
    from grip_lightning.module import GripModule

    with tempfile.TemporaryDirectory() as tmp:
        apolloscape.prepare(raw, tmp, progress=False)
        dm = ScenesDataModule(str(Path(tmp) / "apolloscape"), batch_size=64, rotate_p=0.5)
        torch.manual_seed(0)
        module = GripModule(GripPP())
        opt = torch.optim.Adam(module.parameters(), lr=1e-3)
        loader = iter(dm.train_dataloader())

        def run(n: int) -> tuple[int, float]:
            nonlocal loader
            scenes, t0 = 0, time.perf_counter()
            for _ in range(n):
                try:
                    batch = next(loader)
                except StopIteration:
                    loader = iter(dm.train_dataloader())
                    batch = next(loader)
                loss = module.compute_loss(module(batch), batch)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                scenes += batch.pos.shape[0]
            return scenes, time.perf_counter() - t0

        run(3)  # warm-up
        rates = [s / dt for s, dt in (run(steps) for _ in range(repeats))]
    med = statistics.median(rates)
    return [{"metric": "train scenes/s (batch 64)", "ours": round(med, 1),
             "authors": AUTHORS["train_scenes_per_s"],
             "speedup": round(med / AUTHORS["train_scenes_per_s"], 1)}]


PARTS = {"prepare": bench_prepare, "train": bench_train}


def run(what: list[str], raw: str, repeats: int = 5, threads: int = 2) -> dict[str, Any]:
    import torch

    torch.set_num_threads(threads)
    unknown = [w for w in what if w not in PARTS]
    if unknown:
        raise SystemExit(f"grip bench: unknown part(s) {unknown}; choose from {sorted(PARTS)}")
    rows: list[dict[str, Any]] = []
    for w in what:
        rows.extend(PARTS[w](raw, repeats))
    return {"threads": torch.get_num_threads(), "repeats": repeats, "rows": rows}


def format_table(results: dict[str, Any]) -> str:
    head = f"{'metric':<30} {'ours':>10} {'authors':>10} {'ratio':>8}"
    lines = [f"torch threads: {results['threads']}   repeats: {results['repeats']} (median)",
             head, "-" * len(head)]
    for r in results["rows"]:
        a = "-" if r["authors"] is None else f"{r['authors']:g}"
        s = "-" if r["speedup"] is None else f"{r['speedup']:g}x"
        lines.append(f"{r['metric']:<30} {r['ours']:>10g} {a:>10} {s:>8}")
    return "\n".join(lines)
