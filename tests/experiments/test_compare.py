"""grip compare: summaries of hand-written run folders, the tables, the files --out writes."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import pytest
import yaml

from grip_lightning.experiments.compare import (
    CompareError,
    RunSummary,
    compare,
    compare_table,
    curves_figure,
    differing_keys,
    flatten,
    read_run,
    run_labels,
)

REPO = Path(__file__).resolve().parents[2]

VAL_KEYS = ["val/ade_vehicle", "val/loss", "val/wsade", "val/wsfde"]
TEST_KEYS = [
    "test/ade_bicycle", "test/ade_pedestrian", "test/ade_vehicle", "test/wsade", "test/wsfde",
]
HEADER = ["epoch", "step", *TEST_KEYS, "train/loss_epoch", "train/loss_step", *VAL_KEYS]

BASE_CONFIG = {
    "seed_everything": 0,
    "trainer": {"max_epochs": 3, "logger": None, "callbacks": None, "default_root_dir": None},
    "model": {"net": {"class_path": "grip_lightning.models.GripPP",
                      "init_args": {"hidden_channels": 64}},
              "lr": 0.001, "loss": "wsade"},
    "data": {"batch_size": 64, "scales": [1, 2]},
    "run": {"name": "x", "dir": "runs", "overwrite": False},
    "ckpt_path": None,
}


def val_row(epoch: int, step: int, wsade: float) -> dict:
    """A validation row; the other val/* values derive from wsade so each epoch is distinct."""
    return {"epoch": epoch, "step": step, "val/wsade": wsade, "val/wsfde": 2 * wsade + 0.1,
            "val/ade_vehicle": wsade + 1, "val/loss": wsade / 2}


def epoch_rows(epoch: int, wsade: float, loss: float, steps: int = 10) -> list[dict]:
    """What Lightning writes per epoch: loss_step rows, the val row, the loss_epoch row."""
    end = (epoch + 1) * steps - 1
    return [
        {"epoch": epoch, "step": end - 5, "train/loss_step": loss + 0.3},
        {"epoch": epoch, "step": end - 1, "train/loss_step": loss + 0.1},
        val_row(epoch, end, wsade),
        {"epoch": epoch, "step": end, "train/loss_epoch": loss},
    ]


TEST_ROW = {"epoch": 3, "step": 30, "test/ade_bicycle": 1.98785, "test/ade_pedestrian": 0.66245,
            "test/ade_vehicle": 2.16694, "test/wsade": 1.25494, "test/wsfde": 2.33547}


def write_run(folder: Path, rows: list[dict], config: dict | None = None,
              header: list[str] = HEADER) -> Path:
    """A fake run folder: sparse metrics.csv (empty cells where nothing was logged), config."""
    folder.mkdir(parents=True)
    with open(folder / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=header, restval="")
        w.writeheader()
        w.writerows(rows)
    if config is not None:
        (folder / "config.yaml").write_text("# lightning.pytorch==2.6.6\n" + yaml.safe_dump(config))
    return folder


def config_with(**changes: object) -> dict:
    """BASE_CONFIG with dotted-key changes (``"model.lr"``), deep-copied."""
    cfg = yaml.safe_load(yaml.safe_dump(BASE_CONFIG))
    for dotted, value in changes.items():
        *parents, last = dotted.split(".")
        d = cfg
        for p in parents:
            d = d.setdefault(p, {})
        d[last] = value
    return cfg


WSADE = [2.31, 1.97, 2.04]  # best at epoch 1, not the last epoch
LOSS = [1.5, 1.4, 1.35]


@pytest.fixture
def full_run(tmp_path: Path) -> Path:
    rows = [r for e, (w, lo) in enumerate(zip(WSADE, LOSS, strict=True))
            for r in epoch_rows(e, w, lo)]
    return write_run(tmp_path / "runs" / "full", rows + [TEST_ROW],
                     config_with(**{"run.name": "full"}))


@pytest.fixture
def no_test_run(tmp_path: Path) -> Path:
    rows = [r for e, w in enumerate([2.5, 2.2]) for r in epoch_rows(e, w, 1.6)]
    return write_run(tmp_path / "runs" / "no_test", rows,
                     config_with(**{"run.name": "no_test", "model.lr": 0.002}))


@pytest.fixture
def test_only_run(tmp_path: Path) -> Path:
    """A baseline that was only tested: a single test row, nothing else."""
    return write_run(tmp_path / "runs" / "cv", [TEST_ROW],
                     config_with(**{"run.name": "cv", "model.loss": "distance"}))


# ---------------------------------------------------------------------------- read_run


def test_best_epoch_is_argmin_of_val_wsade(full_run: Path) -> None:
    r = read_run(full_run)
    best = min(range(len(WSADE)), key=lambda e: WSADE[e])  # independently of the module
    assert r.name == "full"
    assert r.best_epoch == best == 1
    assert r.best_val == pytest.approx(
        {k: v for k, v in val_row(best, 0, WSADE[best]).items() if k.startswith("val/")})
    assert r.epochs == 3
    assert r.val_curve == [(e, pytest.approx(w)) for e, w in enumerate(WSADE)]
    assert r.train_curve == [(e, pytest.approx(lo)) for e, lo in enumerate(LOSS)]


def test_test_metrics_come_from_the_test_row(full_run: Path) -> None:
    r = read_run(full_run)
    assert r.test == pytest.approx({k: v for k, v in TEST_ROW.items() if k.startswith("test/")})
    assert not any(k.startswith("val/") for k in r.test)


def test_through_epoch_counts_only_the_first_epochs(full_run: Path) -> None:
    """Epochs 0..N only: the best within them; the test (taken at the run's best epoch, 1)
    is kept when that epoch is inside the window and dropped when it is not."""
    r = read_run(full_run, through_epoch=1)
    assert (r.best_epoch, r.epochs) == (1, 2) and r.test["test/wsade"] == TEST_ROW["test/wsade"]
    r0 = read_run(full_run, through_epoch=0)
    assert r0.best_epoch == 0 and r0.best_val["val/wsade"] == pytest.approx(WSADE[0])
    assert r0.test == {} and r0.val_curve == [(0, pytest.approx(WSADE[0]))]
    with pytest.raises(CompareError, match="--through_epoch"):
        compare([full_run], through_epoch=-1)
    # a later `grip test` appends its row at epoch 0: still dropped when outside the window
    with open(full_run / "metrics.csv", "a", newline="") as f:
        csv.DictWriter(f, fieldnames=HEADER, restval="").writerow({**TEST_ROW, "epoch": 0})
    assert read_run(full_run, through_epoch=0).test == {}


def test_config_is_flattened(full_run: Path) -> None:
    cfg = read_run(full_run).config
    assert cfg["model.net.init_args.hidden_channels"] == 64
    assert cfg["data.scales"] == [1, 2]
    assert cfg["trainer.logger"] is None


def test_resumed_run_takes_the_last_row_per_epoch(tmp_path: Path) -> None:
    # epoch 1 was interrupted after validating (wsade 1.0) and replayed after the resume (2.25):
    # the replayed value counts; the superseded 1.0 must not win the argmin.
    rows = (epoch_rows(0, 2.3, 1.5) + epoch_rows(1, 1.0, 9.9) + epoch_rows(1, 2.25, 1.4)
            + epoch_rows(2, 2.2, 1.3))
    r = read_run(write_run(tmp_path / "resumed", rows, BASE_CONFIG))
    per_epoch: dict[int, float] = {}
    for row in rows:
        if "val/wsade" in row:
            per_epoch[row["epoch"]] = row["val/wsade"]  # later rows overwrite
    best = min(per_epoch, key=per_epoch.__getitem__)
    assert r.best_epoch == best == 2
    assert r.best_val["val/wsade"] == pytest.approx(per_epoch[best])
    assert r.epochs == 3
    assert r.val_curve == [(e, pytest.approx(per_epoch[e])) for e in sorted(per_epoch)]
    assert dict(r.train_curve)[1] == pytest.approx(1.4)
    assert r.test == {}


def test_run_without_val_rows(test_only_run: Path) -> None:
    r = read_run(test_only_run)
    assert r.best_val == {} and r.best_epoch is None and r.epochs == 0
    assert r.val_curve == [] and r.train_curve == []
    assert r.test["test/wsade"] == pytest.approx(TEST_ROW["test/wsade"])


def test_run_without_validation_counts_its_trained_epochs(tmp_path: Path) -> None:
    # a refit (configs/refit.yaml): train rows for 3 epochs, no val row, then the test row
    rows = [r for e in range(3) for r in epoch_rows(e, 2.0, 1.5 - e / 10)
            if "val/wsade" not in r] + [TEST_ROW]
    r = read_run(write_run(tmp_path / "refit", rows, BASE_CONFIG))
    assert r.epochs == 3 and r.best_epoch is None and r.best_val == {}
    assert r.test["test/wsade"] == pytest.approx(TEST_ROW["test/wsade"])


def test_run_without_test_row(no_test_run: Path) -> None:
    r = read_run(no_test_run)
    assert r.test == {}
    assert r.best_epoch == 1 and r.epochs == 2


def test_run_without_config_yaml(tmp_path: Path) -> None:
    r = read_run(write_run(tmp_path / "bare", epoch_rows(0, 2.0, 1.0)))
    assert r.config == {} and r.best_epoch == 0


def test_nan_epoch_is_never_best(tmp_path: Path) -> None:
    rows = epoch_rows(0, 2.0, 1.0) + epoch_rows(1, float("nan"), 1.0)
    assert read_run(write_run(tmp_path / "nan", rows)).best_epoch == 0


# ---------------------------------------------------------------------------- errors


def _one_line_error(path: Path, *words: str) -> str:
    with pytest.raises(CompareError) as e:
        read_run(path)
    msg = str(e.value)
    assert str(path) in msg and "\n" not in msg
    for w in words:
        assert w in msg
    return msg


def test_missing_folder(tmp_path: Path) -> None:
    _one_line_error(tmp_path / "nope", "no such folder", "grip fit/test")


def test_folder_without_metrics_csv(tmp_path: Path) -> None:
    (tmp_path / "empty_run").mkdir()
    _one_line_error(tmp_path / "empty_run", "no metrics.csv", "expected a run folder")


def test_empty_metrics_csv(tmp_path: Path) -> None:
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "metrics.csv").write_text("")
    _one_line_error(tmp_path / "r", "metrics.csv", "empty")


def test_header_only_metrics_csv(tmp_path: Path) -> None:
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "metrics.csv").write_text(",".join(HEADER) + "\n")
    _one_line_error(tmp_path / "r", "metrics.csv", "no rows")


def test_unreadable_metrics_csv(tmp_path: Path) -> None:
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "metrics.csv").write_text("epoch,step\n0,1,2,3\n")
    _one_line_error(tmp_path / "r", "metrics.csv", "cannot be read")


def test_non_numeric_cell(tmp_path: Path) -> None:
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "metrics.csv").write_text("epoch,step,val/wsade\n0,1,oops\n")
    _one_line_error(tmp_path / "r", "val/wsade", "oops")


def test_bad_config_yaml(tmp_path: Path) -> None:
    run = write_run(tmp_path / "r", epoch_rows(0, 2.0, 1.0))
    (run / "config.yaml").write_text("model: [unclosed\n")
    _one_line_error(run, "config.yaml")


def test_compare_reports_the_missing_run(full_run: Path, tmp_path: Path) -> None:
    with pytest.raises(CompareError, match="nope"):
        compare([str(full_run), str(tmp_path / "nope")])
    with pytest.raises(CompareError):
        compare([])


# ---------------------------------------------------------------------------- config diff


def test_flatten() -> None:
    d = {"a": {"b": {"c": 1}, "l": [1, {"x": 2}]}, "e": {}, "n": None}
    assert flatten(d) == {"a.b.c": 1, "a.l": [1, {"x": 2}], "e": {}, "n": None}
    assert flatten({"k": 1}, prefix="p") == {"p.k": 1}


def test_differing_keys_finds_exactly_the_changes(tmp_path: Path) -> None:
    rows = epoch_rows(0, 2.0, 1.0)
    a = write_run(tmp_path / "a", rows, config_with(**{"run.name": "a"}))
    b = write_run(tmp_path / "b", rows, config_with(**{
        "run.name": "b", "run.dir": "elsewhere", "run.overwrite": True, "ckpt_path": "last",
        "trainer.logger": {"class_path": "CSVLogger", "init_args": {"save_dir": "b"}},
        "trainer.callbacks": [{"class_path": "ModelCheckpoint"}],
        "trainer.default_root_dir": "b",
        "model.lr": 0.01,  # changed
        "data.extra": 3,  # only in b
        "data.scales": [1, 3],  # a list value that differs
    }))
    c = write_run(tmp_path / "c", rows, config_with(**{"run.name": "c"}))
    runs = [read_run(p) for p in (a, b, c)]
    assert differing_keys(runs) == ["data.extra", "data.scales", "model.lr"]
    assert differing_keys([runs[0], runs[2]]) == []
    assert differing_keys(runs[:1]) == []


def test_bool_and_int_are_different_values() -> None:
    r1 = RunSummary("a", Path("a"), config={"x": True, "y": 1.0})
    r2 = RunSummary("b", Path("b"), config={"x": 1, "y": 1})
    assert differing_keys([r1, r2]) == ["x"]


def test_runs_without_config_do_not_make_every_key_differ(full_run: Path, tmp_path: Path) -> None:
    bare = read_run(write_run(tmp_path / "bare", epoch_rows(0, 2.0, 1.0)))
    assert differing_keys([read_run(full_run), bare]) == []


# ---------------------------------------------------------------------------- table


def _timed_run(folder: Path, seed: int, seconds: list[float]) -> Path:
    """A run whose epochs took ``seconds`` (the last of two time rows per epoch counts, as
    for every per-epoch column)."""
    rows = []
    for e, s in enumerate(seconds):
        rows += epoch_rows(e, 2.0 - 0.1 * e, 1.0)
        rows += [{"epoch": e, "step": 10 * e + 9, "time/epoch_s": 1.0},
                 {"epoch": e, "step": 10 * e + 9, "time/epoch_s": s}]
    return write_run(folder, rows, config_with(seed_everything=seed),
                     header=HEADER + ["time/epoch_s"])


def test_wall_time_sums_the_counted_epochs(tmp_path: Path) -> None:
    a = _timed_run(tmp_path / "x_seed0", 0, [60.0, 120.0, 180.0])
    b = _timed_run(tmp_path / "x_seed1", 1, [120.0, 120.0, 120.0])
    assert read_run(a).wall_min == pytest.approx(6.0)
    assert read_run(a, through_epoch=1).wall_min == pytest.approx(3.0)
    runs = [read_run(a), read_run(b)]
    text = compare_table(runs)
    assert next(ln for ln in text.splitlines() if ln.startswith("x_seed0 ")).split()[-1] == "6.0"
    seeds = next(ln for ln in text.splitlines() if ln.startswith("x "))
    assert seeds.endswith("6.0 ± 0.0")  # mean ± sample std of 6.0 and 6.0 minutes


def test_table_values_and_missing(full_run: Path, no_test_run: Path, test_only_run: Path) -> None:
    runs = [read_run(p) for p in (full_run, no_test_run, test_only_run)]
    text = compare_table(runs)
    lines = text.splitlines()
    row = {name: next(ln for ln in lines if ln.startswith(name + " ")).split()
           for name in ("full", "no_test", "cv")}
    best = min(WSADE)
    assert row["full"][1:5] == ["3", "1", f"{best:.4f}", f"{2 * best + 0.1:.4f}"]
    assert row["full"][5:-1] == [f"{TEST_ROW[k]:.4f}" for k in (
        "test/wsade", "test/wsfde", "test/ade_vehicle", "test/ade_pedestrian", "test/ade_bicycle")]
    assert row["full"][-1] == "-"  # no time/epoch_s logged: no wall time
    assert row["no_test"][5:] == ["-"] * 6
    assert row["cv"][1:5] == ["0", "-", "-", "-"]
    assert "1.2549" in text and "1.25494" not in text
    # the config diff: one row per differing key, one column per run
    assert "config keys that differ" in text
    lr = next(ln for ln in lines if ln.startswith("model.lr ")).split()
    assert lr == ["model.lr", "0.001", "0.002", "0.001"]
    loss = next(ln for ln in lines if ln.startswith("model.loss ")).split()
    assert loss == ["model.loss", "wsade", "wsade", "distance"]
    assert not any(ln.startswith("run.name") for ln in lines)


def test_table_is_aligned(full_run: Path, no_test_run: Path) -> None:
    lines = compare_table([read_run(full_run), read_run(no_test_run)]).splitlines()
    header, rule, *rows = lines[1:4]
    assert set(rule) <= {"-", " "}
    # right-aligned numbers: every row ends its last column where the header does
    assert all(len(r) == len(header) for r in [*rows, rule])


def test_table_when_nothing_differs(tmp_path: Path) -> None:
    rows = epoch_rows(0, 2.0, 1.0)
    a = write_run(tmp_path / "a", rows, config_with(**{"run.name": "a"}))
    b = write_run(tmp_path / "b", rows, config_with(**{"run.name": "b"}))
    text = compare_table([read_run(a), read_run(b)])
    assert "config keys that differ: none" in text
    assert text.count("config keys that differ") == 1


def test_long_values_are_shortened(tmp_path: Path) -> None:
    rows = epoch_rows(0, 2.0, 1.0)
    long_path = "grip_lightning.models.SomeVeryLongClassName"
    a = write_run(tmp_path / "a", rows, config_with(**{"model.net.class_path": long_path}))
    b = write_run(tmp_path / "b", rows, BASE_CONFIG)
    line = next(ln for ln in compare_table([read_run(a), read_run(b)]).splitlines()
                if ln.startswith("model.net.class_path"))
    cells = line.split()
    assert all(len(c) <= 24 for c in cells[1:])
    assert cells[1].endswith("SomeVeryLongClassName")  # dotted names keep their end


def test_duplicate_names_are_disambiguated(tmp_path: Path) -> None:
    rows = epoch_rows(0, 2.0, 1.0)
    a = write_run(tmp_path / "a" / "run", rows, config_with(**{"model.lr": 0.1}))
    b = write_run(tmp_path / "b" / "run", rows, BASE_CONFIG)
    runs = [read_run(a), read_run(b)]
    assert [r.name for r in runs] == ["run", "run"]
    assert run_labels(runs) == ["a/run", "b/run"]
    text = compare_table(runs)
    assert any(ln.startswith("a/run ") for ln in text.splitlines())
    assert any(ln.startswith("b/run ") for ln in text.splitlines())
    assert run_labels([runs[0], read_run(a)]) == ["run", "run (2)"]  # the same folder twice


# ---------------------------------------------------------------------------- figure, --out


def test_curves_figure(full_run: Path, test_only_run: Path) -> None:
    fig = curves_figure([read_run(full_run), read_run(test_only_run)])
    ax_val, ax_train = fig.axes[:2]
    assert [ln.get_label() for ln in ax_val.get_lines() if len(ln.get_xdata())] == ["full"]
    legend = [t.get_text() for t in ax_val.get_legend().get_texts()]
    assert legend[0] == "full" and "cv" in legend[1]
    assert ax_val.get_xlabel() == "epoch" and ax_train.get_ylabel() == "train/loss_epoch"


def test_out_writes_md_csv_png(full_run: Path, no_test_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "cmp" / "nested"
    text = compare([str(full_run), str(no_test_run)], out=str(out))
    names = ["compare.md", "compare.csv", "val_curves.png"]
    assert sorted(os.listdir(out)) == sorted(names)  # no temp files left behind
    assert text.splitlines()[-3:] == [f"wrote {out / n}" for n in names]
    assert text.startswith(compare([str(full_run), str(no_test_run)]))

    assert (out / "val_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "compare.md").read_text()
    assert "| full | 3 | 1 | 1.9700 |" in md
    assert "| `model.lr` | 0.001 | 0.002 |" in md

    with open(out / "compare.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["run"] for r in rows] == ["full", "no_test"]
    assert float(rows[0]["val/wsade"]) == pytest.approx(min(WSADE))
    assert rows[1]["test/wsade"] == ""
    assert [r["model.lr"] for r in rows] == ["0.001", "0.002"]
    assert "run.name" not in rows[0]


def test_atomic_write_keeps_the_old_file(tmp_path: Path) -> None:
    from grip_lightning.util.atomic import atomic_write

    target = tmp_path / "compare.md"
    target.write_text("old")

    def half_then_fail(tmp: Path) -> None:
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_write(target, half_then_fail)
    assert target.read_text() == "old"
    assert os.listdir(tmp_path) == ["compare.md"]


def test_out_that_is_a_file(full_run: Path, tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("")
    with pytest.raises(CompareError, match="afile"):
        compare([str(full_run)], out=str(tmp_path / "afile"))


def test_curves_figure_draws_one_mean_line_per_seed_group(tmp_path: Path) -> None:
    """Two seeds of one config: one line (the per-epoch mean, computed here by hand) and a
    ±std band; a run of another config keeps its own line."""
    runs = []
    for seed, curve in ((0, [2.0, 1.8]), (1, [2.2, 1.6])):
        rows = [r for e, w in enumerate(curve) for r in epoch_rows(e, w, 1.0)]
        cfg = config_with(**{"seed_everything": seed, "run.name": f"a_seed{seed}"})
        runs.append(read_run(write_run(tmp_path / f"a_seed{seed}", rows, cfg)))
    other = [r for e, w in enumerate([2.5, 2.4]) for r in epoch_rows(e, w, 1.0)]
    runs.append(read_run(write_run(tmp_path / "b", other, config_with(**{"model.lr": 0.01}))))
    ax_val = curves_figure(runs).axes[0]
    lines = {ln.get_label(): list(ln.get_ydata()) for ln in ax_val.get_lines()}
    assert lines["a (2 seeds)"] == pytest.approx([2.1, 1.7])
    assert lines["b"] == pytest.approx([2.5, 2.4])
    assert len(ax_val.collections) == 1  # the band of the seed group only


def test_a_real_fit_logs_its_epoch_times(tmp_path: Path, synthetic_scenes: Path) -> None:
    """GripModule logs ``time/epoch_s`` once per epoch, so compare has a wall time."""
    from conftest import tiny_fit_config

    from grip_lightning.train.cli import run_lightning_cli

    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", max_epochs=2,
                          limit_train_batches=2, limit_val_batches=1)
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    run_lightning_cli(["fit", "--config", str(tmp_path / "c.yaml")])
    run = read_run(tmp_path / "runs" / "tiny")
    assert run.epochs == 2 and run.wall_min is not None and 0 < run.wall_min < 5


def test_a_setting_an_older_run_lacks_counts_as_its_default() -> None:
    """A run saved before a switch existed ran with it off: its missing key is the
    constructor's default (net, module, data module), for grouping and for the tables."""
    from grip_lightning.experiments.compare import seed_groups, with_defaults

    net = {"model.net.class_path": "grip_lightning.models.GripPP", "model.lr": 1e-3}
    old = RunSummary("old_seed0", Path("o"), config={**net, "seed_everything": 0})
    new = RunSummary("old_seed1", Path("n"), config={
        **net, "seed_everything": 1, "model.ema_decay": 0.0, "data.mirror_p": 0.0,
        "model.net.init_args.eval_mirror": False, "trainer.max_time": None})
    filled = with_defaults([old, new])[0]
    assert (filled["model.ema_decay"], filled["data.mirror_p"],
            filled["model.net.init_args.eval_mirror"]) == (0.0, 0.0, False)
    assert "trainer.max_time" not in filled  # no constructor to ask: stays missing
    assert seed_groups([old, new]) == [[0], [1]]  # so that key still differs
    del new.config["trainer.max_time"]
    assert seed_groups([old, new]) == [[0, 1]]
    on = RunSummary("ema", Path("e"), config={**new.config, "model.ema_decay": 0.9})
    assert seed_groups([old, on]) == [[0], [1]]
    table = compare_table([old, on])
    row = next(line for line in table.splitlines() if line.startswith("model.ema_decay"))
    assert row.split()[1:] == ["0.0", "0.9"]
