"""The ablation rows: each overlay composed on the base config is the intended row (also as
LightningCLI composes the two --config files), each changes exactly its named setting, and
each switch changes what it claims; the transductive option; the table/chart writer and
resuming (no training)."""

from __future__ import annotations

import functools
import json
import subprocess
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from torch import nn

from grip_lightning.data.contract import concat_arrays, load_split, observed_as_windows
from grip_lightning.data.datamodule import ScenesDataModule
from grip_lightning.experiments import ablation as ab
from grip_lightning.experiments.compare import flatten
from grip_lightning.models import GripPP
from grip_lightning.models.grip_pp import ChannelBatchNorm, build_features

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs" / "ablation"
BASE = ROOT / "configs" / "apolloscape_grip_pp.yaml"
#: GripPP arguments the data section (and the dataset's manifest) provide: linked, so no
#: overlay sets them in the model section
LINKED = {f"model.net.init_args.{k}" for k in ("history", "future", "hops", "max_agents")}
ORDER = ["b01", "b02", "b03", "b04", "b05", "b06", "b07", "b08", "b09", "b10", "b11", "b12",
         "b13", "b13t"]
EXPECTED_CHANGE = {
    "b02": ("model.net.init_args.batchnorm", True),
    "b03": ("model.net.init_args.input", "velocity"),
    "b04": ("model.net.init_args.rnn", "gru"),
    "b05": ("model.net.init_args.num_blocks", 3),
    "b06": ("model.net.init_args.decoder_residual", True),
    "b07": ("model.net.init_args.trainable_graph", True),
    "b08": ("model.net.init_args.num_seq2seq", 3),
    "b09": ("model.net.init_args.r", 4),
    "b10": ("model.net.init_args.r", 10),
    "b11": ("model.net.init_args.r", 40),
    "b12": ("model.net.init_args.r", 30),
    "b13": ("data.rotate_p", 0.5),
    "b13t": ("data.transductive", True),
}


#: The paper's table, written out independently of the files: the switches of every row.
SWITCHES = ("input", "batchnorm", "rnn", "num_blocks", "decoder_residual", "trainable_graph",
            "num_seq2seq", "r", "rotate_p", "transductive")
TABLE = {
    "b01": ("position", False, "lstm", 10, False, False, 1, 2, 0.0, False),
    "b02": ("position", True, "lstm", 10, False, False, 1, 2, 0.0, False),
    "b03": ("velocity", True, "lstm", 10, False, False, 1, 2, 0.0, False),
    "b04": ("velocity", True, "gru", 10, False, False, 1, 2, 0.0, False),
    "b05": ("velocity", True, "gru", 3, False, False, 1, 2, 0.0, False),
    "b06": ("velocity", True, "gru", 3, True, False, 1, 2, 0.0, False),
    "b07": ("velocity", True, "gru", 3, True, True, 1, 2, 0.0, False),
    "b08": ("velocity", True, "gru", 3, True, True, 3, 2, 0.0, False),
    "b09": ("velocity", True, "gru", 3, True, True, 3, 4, 0.0, False),
    "b10": ("velocity", True, "gru", 3, True, True, 3, 10, 0.0, False),
    "b11": ("velocity", True, "gru", 3, True, True, 3, 40, 0.0, False),
    "b12": ("velocity", True, "gru", 3, True, True, 3, 30, 0.0, False),
    "b13": ("velocity", True, "gru", 3, True, True, 3, 30, 0.5, False),
    "b13t": ("velocity", True, "gru", 3, True, True, 3, 30, 0.5, True),
}


def _switch_key(name: str) -> str:
    return f"data.{name}" if name in ("rotate_p", "transductive") else \
        f"model.net.init_args.{name}"


@functools.cache
def ROWS() -> tuple[ab.Row, ...]:  # noqa: N802
    return tuple(ab.discover(CONFIGS))


def row(key: str) -> ab.Row:
    return next(r for r in ROWS() if r.key == key)


def cfg(key: str) -> dict:
    """The row's composed config (base + overlay)."""
    return row(key).composed()


def overlay(key: str) -> dict:
    return yaml.safe_load(row(key).config.read_text())


def base() -> dict:
    """What every row is composed on: the default config with the paper's settings put back
    where the default goes beyond the paper (paper.yaml)."""
    return ab.compose(yaml.safe_load(BASE.read_text()),
                      yaml.safe_load((CONFIGS / "paper.yaml").read_text()))


def net(key: str, **over) -> GripPP:
    args = {**cfg(key)["model"]["net"]["init_args"], **over}
    return GripPP(**args)


def test_rows_in_order_with_paper_values():
    rows = ab.discover(CONFIGS)
    assert [r.key for r in rows] == ORDER
    assert rows[0].paper == 7.2352 and rows[12].paper == 1.2588
    assert all(r.base == BASE for r in rows)  # the folder above configs/ablation


def test_compose_merges_like_jsonargparse():
    b = {"model": {"net": {"class_path": "a.B", "init_args": {"x": 1, "y": 2}}, "lr": 1}}
    got = ab.compose(b, {"model": {"net": {"init_args": {"y": 3}}}})
    assert got == {"model": {"net": {"class_path": "a.B", "init_args": {"x": 1, "y": 3}}, "lr": 1}}
    assert b["model"]["net"]["init_args"]["y"] == 2  # the base is not modified
    with pytest.raises(ab.AblationError, match="may not switch class_path"):
        ab.compose(b, {"model": {"net": {"class_path": "a.C"}}})


def test_overlays_hold_only_their_differences_from_the_base():
    flat_base = flatten(base())
    for key in ORDER:
        r = row(key)
        over = flatten(overlay(key))
        assert over.pop("run.name") == f"ablation_{r.config.stem}", key
        assert over.pop("run.loggers") == ["csv"] and over.pop("run.wandb_group") == "ablation"
        assert not set(over) & LINKED, key  # linked from the data section
        assert "model.net.class_path" not in over, key  # kept from the base
        for k, v in over.items():  # every key it sets differs from the base
            assert flat_base.get(k, "<absent>") != v, (key, k)
        # ... and every switch where the row differs from the base is in the overlay
        for name, value in zip(SWITCHES, TABLE[key], strict=True):
            k = _switch_key(name)
            if value != TABLE["b13"][SWITCHES.index(name)]:
                assert over[k] == value, (key, k)
    assert flatten(overlay("b13")).keys() == {"run.name", "run.loggers", "run.wandb_group"}


def test_each_composed_row_is_the_papers_row():
    flat_base = flatten(base())
    for key in ORDER:
        got = flatten(cfg(key))
        assert tuple(got.get(_switch_key(n), False) for n in SWITCHES) == TABLE[key], key
        # every other setting is the base's (trainer, schedule, loss, data, class_path, ...)
        fixed = {k for k in got if not k.startswith("run.")} - {_switch_key(n) for n in SWITCHES}
        assert {k: got[k] for k in fixed} == {k: flat_base[k] for k in fixed}, key
        assert fixed == set(flat_base) - {_switch_key(n) for n in SWITCHES} - {
            k for k in flat_base if k.startswith("run.")}, key
        assert got["run.name"] == f"ablation_{row(key).config.stem}"
        assert got["run.loggers"] == ["csv"]
    assert cfg("b13")["model"] == base()["model"] and cfg("b13")["data"] == base()["data"]


def test_lightning_cli_composes_each_row_as_intended(fit_parser):
    """jsonargparse composes ``--config BASE --config ROW`` into the row: the overlay's
    partial ``model.net.init_args`` keeps the base's class_path and other init_args."""
    for r in ROWS():
        got = flatten(fit_parser.parse_args(["fit", *r.config_args]).fit.as_dict())
        want = {k: v for k, v in flatten(r.composed()).items() if k not in LINKED}
        assert {k: got.get(k, "<absent>") for k in want} == want, r.key
        assert got["model.net.class_path"] == "grip_lightning.models.GripPP"
        assert tuple(got[_switch_key(n)] for n in SWITCHES) == TABLE[r.key], r.key


def test_each_composed_row_changes_exactly_its_setting():
    rows = ab.discover(CONFIGS)
    changes = ab.changed_keys(rows)
    assert changes[0] == set()
    for r, changed in zip(rows[1:], changes[1:], strict=True):
        key, value = EXPECTED_CHANGE[r.key]
        assert changed == {key}, r.key
        assert flatten(cfg(r.key))[key] == value
        assert r.change.startswith(key)  # the header comment names it


def test_b01_is_grip_and_b13_is_the_default_grip_pp():
    b1 = cfg("b01")["model"]["net"]["init_args"]
    assert (b1["input"], b1["rnn"], b1["num_blocks"], b1["batchnorm"], b1["trainable_graph"],
            b1["num_seq2seq"], b1["r"], b1["decoder_residual"]) == (
        "position", "lstm", 10, False, False, 1, 2, False)
    assert cfg("b01")["data"]["rotate_p"] == 0.0
    default = yaml.safe_load((ROOT / "configs" / "apolloscape_grip_pp.yaml").read_text())
    b13 = cfg("b13")
    # the default's net but for what goes beyond the paper (paper.yaml puts it back)
    beyond = {"eval_rotations", "trainable_graph", "r", "canonical_frame", "agent_types",
              "num_seq2seq", "attention_layers", "size_input", "dropout"}
    assert {k: v for k, v in b13["model"]["net"]["init_args"].items() if k not in beyond} == \
        {k: v for k, v in default["model"]["net"]["init_args"].items() if k not in beyond}
    assert b13["model"]["net"]["init_args"]["eval_rotations"] == 1
    assert default["model"]["net"]["init_args"]["eval_rotations"] > 1
    assert b13["model"]["net"]["init_args"]["trainable_graph"] is True
    assert default["model"]["net"]["init_args"]["trainable_graph"] is False
    assert b13["model"]["net"]["init_args"]["r"] == 30 < default["model"]["net"]["init_args"]["r"]
    net13, net = b13["model"]["net"]["init_args"], default["model"]["net"]["init_args"]
    assert (net13["canonical_frame"], net["canonical_frame"]) == (False, True)
    assert net13["agent_types"] == 0 < net["agent_types"]
    assert (net13["num_seq2seq"], net["num_seq2seq"]) == (3, 1)  # the paper's 3 nets (B8 on)
    assert net13["attention_layers"] == 0 < net["attention_layers"]
    assert (net13["size_input"], net["size_input"]) == (False, True)
    assert net13["dropout"] == 0.5 > net["dropout"]  # the paper's, after each graph op
    assert b13["data"]["batch_size"] == 64 > default["data"]["batch_size"]
    # the paper's recipe: its loss, Adam's defaults without a schedule, no clipping
    assert (b13["model"]["loss"], b13["model"]["lr_schedule"]) == ("distance", "none")
    assert (default["model"]["loss"], default["model"]["lr_schedule"]) == ("wsade", "cosine")
    assert b13["model"]["lr"] == default["model"]["lr"] == 1e-3
    assert b13["trainer"]["gradient_clip_val"] is None
    assert default["trainer"]["gradient_clip_val"] == 5.0
    assert b13["data"]["rotate_p"] == default["data"]["rotate_p"]
    assert all(cfg(k)["seed_everything"] == 0 and cfg(k)["data"]["seed"] == 0 for k in ORDER)


def _count(model: nn.Module, kind: type) -> int:
    return sum(isinstance(m, kind) for m in model.modules())


def test_switches_change_what_they_claim():
    # two per block (around the graph operation and the temporal conv)
    assert _count(net("b01"), ChannelBatchNorm) == 0 < _count(net("b02"), ChannelBatchNorm) == 20
    assert _count(net("b03"), nn.LSTM) == 2 and _count(net("b04"), nn.GRU) == 2
    assert _count(net("b04"), nn.LSTM) == 0
    assert len(net("b04").blocks) == 10 and len(net("b05").blocks) == 3
    assert not net("b05").seq2seq[0].decoder_residual and net("b06").seq2seq[0].decoder_residual
    n6, n7 = net("b06"), net("b07")
    extra = sum(p.numel() for p in n7.parameters()) - sum(p.numel() for p in n6.parameters())
    assert extra == 3 * (1 + 1) * 120 * 120  # one K x N x N graph per block
    assert len(net("b07").seq2seq) == 1 and len(net("b08").seq2seq) == 3
    for key, r in (("b08", 2), ("b09", 4), ("b10", 10), ("b11", 40), ("b12", 30)):
        assert net(key).seq2seq[0].encoder.hidden_size == 2 * r


def test_input_switch_changes_features():
    t = torch.arange(6, dtype=torch.float32)
    pos = torch.stack([10 + 2 * t, 5 + t], -1)[None, None]  # straight line, 1 agent
    valid = torch.ones(1, 1, 6, dtype=torch.bool)
    f_pos = build_features(pos, valid, "position", 100.0)
    f_vel = build_features(pos, valid, "velocity", 100.0)
    assert not torch.allclose(f_pos, f_vel)
    torch.testing.assert_close(f_vel[0, 0, 1:, :2], torch.tensor([[2.0, 1.0]]).expand(5, 2))


def test_rotation_switch_rotates_training_scenes(prepared_apollo):
    for key, rotated in (("b12", False), ("b13", True)):
        d = cfg(key)["data"]
        dm = ScenesDataModule(str(prepared_apollo), rotate_p=d["rotate_p"])
        batch = dm.collator("train", train=True)(list(range(32)), seed=1)
        assert bool((batch.rotation != 0).any()) is rotated


def test_transductive_adds_the_test_inputs_observed_frames(prepared_apollo):
    train = load_split(prepared_apollo, "train")
    submit = load_split(prepared_apollo, "submit")
    win = observed_as_windows(submit, history=3)
    # observed steps 0..5 now sit at 3..8: history 3..5, future 6..8
    np.testing.assert_array_equal(win.pos[:, 3:9], submit.pos[:, :6])
    assert not win.valid[:, :3].any() and not win.valid[:, 9:].any()
    np.testing.assert_array_equal(win.scored, submit.valid[:, 2])
    both = concat_arrays([train, win])
    assert both.num_scenes == train.num_scenes + submit.num_scenes
    assert both.offsets[-1] == len(both.pos)
    on = ScenesDataModule(str(prepared_apollo), transductive=True, history_only=False)
    assert on.arrays("train").num_scenes == both.num_scenes
    assert on.arrays("test").num_scenes == load_split(prepared_apollo, "test").num_scenes
    off = ScenesDataModule(str(prepared_apollo))
    assert off.arrays("train").num_scenes == train.num_scenes
    batch = on.collator("train")(list(range(both.num_scenes - 4, both.num_scenes)))
    assert batch.fut_valid[..., :3].any() and not batch.fut_valid[..., 3:].any()
    with pytest.raises(ValueError, match="history must be in"):
        observed_as_windows(submit, history=6)


def _fake_run(runs: Path, row: ab.Row, schedule: str, epochs: int, wsade: float,
              seed: int = 0) -> None:
    run = runs / ab.run_name(row, schedule, seed)
    run.mkdir(parents=True)
    (run / "metrics.csv").write_text(
        "epoch,step,test/wsade,test/wsfde,val/wsade\n0,10,,,9.0\n1,20,,,"
        f"{wsade + 1}\n1,20,{wsade},{2 * wsade},\n")  # best val (the epoch tested): wsade + 1
    fp = ab._fingerprint(row, epochs, [], seed)
    (run / "ablation.json").write_text(json.dumps({"fingerprint": fp, "seconds": 12.0}))


def test_finished_rows_are_reused_and_table_written(tmp_path, monkeypatch):
    rows = ab.discover(CONFIGS)
    for i, r in enumerate(rows):
        _fake_run(tmp_path / "runs", r, "short", 7, 3.0 - 0.1 * i)
    monkeypatch.setattr(ab.subprocess, "Popen", lambda *a, **k: pytest.fail("trained again"))
    md = ab.run(CONFIGS, "short", runs_dir=tmp_path / "runs", out=tmp_path / "out", seeds=[0])
    text = md.read_text()
    assert "| B01 |" in text and "| 7.2352 | 4.0000 | 3.0000 | 6.0000 | - | - | 12 |" in text
    assert "| B02 |" in text and "-0.1000 | -0.2381 |" in text
    assert (tmp_path / "out" / "ablation.png").stat().st_size > 5_000
    # a changed schedule is not reused
    with pytest.raises(pytest.fail.Exception, match="trained again"):
        ab.run(CONFIGS, "short", rows=["b01"], runs_dir=tmp_path / "runs",
               out=tmp_path / "out", epochs=3, seeds=[0])
    with pytest.raises(pytest.fail.Exception, match="trained again"):  # nor another seed
        ab.run(CONFIGS, "short", rows=["b01"], runs_dir=tmp_path / "runs",
               out=tmp_path / "out", seeds=[1])


def test_rows_over_seeds_show_mean_std_and_mark_steps_inside_the_noise(tmp_path, monkeypatch):
    rows = {r.key: r for r in ab.discover(CONFIGS)}
    # B04 -> B05: -0.5, far outside the seed spread; B05 -> B06: -0.01, inside it
    for key, values in (("b04", [3.0, 3.1, 2.9]), ("b05", [2.5, 2.6, 2.4]),
                        ("b06", [2.49, 2.59, 2.39])):
        for seed, v in enumerate(values):
            _fake_run(tmp_path / "runs", rows[key], "short", 7, v, seed)
    monkeypatch.setattr(ab.subprocess, "Popen", lambda *a, **k: pytest.fail("trained again"))
    md = ab.run(CONFIGS, "short", rows=["b04", "b05", "b06"], runs_dir=tmp_path / "runs",
                out=tmp_path / "out", seeds=[0, 1, 2], jobs=2)
    text = md.read_text()
    assert "mean ± std over seeds 0, 1, 2" in text
    b05 = next(line for line in text.splitlines() if line.startswith("| B05 |"))
    b06 = next(line for line in text.splitlines() if line.startswith("| B06 |"))
    assert "| 3.5000 ± 0.1000 | 2.5000 ± 0.1000 |" in b05 and "| -0.5000 |" in b05
    assert "| -0.0100 (noise) |" in b06
    assert ab.step_in_noise(ab.Stat(1.0, 0.0, 1), ab.Stat(2.0, 0.0, 1)) is None


class _FakeFit:
    """A ``subprocess.Popen`` of ``grip fit`` that writes validation epochs into the run's
    metrics.csv while it "runs" (one per poll), then exits with ``rc``."""

    def __init__(self, cmd: list[str], stdout, rc: int, epochs: int, calls: list) -> None:
        calls.append(cmd)
        self.run = Path(cmd[cmd.index("--run.dir") + 1]) / cmd[cmd.index("--run.name") + 1]
        self.out, self.rc, self.epochs, self.polls = stdout, rc, epochs, 0
        self.returncode = None

    def wait(self, timeout=None):  # noqa: ANN001, ANN201
        if self.polls < self.epochs:
            self.run.mkdir(parents=True, exist_ok=True)
            rows = "".join(f"{e},{e},,,{2.0 - 0.1 * e}\n" for e in range(self.polls + 1))
            (self.run / "metrics.csv").write_text("epoch,step,test/wsade,test/wsfde,"
                                                  "val/wsade\n" + rows)
            self.polls += 1
            raise subprocess.TimeoutExpired("grip fit", timeout)
        if self.rc:
            self.out.write("Traceback ...\ngrip: error: boom\nlast words\n")
        else:
            with open(self.run / "metrics.csv", "a") as f:
                f.write(f"{self.epochs - 1},99,1.5,3.0,\n")
        self.returncode = self.rc
        return self.rc


def test_fit_gets_base_and_overlay(tmp_path, monkeypatch):
    calls: list = []
    monkeypatch.setattr(ab.subprocess, "Popen",
                        lambda cmd, stdout, **k: _FakeFit(cmd, stdout, 1, 0, calls))
    with pytest.raises(ab.AblationError, match="training failed .*boom .*log: "):
        ab.run(CONFIGS, "short", rows=["b05"], runs_dir=tmp_path / "runs", out=tmp_path / "o",
               seeds=[3])
    (cmd,) = calls
    i = cmd.index("--config")
    assert cmd[i:i + 6] == ["--config", str(BASE), "--config", str(CONFIGS / "paper.yaml"),
                            "--config", str(CONFIGS / "b05_3_blocks.yaml")]
    assert cmd[cmd.index("--run.name") + 1] == "ablation_short_b05_3_blocks_seed3"
    assert cmd[cmd.index("--seed_everything") + 1] == cmd[cmd.index("--data.seed") + 1] == "3"


def test_rows_show_progress_and_where_their_log_is(tmp_path, monkeypatch, capsys):
    calls: list = []
    monkeypatch.setattr(ab.subprocess, "Popen",
                        lambda cmd, stdout, **k: _FakeFit(cmd, stdout, 0, 3, calls))
    monkeypatch.setattr(ab, "train_row", functools.partial(ab.train_row, poll_s=0.01))
    ab.run(CONFIGS, "short", rows=["b05", "b06"], runs_dir=tmp_path / "runs",
           out=tmp_path / "o", seeds=[0], epochs=3)
    out = capsys.readouterr().out
    log = tmp_path / "runs" / "ablation_short_b05_3_blocks_seed0.log"
    assert f"[1/2] B05 seed 0: started, log {log}" in out and log.is_file()
    assert "[1/2] B05 seed 0: epoch 1/3, val/wsade 2.0000" in out
    assert "[2/2] B06 seed 0: epoch 3/3, val/wsade 1.8000" in out
    assert "[2/2] B06 seed 0 (" in out and "WSADE 1.5000" in out


def test_progress_lines_from_parallel_runs_never_interleave(monkeypatch):
    """--jobs 2 reports from two threads: each line must reach stdout in one write."""
    writes: list[str] = []

    class Recorder:
        def write(self, text: str) -> None:
            writes.append(text)
            time.sleep(0.001)  # widen the window a split write would need

        def flush(self) -> None:
            pass

    monkeypatch.setattr(ab.sys, "stdout", Recorder())
    threads = [threading.Thread(target=lambda j=j: [ab._say(f"run {j} line {i}")
                                                   for i in range(20)]) for j in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(writes) == 40 and all(w.endswith("\n") and w.count("\n") == 1 for w in writes)
    assert sorted(writes) == sorted(f"run {j} line {i}\n" for j in range(2) for i in range(20))


def test_fingerprint_follows_the_composed_config(tmp_path):
    folder = tmp_path / "ablation"
    folder.mkdir()
    (tmp_path / ab.BASE_NAME).write_text(BASE.read_text())
    (folder / "b05_x.yaml").write_text("# Ablation row B05: x.\n" + (CONFIGS / "b05_3_blocks.yaml")
                                       .read_text())
    (r,) = ab.discover(folder)
    fp = ab._fingerprint(r, 7, [])
    (folder / "b05_x.yaml").write_text("# a comment\n" + (folder / "b05_x.yaml").read_text())
    assert ab._fingerprint(r, 7, []) == fp
    # a net argument written out at its default is the same run, at another value it is not
    (folder / "b05_x.yaml").write_text((folder / "b05_x.yaml").read_text().replace(
        "num_seq2seq: 1", "num_seq2seq: 1\n      eval_mirror: false"))
    assert "eval_mirror" in r.composed()["model"]["net"]["init_args"]
    assert ab._fingerprint(r, 7, []) == fp
    (folder / "b05_x.yaml").write_text((folder / "b05_x.yaml").read_text().replace(
        "eval_mirror: false", "eval_mirror: true"))
    assert ab._fingerprint(r, 7, []) != fp
    (folder / "b05_x.yaml").write_text((folder / "b05_x.yaml").read_text().replace(
        "eval_mirror: true", "eval_mirror: false"))
    (tmp_path / ab.BASE_NAME).write_text(BASE.read_text().replace("lr: 0.001", "lr: 0.002"))
    assert ab._fingerprint(r, 7, []) != fp


def test_unknown_rows_and_schedule():
    with pytest.raises(ab.AblationError, match=r"no rows \['b99'\]"):
        ab.run(CONFIGS, rows=["b99"])
    with pytest.raises(ab.AblationError, match="schedule must be"):
        ab.run(CONFIGS, schedule="medium")
    with pytest.raises(ab.AblationError, match="distinct"):
        ab.run(CONFIGS, seeds=[1, 1])
    with pytest.raises(ab.AblationError, match="--data.seed is set per run"):
        ab.run(CONFIGS, extra=["--data.seed=4"])
    with pytest.raises(ab.AblationError, match="no b\\*.yaml"):
        ab.discover(ROOT / "tests")
    with pytest.raises(ab.AblationError, match="base config not found"):
        ab.discover(CONFIGS, base=ROOT / "configs" / "nope.yaml")


def test_chart_of_one_row_shows_its_bars_without_a_layout_warning():
    # a log axis autoscaled to bar tops cropped a lone row's bars and put its value label
    # outside the axes, so tight_layout warned (seen on `grip ablation --rows b11`)
    rows = [r for r in ab.discover(CONFIGS) if r.key == "b11"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = ab.chart(rows, {"b11": [{"test/wsade": 1.3057}]}, "full")
    low, high = fig.axes[0].get_ylim()
    assert low < 1.3057 / 1.5 and high > 1.3227 * 1.03  # bars and their label inside


def test_chart_names_each_row_and_keeps_a_wide_whisker_on_the_axis():
    """Tick labels say what each row changes (not a bare B01); a std above the mean (B01's
    over three seeds) keeps its lower whisker above zero on the log axis."""
    rows = [r for r in ab.discover(CONFIGS) if r.key in ("b01", "b05")]
    results = {"b01": [{"test/wsade": 2.0}, {"test/wsade": 30.0}, {"test/wsade": 1.0}],
               "b05": [{"test/wsade": 1.6}, {"test/wsade": 1.55}, {"test/wsade": 1.62}]}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = ab.chart(rows, results, "full")
    ax = fig.axes[0]
    ticks = [t.get_text() for t in ax.get_xticklabels()]
    assert ticks == ["B01\ngrip", "B05\n3 blocks"]
    low, _ = ax.get_ylim()
    assert low > 0
    mean = (2.0 + 30.0 + 1.0) / 3
    assert low <= mean * 0.1  # the clipped lower whisker's end is inside the axis
