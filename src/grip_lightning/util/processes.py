"""Whether a process still runs: how leftovers of a killed run (a prepare's temp folder, a
sweep worker's RUNNING trial) are told from those of a live one on this host."""

from __future__ import annotations

import os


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
