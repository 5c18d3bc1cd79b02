"""``grip dashboard`` starts TensorBoard and optuna-dashboard on free ports; the runs and
the study are read back through their HTTP APIs; SIGTERM stops both servers."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import grip_in_process

pytest.importorskip("tensorboard")
optuna = pytest.importorskip("optuna")


def _get(url: str) -> object:
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read().decode())


def test_dashboard_serves_the_runs_and_the_study(tmp_path: Path) -> None:
    from torch.utils.tensorboard import SummaryWriter

    runs = tmp_path / "runs"
    with SummaryWriter(str(runs / "tiny_seed0" / "tensorboard")) as w:
        for step in range(3):
            w.add_scalar("val/wsade", 2.0 - 0.1 * step, step)
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    study = optuna.create_study(study_name="demo_study", storage=storage)
    study.optimize(lambda t: t.suggest_float("lr", 1e-4, 1e-2, log=True), n_trials=2)

    proc = subprocess.Popen([sys.executable, "-m", "grip_lightning.cli", "dashboard", "--runs",
                             str(runs), "--storage", storage], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        urls: dict[str, str] = {}
        end = time.monotonic() + 120
        while len(urls) < 2 and time.monotonic() < end:
            line = proc.stdout.readline()
            if not line:
                break
            m = re.match(r"(TensorBoard|optuna-dashboard): (http://\S+)", line)
            if m:
                urls[m.group(1)] = m.group(2)
        assert len(urls) == 2, proc.stderr.read() if proc.poll() is not None else urls
        tb_runs = _get(urls["TensorBoard"] + "/data/runs")
        assert "tiny_seed0/tensorboard" in tb_runs
        studies = _get(urls["optuna-dashboard"] + "/api/studies")["study_summaries"]
        assert [s["study_name"] for s in studies] == ["demo_study"]
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
    assert rc == 143


def test_dashboard_refusals_are_one_line(tmp_path: Path, capsys) -> None:
    rc, _, err = grip_in_process(["dashboard", "--runs", tmp_path / "nope"], capsys)
    assert rc == 2 and err.strip().startswith("grip: error:") and "no such folder" in err
    (tmp_path / "runs").mkdir()
    sweep = tmp_path / "s.yaml"
    sweep.write_text("study: never_ran\nbase_config: configs/apolloscape_grip_pp.yaml\n"
                     "epochs: 1\nn_trials: 1\nruns_dir: " + str(tmp_path / "runs") + "\n"
                     "space:\n  model.lr: {type: float, low: 0.0001, high: 0.01, log: true}\n")
    rc, _, err = grip_in_process(["dashboard", "--runs", tmp_path / "runs", "--sweep", sweep],
                                 capsys)
    assert rc == 2 and "has no storage yet" in err, err
    with socket.socket() as busy:  # a port taken: named by the flag as it is typed
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        rc, _, err = grip_in_process(["dashboard", "--runs", tmp_path / "runs", "--host",
                                      "127.0.0.1", "--tensorboard_port", str(port)], capsys)
    assert rc == 2 and f"--tensorboard_port {port}: cannot listen on" in err, err
    assert err.strip().endswith("choose another --tensorboard_port"), err
