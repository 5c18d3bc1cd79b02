"""Whether a process still runs: how leftovers of a killed run (a prepare's temp folder, a
sweep worker's RUNNING trial) are told from those of a live one on this host."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from typing import Any

#: set by grip for the ``grip`` processes it starts (seeds, folds, ablation rows): the PID
#: they must not outlive
PARENT_ENV = "GRIP_PARENT_PID"


def pid_alive(pid: int) -> bool:
    """Whether a process with this PID exists (one of another user counts as alive; so does
    one whose state cannot be read, rather than risk a live run's leftovers)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError included: it exists
        return True
    return True


def child_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """The environment for a ``grip`` child process that must end with this one."""
    return {**(os.environ if env is None else env), PARENT_ENV: str(os.getpid())}


def die_with_parent() -> None:
    """In a child started with :func:`child_env`: ask Linux for SIGTERM when the parent
    goes (even by SIGKILL), and stop at once if it is already gone. SIGTERM unwinds a fit
    as Ctrl-C does (checkpoint kept, resumable). Elsewhere a no-op."""
    pid = os.environ.pop(PARENT_ENV, None)
    if not pid or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    try:
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if pid.isdigit() and os.getppid() != int(pid):
        os.kill(os.getpid(), signal.SIGTERM)


def stop_children(procs: list[Any], sig: int, grace_s: float = 120.0) -> None:
    """Send ``sig`` to each running child, wait up to ``grace_s`` for them to save and
    exit, then kill what is left: nothing outlives the parent."""
    import time

    live = [p for p in procs if p.poll() is None]
    for p in live:
        with contextlib.suppress(ProcessLookupError):
            p.send_signal(sig)
    end = time.monotonic() + grace_s
    for p in live:
        try:
            p.wait(timeout=max(0.0, end - time.monotonic()))
        except Exception:  # TimeoutExpired, or a second Ctrl-C while waiting
            p.kill()
            p.wait()
