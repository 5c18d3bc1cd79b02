"""pid_alive: how leftovers of killed runs are told from a live run's."""

from __future__ import annotations

import os
import subprocess
import sys

from grip_lightning.util.processes import pid_alive


def test_this_process_is_alive_and_an_ended_one_is_not():
    assert pid_alive(os.getpid())
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    assert not pid_alive(p.pid)


def test_no_pid_is_never_alive():
    # os.kill(0 or -1, 0) would address a whole process group / every process
    assert not pid_alive(0) and not pid_alive(-1)
