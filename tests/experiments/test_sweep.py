"""Optuna sweeps: sweep-file checks, trials as runs, pruning, failures, SIGKILL resume, two
workers on one storage (SQLite and a real throwaway PostgreSQL server), the report.

``grip sweep`` runs as a subprocess where a process is what is tested (the worker that is
SIGKILLed, the second worker beside this one, the exit status of a bad file); elsewhere the
same entry point runs in this process (``grip_in_process``), sparing a torch import each."""

from __future__ import annotations

import glob
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from conftest import grip_in_process

from grip_lightning.experiments import sweep as sw

ROOT = Path(__file__).resolve().parents[2]
TINY_FIT = ["--trainer.limit_train_batches=3", "--trainer.limit_val_batches=1",
            "--run.loggers=[csv]", "--model.net.init_args.hidden_channels=8",
            "--model.net.init_args.num_blocks=1", "--model.plot_scenes=0"]


def write_sweep(tmp_path: Path, data_dir: Path, name: str = "s.yaml", **over) -> Path:
    base = yaml.safe_load((ROOT / "configs" / "apolloscape_grip_pp.yaml").read_text())
    base["data"]["data_dir"] = str(data_dir)
    base_path = tmp_path / "base.yaml"
    base_path.write_text(yaml.safe_dump(base))
    spec = {
        "study": "tiny", "base_config": str(base_path), "epochs": 2, "n_trials": 2,
        "sampler": {"name": "random", "seed": 0}, "pruner": {"name": "none"},
        "runs_dir": str(tmp_path / "runs"), "fit_args": TINY_FIT, "heartbeat_s": 5,
        "space": {"data.d_close": {"type": "categorical", "choices": [0.0, 10.0]},
                  "model.net.init_args.r": {"type": "categorical", "choices": [2, 4]}},
    }
    spec.update(over)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def grip_sweep(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline"}
    return subprocess.Popen([sys.executable, "-m", "grip_lightning.cli", "sweep", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=ROOT, **kw)


def grip_sweep_here(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """``grip sweep ARGS`` in this process: (exit status, stdout then stderr)."""
    rc, out, err = grip_in_process(["sweep", *args], capsys)
    return rc, out + err


def attrs(spec_path: Path, number: int) -> dict:
    study = sw.open_study(sw.load_spec(spec_path), None, create=False)
    return next((t.user_attrs for t in study.get_trials(deepcopy=False) if t.number == number),
                {})


def states(spec_path: Path, storage: str | None = None) -> dict[int, str]:
    spec = sw.load_spec(spec_path)
    study = sw.open_study(spec, storage, create=False)
    return {t.number: t.state.name for t in study.get_trials(deepcopy=False)}


# -- the sweep file ---------------------------------------------------------------------------
def test_repository_sweep_file_is_valid():
    spec = sw.load_spec(ROOT / "sweeps" / "apolloscape_grip_pp.yaml")
    paths = {p.path: p for p in spec.params}
    assert 0.0 in paths["data.d_close"].choices
    assert paths["model.net.init_args.r"].choices == [2, 4, 10, 20, 30, 40]
    nb = paths["model.net.init_args.num_blocks"]
    assert (nb.type, nb.low, nb.high) == ("int", 1, 10)
    assert spec.metric == "val/wsade" and spec.direction == "minimize"
    assert spec.n_trials >= 12


@pytest.mark.parametrize("space, pattern", [
    ({"data.d_closer": {"type": "float", "low": 0, "high": 5}},
     r"s\.yaml:\d+: space\.data\.d_closer: \{.*\}: unknown parameter"),
    ({"data.d_close": {"type": "float", "low": 5, "high": 5}},
     r"s\.yaml:\d+: space\.data\.d_close\.high: 5: expected a number above low \(5\): the "
     r"range is empty"),
    ({"data.d_close": {"type": "float", "low": 5, "high": 1}}, r"d_close\.high: 1: .*empty"),
    ({"data.d_close": {"type": "categorical", "choices": []}},
     r"s\.yaml:\d+: space\.data\.d_close\.choices: \[\]: expected a non-empty list"),
    ({"model.net.init_args.rnn": {"type": "float", "low": 0, "high": 1}},
     r"s\.yaml:\d+: space\.model\.net\.init_args\.rnn\.type: 'float': a float range for a "
     r"str setting .*expected type: categorical"),
    ({"model.net.init_args.num_blocks": {"type": "int", "low": 1.5, "high": 3}},
     r"num_blocks\.low: 1\.5: expected an integer \(an int range\)"),
    ({"data.d_close": {"type": "normal", "low": 0, "high": 1}},
     r"d_close\.type: 'normal': expected one of float, int, categorical"),
    ({"model.lr": {"type": "float", "low": 0, "high": 1, "log": True}},
     r"lr\.low: 0: expected a number > 0 \(a log range\)"),
    ({"data.d_close": {"type": "categorical", "choices": ["near", 5]}},
     r"d_close\.choices: 'near': not a number: expected numbers"),
    # values a trial would only fail on (with no word) without these checks
    ({"data.d_close": {"type": "float", "low": 0, "high": float("inf")}},
     r"s\.yaml:\d+: space\.data\.d_close\.high: \.inf: expected a finite number"),
    ({"data.d_close": {"type": "float", "low": float("nan"), "high": 1}},
     r"d_close\.low: \.nan: expected a finite number"),
    ({"data.d_close": {"type": "float", "low": 0, "high": 5, "step": 0}},
     r"d_close\.step: 0: expected a finite number > 0"),
    ({"data.d_close": {"type": "float", "low": 0, "high": 5, "step": -1}},
     r"d_close\.step: -1: expected a finite number > 0"),
    ({"data.d_close": {"type": "float", "low": 0, "high": 5, "step": 6}},
     r"d_close\.step: 6: expected at most high - low \(5\)"),
    ({"model.net.init_args.num_blocks": {"type": "int", "low": 1, "high": 3, "step": 0.5}},
     r"num_blocks\.step: 0\.5: expected an integer"),
    ({"model.lr": {"type": "float", "low": 0.001, "high": 1, "log": True, "step": 0.1}},
     r"lr\.step: 0\.1: expected no step with log: true"),
    ({"model.lr": {"type": "float", "low": 0.001, "high": 1, "log": "yes"}},
     r"lr\.log: 'yes': expected true or false"),
    ({"data.d_close": {"type": "float", "low": "0", "high": 5}},
     r"d_close\.low: '0': expected a finite number"),
    ({"data.d_close": {"low": 0, "high": 5}}, r"d_close\.type: missing: expected one of"),
    ({"data.d_close": {"type": "float", "low": 0, "high": 5, "choices": [1]}},
     r"d_close\.choices: \[1\]: unknown key \(expected one of type, low, high, log, step\)"),
    ({"data.d_close": {"type": "categorical", "choices": [[1, 2]]}},
     r"d_close\.choices: \[\[1, 2\]\]: expected a non-empty list of numbers, strings"),
    ({"data.d_close": "5"}, r"space\.data\.d_close: '5': expected a mapping: type:"),
    ({"data.d_close": {"type": "categorical", "choices": [1]},
      "data": {"d_close": {"type": "categorical", "choices": [2]}}},
     r"space\.data\.d_close: .*given twice"),
])
def test_bad_sweep_files_fail_before_any_trial(space, pattern, tmp_path):
    path = write_sweep(tmp_path, tmp_path, space=space)
    with pytest.raises(sw.SweepError, match=pattern):
        sw.load_spec(path)
    assert not (tmp_path / "runs").exists()


def test_bad_sampler_and_cli_exit(tmp_path):
    path = write_sweep(tmp_path, tmp_path, sampler={"name": "cmaes-ish"})
    with pytest.raises(sw.SweepError, match=r"s\.yaml:\d+: sampler\.name: 'cmaes-ish': "
                       r"expected one of tpe, random, grid$"):
        sw.load_spec(path)
    p = grip_sweep(str(path))
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 2 and "expected one of tpe, random, grid" in out
    assert out.count("grip: error:") == 1 and "Traceback" not in out


def test_misspelt_keys_stop_before_any_trial(tmp_path):
    path = write_sweep(tmp_path, tmp_path, epoch=3)
    with pytest.raises(sw.SweepError, match=r"s\.yaml:\d+: epoch: 3: unknown key .*did you "
                       r"mean 'epochs'\?"):
        sw.load_spec(path)
    path = write_sweep(tmp_path, tmp_path, objective={"metrics": "val/wsade"})
    with pytest.raises(sw.SweepError, match=r"objective\.metrics: 'val/wsade': unknown key"):
        sw.load_spec(path)
    path = write_sweep(tmp_path, tmp_path, pruner={"name": "median", "n_warmup": 1})
    with pytest.raises(sw.SweepError, match=r"pruner\.n_warmup: 1: unknown key .*did you mean "
                       r"'n_warmup_steps'\?"):
        sw.load_spec(path)


def test_a_bad_fit_option_stops_before_any_trial(tmp_path, synthetic_scenes):
    path = write_sweep(tmp_path, synthetic_scenes, fit_args=[*TINY_FIT,
                                                             "--trainer.max_epochz=3"])
    spec = sw.load_spec(path)
    with pytest.raises(sw.SweepError, match=r"s\.yaml:\d+: grip fit refuses a trial's "
                       r"options .*max_epochz"):
        sw.run_sweep(spec)
    assert not (tmp_path / "runs" / "tiny").exists()  # no study, no trial folder


def test_a_sweep_whose_every_trial_failed_exits_non_zero(tmp_path, synthetic_scenes, capsys):
    path = write_sweep(tmp_path, synthetic_scenes, n_trials=2, sampler={"name": "grid"},
                       space={"model.net.init_args.r": {"type": "categorical",
                                                        "choices": [0, -1]}})
    rc, out = grip_sweep_here(capsys, str(path))
    assert rc == 1, out
    assert "grip: error: study tiny: all 2 trials this worker ran failed" in out
    assert "r must be an integer >= 1" in out


def test_a_trial_failing_before_its_run_says_why(tmp_path, synthetic_scenes, capsys,
                                                 monkeypatch):
    """A trial that fails outside its grip fit (here: drawing its values) prints why, and
    counts as this worker's: every trial failed, so the worker exits 1 with the reason
    (such a trial once had no host/pid yet: exit 0 and no word)."""
    path = write_sweep(tmp_path, synthetic_scenes, n_trials=1)

    def refuse(trial, p):
        raise ValueError(f"cannot draw {p.path}")

    monkeypatch.setattr(sw, "suggest", refuse)
    rc, out = grip_sweep_here(capsys, str(path))
    assert rc == 1, out
    assert "  failed: ValueError: cannot draw data.d_close" in out
    assert ("grip: error: study tiny: all 1 trials this worker ran failed; trial 0: "
            "ValueError: cannot draw data.d_close") in out
    assert states(path) == {0: "FAIL"}


def test_report_on_a_study_that_never_ran_writes_nothing(tmp_path, capsys):
    path = write_sweep(tmp_path, tmp_path)
    rc, out = grip_sweep_here(capsys, str(path), "--report")
    assert rc == 2 and "storage: 'sqlite:///" in out and "no such file" in out, out
    assert not (tmp_path / "runs").exists()  # no empty optuna.db, no study folder


def test_report_names_the_options_it_ignores_as_they_are_typed(tmp_path, capsys):
    path = write_sweep(tmp_path, tmp_path)
    rc, out = grip_sweep_here(capsys, str(path), "--report", "--n_trials", "3")
    assert rc == 2 and "--n_trials: 3: expected no --report (it trains nothing)" in out, out


def test_known_paths_include_constructor_arguments(tmp_path):
    path = write_sweep(tmp_path, tmp_path, space={
        "data.alpha": {"type": "float", "low": 0.0001, "high": 0.01, "log": True},  # not in base
        "model.net.init_args.rnn_layers": {"type": "int", "low": 1, "high": 2},
        "model": {"weight_decay": {"type": "float", "low": 0.0, "high": 0.01}},  # nested form
    })
    assert {p.path for p in sw.load_spec(path).params} == {
        "data.alpha", "model.net.init_args.rnn_layers", "model.weight_decay"}


# -- running ----------------------------------------------------------------------------------
def test_trials_are_runs_failures_do_not_stop_and_report(tmp_path, prepared_apollo, capsys):
    path = write_sweep(tmp_path, prepared_apollo, n_trials=3, sampler={"name": "grid"},
                       space={"model.net.init_args.r": {"type": "categorical",
                                                        "choices": [0, 2, 4]}})
    spec = sw.load_spec(path)
    study = sw.run_sweep(spec)
    said = capsys.readouterr().out  # progress: trial k of n, its run folder, each epoch
    assert "trial 2 (3 of 3): r=" in said and f"run {tmp_path / 'runs' / 'tiny'}" in said
    assert said.count("epoch 2/2 val/wsade") == 2 and "failed: r must be" in said
    by_r = {t.params["model.net.init_args.r"]: t for t in study.trials}
    assert by_r[0].state.name == "FAIL"  # r=0 is rejected by the model: recorded, not fatal
    assert by_r[2].state.name == by_r[4].state.name == "COMPLETE"
    run = Path(by_r[4].user_attrs["run_dir"])
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert cfg["model"]["net"]["init_args"]["r"] == 4
    assert cfg["run"]["wandb_group"] == "tiny"
    assert (run / "metrics.csv").is_file()
    # objective = the best val/wsade epoch of the run
    import polars as pl

    vals = pl.read_csv(run / "metrics.csv")["val/wsade"].drop_nulls()
    assert by_r[4].value == pytest.approx(float(vals.min()), rel=1e-6)
    text = sw.report(spec, out=tmp_path / "report")
    assert "best: trial" in text and "fail 1" in text
    assert "model.net.init_args.r: completed trials per choice" in text
    for name in ("optimization_history", "parallel_coordinate", "slice"):
        assert (tmp_path / "report" / f"{name}.png").stat().st_size > 5_000
    # a second run of the finished study trains nothing
    again = sw.run_sweep(spec)
    assert len(again.trials) == 3


def test_trials_over_seeds_score_the_mean(tmp_path, synthetic_scenes):
    """``seeds: [0, 1]``: each trial is two ordinary runs (trial_NNNN_seedS, their seeds in
    their configs), its value the mean of their best val/wsade, the report shows the spread."""
    import polars as pl

    path = write_sweep(tmp_path, synthetic_scenes, n_trials=1, epochs=1, seeds=[0, 1],
                       space={"model.net.init_args.r": {"type": "categorical", "choices": [2]}})
    spec = sw.load_spec(path)
    (t,) = sw.run_sweep(spec).trials
    assert t.state.name == "COMPLETE"
    bests = []
    for seed in (0, 1):
        run = tmp_path / "runs" / "tiny" / f"trial_0000_seed{seed}"
        assert yaml.safe_load((run / "config.yaml").read_text())["data"]["seed"] == seed
        bests.append(float(pl.read_csv(run / "metrics.csv")["val/wsade"].drop_nulls().min()))
    assert t.value == pytest.approx(sum(bests) / 2, rel=1e-6)
    assert t.user_attrs["seed_values"] == pytest.approx({"0": bests[0], "1": bests[1]})
    text = sw.report(spec)
    assert "mean over seeds 0,1 ± sample std" in text and "±" in text.split("best:")[1]
    with pytest.raises(sw.SweepError, match=r"seeds: \[1, 1\]: expected a non-empty list of "
                       "distinct"):
        sw.load_spec(write_sweep(tmp_path, synthetic_scenes, name="b.yaml", seeds=[1, 1]))


def test_trials_over_folds_score_the_mean(tmp_path, synthetic_scenes):
    """``folds: 2``: each trial is one run per validation fold (trial_NNNN_foldF, the fold
    in its config), its value the mean of their best val/wsade."""
    import polars as pl

    path = write_sweep(tmp_path, synthetic_scenes, n_trials=1, epochs=1, folds=2,
                       space={"model.net.init_args.r": {"type": "categorical", "choices": [2]}})
    spec = sw.load_spec(path)
    assert spec.repeats() == [(0, None), (1, None)]
    (t,) = sw.run_sweep(spec).trials
    assert t.state.name == "COMPLETE"
    bests = []
    for fold in (0, 1):
        run = tmp_path / "runs" / "tiny" / f"trial_0000_fold{fold}"
        data = yaml.safe_load((run / "config.yaml").read_text())["data"]
        assert (data["folds"], data["fold"]) == (2, fold)
        bests.append(float(pl.read_csv(run / "metrics.csv")["val/wsade"].drop_nulls().min()))
    assert bests[0] != bests[1]  # two validation sets
    assert t.value == pytest.approx(sum(bests) / 2, rel=1e-6)
    assert t.user_attrs["seed_values"] == pytest.approx({"f0": bests[0], "f1": bests[1]})
    assert "mean over 2 folds ± sample std" in sw.report(spec)
    for bad, match in (({"folds": 1}, "folds: 1: expected an integer >= 2"),
                       ({"folds": "3"}, "folds: '3': expected an integer >= 2"),
                       ({"folds": 2, "fit_args": ["--data.fold=1"]}, "set per run by folds"),
                       ({"folds": 2, "space": {"data.fold": {"type": "categorical",
                                                              "choices": [0, 1]}}},
                        "cannot also be searched")):
        with pytest.raises(sw.SweepError, match=match):
            sw.load_spec(write_sweep(tmp_path, synthetic_scenes, name="b.yaml", **bad))
    both = sw.load_spec(write_sweep(tmp_path, synthetic_scenes, name="c.yaml", folds=2,
                                    seeds=[3]))
    assert both.repeats() == [(0, 3), (1, 3)]
    argv = sw.trial_argv(both, "tiny", 5, {}, "", 3, 1)
    assert "--data.fold=1" in argv and "--seed_everything=3" in argv
    assert argv[argv.index("--run.name") + 1] == "trial_0005_fold1_seed3"


def test_each_trial_logs_its_own_wandb_run(tmp_path, prepared_apollo, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    fit = [a for a in TINY_FIT if a != "--run.loggers=[csv]"]
    path = write_sweep(tmp_path, prepared_apollo, n_trials=2, epochs=1, fit_args=fit,
                       sampler={"name": "grid"},
                       space={"model.net.init_args.r": {"type": "categorical",
                                                        "choices": [2, 4]}})
    study = sw.run_sweep(sw.load_spec(path))
    assert [t.state.name for t in study.trials] == ["COMPLETE", "COMPLETE"]
    ids = set()
    for t in study.trials:
        run_dir = Path(t.user_attrs["run_dir"])
        runs = list((run_dir / "wandb").glob("offline-run-*"))
        run_id = (run_dir / "wandb_id").read_text().strip()
        assert len(runs) == 1 and runs[0].name.endswith(run_id)
        ids.add(run_id)
    assert len(ids) == 2  # never one id per trial number shared across studies


def test_pruned_trials_are_recorded(tmp_path, prepared_apollo):
    path = write_sweep(tmp_path, prepared_apollo, n_trials=1, epochs=3,
                       pruner={"name": "threshold", "upper": 0.001})
    study = sw.run_sweep(sw.load_spec(path))
    (t,) = study.trials
    assert t.state.name == "PRUNED" and list(t.intermediate_values) == [0]


def test_sigkill_mid_trial_then_resume(tmp_path, prepared_apollo, capsys):
    path = write_sweep(tmp_path, prepared_apollo, n_trials=3, epochs=8)
    p = grip_sweep(str(path))
    db = tmp_path / "runs" / "tiny" / "optuna.db"
    deadline = time.time() + 240
    while time.time() < deadline:  # kill while trial 1 runs (trial 0 completed)
        if db.exists():
            try:
                s = states(path)
            except Exception:
                s = {}
            # and trial 1's worker has recorded itself (on a loaded machine a kill can land
            # between optuna creating the trial and the objective writing host and pid)
            if s.get(0) == "COMPLETE" and s.get(1) == "RUNNING" and "pid" in attrs(path, 1):
                break
        time.sleep(0.3)
    else:
        p.kill()
        pytest.fail(f"never saw trial 1 running: {p.communicate()[0][-2000:]}")
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert states(path) == {0: "COMPLETE", 1: "RUNNING"}
    rc, out = grip_sweep_here(capsys, str(path))  # the next worker: this process
    assert rc == 0, out
    assert "marked interrupted trials [1] as failed" in out
    s = states(path)
    assert s[0] == "COMPLETE" and s[1] == "FAIL" and s[2] == "COMPLETE"


def _two_workers(path: Path, storage: str | None, capsys: pytest.CaptureFixture[str]) -> None:
    """Two workers on one study: a ``grip sweep`` process, and this process once that one
    has begun its first trial (so that both run trials, however slow the machine)."""
    extra = ["--storage", storage] if storage else []
    spec = sw.load_spec(path)
    p = grip_sweep(str(path), *extra)
    outs: list[str] = []
    reader = threading.Thread(target=lambda: outs.append(p.communicate(timeout=600)[0]))
    reader.start()  # drains its output while this process runs trials
    deadline = time.time() + 300
    while time.time() < deadline and p.poll() is None:
        try:
            trials = sw.open_study(spec, storage, create=False).get_trials(deepcopy=False)
        except Exception:  # not created yet
            trials = []
        if any(t.user_attrs.get("pid") == p.pid for t in trials):  # its first trial began
            break
        time.sleep(0.3)
    else:
        p.kill()
        reader.join()
        pytest.fail(f"the worker process never ran a trial: {''.join(outs)[-2000:]}")
    try:
        rc, here = grip_sweep_here(capsys, str(path), *extra)
    except BaseException:
        p.kill()  # no worker left behind by a failing test
        raise
    finally:
        reader.join()
    outs.append(here)
    assert p.returncode == 0 and rc == 0, outs
    trials = sw.open_study(spec, storage, create=False).get_trials(deepcopy=False)
    assert sum(t.state.name == "COMPLETE" for t in trials) >= 4
    assert len({t.number for t in trials}) == len(trials)
    assert len({t.user_attrs["pid"] for t in trials}) == 2  # both workers ran trials
    runs = [t.user_attrs["run_dir"] for t in trials]
    assert len(set(runs)) == len(runs)


def test_two_workers_share_sqlite(tmp_path, prepared_apollo, capsys):
    _two_workers(write_sweep(tmp_path, prepared_apollo, n_trials=4, epochs=1), None,
                 capsys)


# -- PostgreSQL: a throwaway cluster on 127.0.0.1 ----------------------------------------------
def _pg_bin(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    cands = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    return cands[-1] if cands else None


@pytest.fixture
def postgres_url():
    initdb, pg_ctl = _pg_bin("initdb"), _pg_bin("pg_ctl")
    if not (initdb and pg_ctl):
        if os.environ.get("CI"):
            pytest.fail("CI: PostgreSQL server binaries (initdb, pg_ctl) not found; "
                        ".ci/run installs Debian's postgresql")
        pytest.skip("PostgreSQL server binaries not installed (apt-get install postgresql)")
    import tempfile

    # not under pytest's tmp folders: those are root-only, and the server runs as postgres
    base = Path(tempfile.mkdtemp(prefix="grip-pg-"))
    data = base / "data"
    prefix: list[str] = []
    if os.geteuid() == 0:  # the server refuses to run as root
        import pwd

        try:
            pwd.getpwnam("postgres")
        except KeyError:
            pytest.fail("running as root and there is no 'postgres' user to run the server")
        shutil.chown(base, "postgres")
        base.chmod(0o777)
        prefix = ["runuser", "-u", "postgres", "--"]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    subprocess.run([*prefix, initdb, "-D", str(data), "-A", "trust", "-U", "postgres"],
                   check=True, capture_output=True)
    opts = f"-p {port} -k {base} -c listen_addresses=127.0.0.1"
    subprocess.run([*prefix, pg_ctl, "-D", str(data), "-o", opts, "-l", str(base / "log"),
                    "-w", "start"], check=True, capture_output=True)
    try:
        yield f"postgresql+psycopg2://postgres@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*prefix, pg_ctl, "-D", str(data), "-m", "immediate", "stop"],
                       capture_output=True)
        shutil.rmtree(base, ignore_errors=True)


def test_two_workers_share_postgresql(tmp_path, prepared_apollo, postgres_url, capsys):
    _two_workers(write_sweep(tmp_path, prepared_apollo, n_trials=4, epochs=1), postgres_url,
                 capsys)


def test_sqlite_schema_race_is_retried(tmp_path, monkeypatch):
    """SQLite reports two workers creating the schema at once as "table ... already
    exists" (an OperationalError, seen in CI): the loser retries instead of failing."""
    import optuna
    from sqlalchemy.exc import OperationalError

    from grip_lightning.experiments import sweep

    real, calls = optuna.storages.RDBStorage, []

    def racing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise OperationalError("CREATE TABLE studies", {}, Exception(
                "table studies already exists"))
        return real(*args, **kwargs)

    monkeypatch.setattr(optuna.storages, "RDBStorage", racing)
    assert sweep.make_storage(f"sqlite:///{tmp_path}/o.db") is not None
    assert len(calls) == 2


def test_unreachable_storage_is_one_line(tmp_path):
    path = write_sweep(tmp_path, tmp_path)
    with pytest.raises(sw.SweepError,
                       match=r"storage: 'postgresql\+psycopg2://.*OperationalError"):
        sw.open_study(sw.load_spec(path), "postgresql+psycopg2://nobody@127.0.0.1:1/none")


def test_large_seeds_and_null_choices(tmp_path):
    import optuna

    path = write_sweep(tmp_path, tmp_path, sampler={"name": "tpe", "seed": 12345})
    spec = sw.load_spec(path)
    study = optuna.create_study(sampler=sw._sampler(spec))
    trial = study.ask()  # before_trial reseeds: must stay inside 0..2**32-1
    assert sw.suggest(trial, spec.params[0]) in (0.0, 10.0)
    argv = sw.trial_argv(spec, "tiny", 0, {"trainer.max_time": None, "data.seed": 3,
                                            "model.loss": "wsade"}, "sqlite://")
    assert "--trainer.max_time=null" in argv and "--data.seed=3" in argv
    assert "--model.loss=wsade" in argv
    bad = write_sweep(tmp_path, tmp_path, name="b.yaml", sampler={"name": "tpe", "seed": -1})
    with pytest.raises(sw.SweepError, match=r"sampler\.seed: -1: expected an integer from 0 "):
        sw.load_spec(bad)


@pytest.mark.parametrize("name", ["random", "tpe"])
def test_samplers_are_seeded_per_trial_through_the_public_api(name):
    """Trial n draws what a fresh sampler seeded from (seed, n) draws: a study is
    reproducible, and workers that start together do not draw the same first values."""
    import optuna

    from grip_lightning.experiments import sweep

    spec = type("S", (), {"sampler": {"name": name, "seed": 3, "n_startup_trials": 2}})()

    def draws(sampler) -> list[float]:
        study = optuna.create_study(sampler=sampler)
        study.optimize(lambda t: t.suggest_float("x", 0.0, 1.0) ** 2, n_trials=4)
        return [t.params["x"] for t in study.trials]

    a, b = draws(sweep._sampler(spec)), draws(sweep._sampler(spec))
    assert a == b and len(set(a)) == 4
    assert type(sweep._sampler(spec)).__name__ == {"random": "RandomSampler",
                                                  "tpe": "TPESampler"}[name]
    # trial 0 alone: what RandomSampler / TPESampler(seed=3 * 1_000_003) draws first
    first = optuna.samplers.RandomSampler(seed=3 * 1_000_003) if name == "random" else \
        optuna.samplers.TPESampler(seed=3 * 1_000_003, n_startup_trials=2)
    assert draws(first)[0] == a[0]
