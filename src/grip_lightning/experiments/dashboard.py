"""``grip dashboard``: TensorBoard over the runs folder and optuna-dashboard over a sweep's
study, started together on this machine, their URLs printed once they answer.

Both are the projects' own servers (``tensorboard`` and ``optuna-dashboard``, the
``tensorboard`` and ``dashboard`` extras), run as child processes: Ctrl-C or SIGTERM stops
them, and a server that does not come up within ``wait_s`` is an error naming its log.
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from grip_lightning.util.errors import GripError
from grip_lightning.util.processes import stop_children


class DashboardError(GripError):
    """A dashboard that cannot start (missing package, folder or storage, busy port)."""


@dataclass
class Server:
    """One running dashboard: its process, URL and the endpoint that says it is up."""

    name: str
    proc: subprocess.Popen
    url: str
    ready_path: str
    log: Path


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on now (the OS picks it)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _check_port(host: str, port: int, flag: str) -> None:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError as e:
            raise DashboardError(f"{flag} {port}: cannot listen on {host}:{port} "
                                 f"({e.strerror}); choose another {flag}") from None


def tensorboard_cmd(runs: Path, host: str, port: int) -> list[str]:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        raise DashboardError("TensorBoard is not installed: pip install "
                             "'grip-lightning[tensorboard]'") from None
    return [sys.executable, "-m", "tensorboard.main", "--logdir", str(runs), "--host", host,
            "--port", str(port), "--reload_interval", "5"]


def optuna_cmd(storage: str, host: str, port: int) -> list[str]:
    exe = shutil.which("optuna-dashboard") or str(Path(sys.executable).parent /
                                                  "optuna-dashboard")
    if not Path(exe).is_file():
        raise DashboardError("optuna-dashboard is not installed: pip install "
                             "'grip-lightning[dashboard]'")
    return [exe, storage, "--host", host, "--port", str(port)]


def start(name: str, cmd: list[str], url: str, ready_path: str, log: Path) -> Server:
    log.parent.mkdir(parents=True, exist_ok=True)
    out = open(log, "w")  # noqa: SIM115 - the server writes to it while it runs
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL)
    out.close()  # the child holds its own descriptor
    return Server(name, proc, url, ready_path, log)


def wait_ready(servers: list[Server], wait_s: float) -> None:
    """Until each server answers its ready endpoint (HTTP 200), or ``DashboardError``."""
    end = time.monotonic() + wait_s
    pending = list(servers)
    while pending:
        for s in list(pending):
            if s.proc.poll() is not None:
                tail = s.log.read_text(errors="replace").strip().splitlines()[-1:] or [""]
                raise DashboardError(f"{s.name} exited (status {s.proc.returncode}) before it "
                                     f"answered: {tail[0]} (log: {s.log})")
            try:
                with urllib.request.urlopen(s.url + s.ready_path, timeout=2) as r:
                    if r.status == 200:
                        pending.remove(s)
            except (urllib.error.URLError, ConnectionError, TimeoutError, OSError):
                pass
        if pending and time.monotonic() > end:
            names = ", ".join(f"{s.name} (log: {s.log})" for s in pending)
            raise DashboardError(f"{names}: no answer within {wait_s:.0f} s")
        if pending:
            time.sleep(0.3)


def serve(runs: Path, storage: str | None, host: str, tb_port: int | None,
          optuna_port: int | None, wait_s: float = 90.0, once: bool = False) -> int:
    """Start the dashboards, print their URLs, serve until Ctrl-C / SIGTERM (or, with
    ``once``, stop as soon as both answered: what a check of the setup wants)."""
    runs = Path(runs)
    if not runs.is_dir():
        raise DashboardError(f"{runs}: no such folder (expected the runs folder of grip fit, "
                             "--runs DIR)")
    tb_port = tb_port or free_port(host)
    _check_port(host, tb_port, "--tensorboard_port")
    plan = [("TensorBoard", tensorboard_cmd(runs, host, tb_port),
             f"http://{host}:{tb_port}", "/data/runs", runs / ".dashboard" / "tensorboard.log")]
    if storage:
        optuna_port = optuna_port or free_port(host)
        _check_port(host, optuna_port, "--optuna_port")
        plan.append(("optuna-dashboard", optuna_cmd(storage, host, optuna_port),
                     f"http://{host}:{optuna_port}", "/api/studies",
                     runs / ".dashboard" / "optuna-dashboard.log"))
    servers: list[Server] = []
    stopped = {"sig": 0}

    def on_signal(signum: int, frame: object) -> None:
        stopped["sig"] = signum
        raise KeyboardInterrupt

    before = signal.signal(signal.SIGTERM, on_signal)
    try:
        for args in plan:
            servers.append(start(*args))
        print(f"starting {', '.join(s.name for s in servers)} ...", flush=True)
        wait_ready(servers, wait_s)
        for s in servers:
            what = f"runs in {runs}" if s.name == "TensorBoard" else f"study in {storage}"
            print(f"{s.name}: {s.url}  ({what})", flush=True)
        if once:
            return 0
        print("Ctrl-C stops them", flush=True)
        while all(s.proc.poll() is None for s in servers):
            time.sleep(0.5)
        gone = next(s for s in servers if s.proc.poll() is not None)
        raise DashboardError(f"{gone.name} stopped (status {gone.proc.returncode}; log: "
                             f"{gone.log})")
    except KeyboardInterrupt:
        return 128 + (stopped["sig"] or signal.SIGINT)
    finally:
        with contextlib.suppress(Exception):
            stop_children([s.proc for s in servers], signal.SIGTERM, grace_s=10)
        signal.signal(signal.SIGTERM, before)
