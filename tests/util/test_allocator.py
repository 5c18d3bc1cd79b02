"""The malloc tuning keeps freed training-step buffers in the process (allocator.py)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

# In a fresh process, one 16 MiB tensor, filled then freed: where glibc put it (its own
# mmap, or the heap) and how much free memory the heap keeps afterwards (mallinfo2).
PROBE = """
import ctypes, torch
from grip_lightning.util.allocator import keep_freed_memory
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks",
                "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = Info
tuned = keep_freed_memory()
before = libc.mallinfo2().hblkhd
buf = torch.ones(4 << 20)
mapped = libc.mallinfo2().hblkhd - before
del buf
print(int(tuned), mapped >> 20, libc.mallinfo2().fordblks >> 20)
"""


def _probe(keep: str) -> tuple[bool, int, int]:
    env = {**os.environ, "GRIP_KEEP_MEMORY": keep}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    return out[0] == "1", int(out[1]), int(out[2])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc" or
                    tuple(map(int, platform.libc_ver()[1].split(".")[:2])) < (2, 33),
                    reason="tunes glibc's malloc (mallinfo2: glibc >= 2.33)")
def test_freed_buffers_stay_on_the_heap() -> None:
    tuned, mapped, kept = _probe("1")
    assert tuned and mapped == 0  # on the heap, not a fresh mmap of its own
    assert kept >= 16  # still held after the free: the next step reuses it, no page faults
    default, mapped, kept = _probe("0")
    assert not default and mapped >= 16  # glibc's default: mmapped, unmapped on free
    assert kept < 16


def test_opt_out_leaves_the_allocator_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    from grip_lightning.util import allocator

    monkeypatch.setattr(allocator, "_applied", None)
    monkeypatch.setenv("GRIP_KEEP_MEMORY", "0")
    assert allocator.keep_freed_memory() is False
