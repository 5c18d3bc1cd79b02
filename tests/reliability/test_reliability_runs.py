"""Reliability of the training verbs: bad run folders, names, checkpoints, seeds, configs
and signals. Each row is refused with one ``grip: error:`` line (exit 2) before any work,
and every file that was there before is byte-identical after."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from conftest import grip_in_process, tiny_fit_config
from reliability_harness import Case, assert_unchanged, check_error, snapshot

from grip_lightning.train import run_folder
from grip_lightning.train.checkpoint_io import AtomicCheckpointIO


@pytest.fixture(scope="module")
def world(synthetic_scenes: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A tiny config, one trained run (its checkpoints), a user's folder and a truncated
    checkpoint: what the rows point at."""
    root = tmp_path_factory.mktemp("runs_world")
    cfg = tiny_fit_config(synthetic_scenes, root / "runs", limit_train_batches=1,
                          limit_val_batches=1)
    config = root / "tiny.yaml"
    config.write_text(yaml.safe_dump(cfg))
    user = root / "user"
    (user / "checkpoints").mkdir(parents=True)
    (user / "notes.txt").write_text("my notes\n")
    (user / "checkpoints" / "mine.bin").write_bytes(b"\x00\x01")
    rc = subprocess.run([sys.executable, "-m", "grip_lightning.cli", "fit", "--config",
                         str(config), "--trainer.enable_progress_bar", "false"],
                        capture_output=True, text=True, cwd=root)
    assert rc.returncode == 0, rc.stderr[-2000:]
    good = root / "runs" / "tiny" / "checkpoints" / "last.ckpt"
    trunc = root / "trunc.ckpt"
    trunc.write_bytes(good.read_bytes()[:2000])
    garbage = root / "garbage.ckpt"
    garbage.write_bytes(os.urandom(4096))
    binary = root / "binary.yaml"
    binary.write_bytes(os.urandom(512) + b"\x00")
    probe = root / "sideeffect_probe.py"
    probe.write_text(f"open({str(root / 'IMPORTED')!r}, 'w').close()\nclass Net: pass\n")
    return {"root": root, "config": config, "user": user, "trunc": trunc, "garbage": garbage,
            "binary": binary, "data": synthetic_scenes, "runs": root / "runs"}


CASES = [
    Case("run name ..", ("fit", "-c", "{config}", "--run.dir", "{runs}", "--run.name", ".."),
         message=r"run\.name '\.\.'", keep=("{root}",)),
    Case("run name .. with overwrite", ("fit", "-c", "{config}", "--run.dir", "{runs}",
                                        "--run.name", "..", "--run.overwrite", "true"),
         message=r"run\.name '\.\.'", keep=("{root}",)),
    Case("run name with a slash", ("fit", "-c", "{config}", "--run.name", "a/../../b"),
         message=r"run\.name", keep=("{root}",)),
    Case("default_root_dir holds the user's files",
         ("fit", "-c", "{config}", "--trainer.default_root_dir", "{user}",
          "--run.overwrite", "true"),
         message=r"not a grip run folder .*notes\.txt.*trainer\.default_root_dir",
         keep=("{root}",)),
    Case("default_root_dir is the runs folder",
         ("fit", "-c", "{config}", "--trainer.default_root_dir", "{runs}",
          "--run.overwrite", "true"),
         message=r"not a grip run folder", keep=("{root}",)),
    Case("run.dir is the prepared data", ("fit", "-c", "{config}", "--run.dir", "{data}/..",
                                          "--run.name", "{data_name}", "--run.overwrite",
                                          "true"),
         message=r"not a grip run folder", keep=("{data}",)),
    Case("fresh fit over a run", ("fit", "-c", "{config}"),
         message=r"already holds a run.*--run\.overwrite true", keep=("{root}",)),
    Case("resume from a truncated checkpoint", ("fit", "-c", "{config}", "--ckpt_path",
                                                "{trunc}"),
         message=r"trunc\.ckpt: not a readable checkpoint", keep=("{root}",)),
    Case("test a truncated checkpoint", ("test", "-c", "{config}", "--ckpt_path", "{trunc}"),
         message=r"trunc\.ckpt: not a readable checkpoint", keep=("{root}",)),
    Case("validate random bytes", ("validate", "-c", "{config}", "--ckpt_path", "{garbage}"),
         message=r"garbage\.ckpt: not a readable checkpoint", keep=("{root}",)),
    Case("a missing checkpoint", ("test", "-c", "{config}", "--ckpt_path", "{root}/nope.ckpt"),
         message=r"nope\.ckpt: missing", keep=("{root}",)),
    Case("seed_everything -1", ("fit", "-c", "{config}", "--run.name", "s",
                                "--seed_everything", "-1"),
         message=r"seed_everything -1: expected", keep=("{root}",)),
    Case("seed_everything 2**32", ("fit", "-c", "{config}", "--run.name", "s",
                                   "--seed_everything", "4294967296"),
         message=r"seed_everything 4294967296", keep=("{root}",)),
    Case("a net that is not grip's", ("fit", "-c", "{config}", "--run.name", "n",
                                      "--model.net.class_path", "torch.nn.Identity"),
         message=r"model\.net class_path 'torch\.nn\.Identity' is not one of grip's nets",
         keep=("{root}",)),
    Case("a class path with import side effects",
         ("fit", "-c", "{config}", "--run.name", "n", "--model.net.class_path",
          "sideeffect_probe.Net"),
         message=r"sideeffect_probe\.Net", keep=("{root}",)),
    Case("a binary config", ("fit", "--config", "{binary}"),
         message=r"binary\.yaml: not a text file", keep=("{root}",)),
    Case("a missing config", ("fit", "--config", "{root}/nope.yaml"),
         message=r"nope\.yaml: no such config file", keep=("{root}",)),
    Case("a config folder", ("fit", "--config", "{root}"),
         message=r"is a folder", keep=("{root}",)),
    *(Case(f"{flag} {value}", ("fit", "-c", "{config}", "--run.name", "v", flag, value),
           message=message, keep=("{root}",)) for flag, value, message in (
        ("--model.lr", "-1", r"lr must be a finite number > 0, got -1"),
        ("--model.weight_decay", "-1", r"weight_decay must be .* >= 0"),
        ("--model.plot_scenes", "-1", r"plot_scenes must be >= 0"),
        ("--model.net.init_args.dropout", "2", r"dropout .* \[0, 1\], got 2"),
        ("--model.net.init_args.r", "0", r"r must be an integer >= 1"),
        ("--data.batch_size", "0", r"batch sizes must be >= 1"),
        ("--data.d_close", "-3", r"d_close must be a distance >= 0"),
        ("--trainer.max_epochs", "-5", r"trainer: `max_epochs` must be"),
        ("--trainer.gradient_clip_val", "-1", r"trainer\.gradient_clip_val -1\.0: expected"),
        ("--trainer.log_every_n_steps", "0", r"trainer\.log_every_n_steps 0: expected"),
    )),
    Case("a misspelt trainer key", ("fit", "-c", "{config}", "--trainer.max_epocs", "3"),
         message=r"^grip: error: fit: unrecognized arguments: --trainer\.max_epocs 3; did you "
                 r"mean --trainer\.max_epochs\?", keep=("{root}",)),
    Case("a misspelt net argument", ("fit", "-c", "{config}",
                                     "--model.net.init_args.hiden_channels", "3"),
         message=r"'hiden_channels' is not accepted; did you mean hidden_channels\?",
         keep=("{root}",)),
    Case("not a number", ("fit", "-c", "{config}", "--model.lr", "fast"),
         message=r"model\.lr.*fast", keep=("{root}",)),
    Case("--folds above the recordings", ("fit", "-c", "{config}", "--folds", "1000"),
         message=r"--folds 1000: .*recordings", keep=("{root}",)),
]


def _fill(text: str, world: dict) -> str:
    names = {k: str(v) for k, v in world.items()}
    names["data_name"] = Path(world["data"]).name
    return text.format(**names)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_refused_with_one_line_and_nothing_touched(case: Case, world: dict, capsys,
                                                   monkeypatch) -> None:
    monkeypatch.chdir(world["root"])
    monkeypatch.syspath_prepend(str(world["root"]))  # the probe module is importable
    keep = [Path(_fill(k, world)) for k in case.keep]
    before = snapshot(*keep)
    rc, _, err = grip_in_process([_fill(a, world) for a in case.argv], capsys)
    check_error(rc, err, case)
    assert_unchanged(before, snapshot(*keep))
    assert not (world["root"] / "IMPORTED").exists(), "a refused class path was imported"


def test_overwrite_removes_only_what_grip_wrote(world: dict, capsys, tmp_path) -> None:
    """A marked run folder with the user's notes in it: ``--run.overwrite`` trains anew
    and the notes stay."""
    cfg = yaml.safe_load(world["config"].read_text())
    cfg["run"].update(dir=str(tmp_path), name="mine")
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert grip_in_process(["fit", "-c", path], capsys)[0] == 0
    run = tmp_path / "mine"
    assert (run / run_folder.MARKER).is_file()
    (run / "notes.md").write_text("why I ran this\n")
    (run / "checkpoints" / "stale.ckpt").write_bytes(b"old")
    rc, out, err = grip_in_process(["fit", "-c", path, "--run.overwrite", "true"], capsys)
    assert rc == 0, err
    assert (run / "notes.md").read_text() == "why I ran this\n"
    assert not (run / "checkpoints" / "stale.ckpt").exists()  # grip's checkpoints/ went whole
    assert (run / "checkpoints" / "last.ckpt").is_file()


def test_a_run_folder_from_before_the_marker_is_still_grip_s(tmp_path) -> None:
    old = tmp_path / "old_run"
    (old / "checkpoints").mkdir(parents=True)
    for name in ("metrics.csv", "config.yaml", "versions.json", "hparams.yaml", "wandb_id"):
        (old / name).write_text("x")
    assert run_folder.is_run_folder(old)
    run_folder.claim(old, "run.name")
    assert (old / run_folder.MARKER).is_file()
    (tmp_path / "theirs").mkdir()
    (tmp_path / "theirs" / "thesis.tex").write_text("x")
    with pytest.raises(run_folder.RunFolderError, match="thesis.tex"):
        run_folder.claim(tmp_path / "theirs", "run.name")
    with pytest.raises(run_folder.RunFolderError):
        run_folder.clear(tmp_path / "theirs")
    assert (tmp_path / "theirs" / "thesis.tex").read_text() == "x"


def test_a_full_disk_keeps_the_last_good_checkpoint(tmp_path, monkeypatch) -> None:
    """The write fails half-way (ENOSPC): the earlier checkpoint is whole, no temp file."""
    io = AtomicCheckpointIO()
    path = tmp_path / "last.ckpt"
    io.save_checkpoint({"state_dict": {"w": torch.ones(3)}, "epoch": 1}, path)
    good = path.read_bytes()
    real_open = open

    class Full:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.f.close()

        def write(self, data):
            self.f.write(bytes(data)[:100])
            raise OSError(errno.ENOSPC, "No space left on device")

    def fake_open(p, mode="r", *a, **k):
        f = real_open(p, mode, *a, **k)
        return Full(f) if "w" in mode and str(p).endswith(".tmp") else f

    monkeypatch.setattr("builtins.open", fake_open)
    with pytest.raises(OSError, match="No space"):
        io.save_checkpoint({"state_dict": {"w": torch.zeros(300)}, "epoch": 2}, path)
    monkeypatch.undo()
    assert path.read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]
    assert torch.load(path, weights_only=True)["epoch"] == 1


def test_a_full_disk_in_a_verb_is_one_line(monkeypatch, capsys) -> None:
    """An OSError of the machine's state (ENOSPC, EACCES, EROFS) out of any verb: one line
    with the path, exit 2."""
    from grip_lightning.cli import main as cli

    def boom(args):
        raise OSError(errno.ENOSPC, "No space left on device", "/data/out/val.parquet")

    monkeypatch.setattr(cli, "_run_verb", boom)
    assert cli.main(["check-submission", "x"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "grip: error: /data/out/val.parquet: No space left on device"


def test_output_piped_into_head_ends_quietly() -> None:
    """``grip fit --help | head -1``: no BrokenPipeError traceback."""
    proc = subprocess.run(f"{sys.executable} -m grip_lightning.cli fit --help | head -1",
                          shell=True, capture_output=True, text=True)
    assert proc.stdout.strip()
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_seed_runs_die_with_their_parent(sig, world: dict, tmp_path) -> None:
    """SIGTERM to ``grip fit --seeds`` stops its runs (exit 143); even SIGKILL, which the
    parent cannot handle, leaves no run training as an orphan."""
    cfg = yaml.safe_load(world["config"].read_text())
    cfg["run"]["dir"] = str(tmp_path / "runs")
    cfg["trainer"].update(max_epochs=10_000, limit_train_batches=None, limit_val_batches=1)
    path = tmp_path / "long.yaml"
    path.write_text(yaml.safe_dump(cfg))
    parent = subprocess.Popen([sys.executable, "-m", "grip_lightning.cli", "fit", "-c",
                               str(path), "--seeds", "0,1", "--jobs", "2"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    kids: list[int] = []
    while time.monotonic() < deadline and len(kids) < 2:
        time.sleep(0.5)
        kids = _children(parent.pid)
    assert len(kids) == 2, "the two runs did not start"
    time.sleep(3)  # inside the fit (imports done)
    os.kill(parent.pid, sig)
    _, err = parent.communicate(timeout=180)
    if sig == signal.SIGTERM:
        assert parent.returncode == 143, err
        assert "terminated: stopped tiny_seed0, tiny_seed1" in err
    end = time.monotonic() + 60
    while time.monotonic() < end and any(_alive(k) for k in kids):
        time.sleep(0.5)
    assert not any(_alive(k) for k in kids), "a run outlived its parent"


@pytest.mark.parametrize("kwargs, message", [
    ({"lr": float("nan")}, "lr must be a finite"), ({"lr": 0.0}, "lr must be"),
    ({"weight_decay": -0.1}, "weight_decay"), ({"plot_scenes": -2}, "plot_scenes"),
    ({"lr_schedule": "linear"}, "lr_schedule"), ({"ema_decay": 1.0}, "ema_decay")])
def test_the_python_api_refuses_the_same_values(kwargs, message) -> None:
    from grip_lightning.models import GripPP
    from grip_lightning.train.module import GripModule

    with pytest.raises(ValueError, match=message):
        GripModule(GripPP(hidden_channels=8, r=2, num_seq2seq=1, num_blocks=1), **kwargs)



def test_every_verb_is_listed_and_fit_help_starts_with_grip_s_options(capsys) -> None:
    rc, out, _ = grip_in_process(["--help"], capsys)
    assert rc == 0
    listed = out.split("positional arguments:")[1]
    for verb in ("fit", "validate", "test", "prepare", "predict", "dashboard"):
        assert f"\n    {verb} " in listed, verb
    rc, out, _ = grip_in_process(["fit", "--help"], capsys)
    assert rc == 0
    head = out[:1500]
    assert out.startswith("grip fit:") and "--seeds" in head and "--folds" in head
    assert "--jobs" in head and "usage: grip" in out
