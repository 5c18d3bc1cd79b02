"""The malloc tuning keeps freed training-step buffers in the process (allocator.py)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

PROBE = """
import resource, torch
from grip_lightning.allocator import keep_freed_memory
tuned = keep_freed_memory()
def step():  # ten 8 MiB buffers alive at once, then all freed: a training step's pattern
    bufs = [torch.ones(2 << 20) for _ in range(10)]
    del bufs
step(); step()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    step()
print(int(tuned), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


def _probe(keep: str) -> tuple[bool, int]:
    env = {**os.environ, "GRIP_KEEP_MEMORY": keep}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    return out[0] == "1", int(out[1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="tunes glibc's malloc only")
def test_freed_buffers_are_reused_without_page_faults() -> None:
    tuned, faults_tuned = _probe("1")
    untouched, faults_default = _probe("0")
    assert tuned and not untouched
    # default glibc trims the freed 80 MiB and faults every page back in (~20k a round)
    assert faults_default > 5 * 10_000
    assert faults_tuned * 10 < faults_default


def test_opt_out_leaves_the_allocator_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    from grip_lightning import allocator

    monkeypatch.setattr(allocator, "_applied", None)
    monkeypatch.setenv("GRIP_KEEP_MEMORY", "0")
    assert allocator.keep_freed_memory() is False
