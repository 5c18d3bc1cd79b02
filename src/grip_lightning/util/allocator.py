"""Keep freed memory in the process between training steps (glibc malloc tuning).

PyTorch's CPU tensors come straight from malloc. With glibc's defaults, the many
0.1-30 MB buffers of a training step are returned to the OS when freed (heap trimming,
or mmap for the largest), so the next step takes them back page by page: ~3000 page
faults a step at batch 64, each a kernel entry and a zeroed 4 KiB page, a few percent
of the step. Raising the trim threshold and keeping blocks up to 32 MiB (glibc's
maximum mmap threshold on 64-bit) on the heap lets the next step reuse them; peak
memory is unchanged (the same buffers are live at the peak), the process just keeps it.

``GRIP_KEEP_MEMORY=0`` leaves the allocator alone. Other C libraries (musl, macOS):
nothing to do, and nothing is done.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3  # glibc's mallopt params
TRIM_THRESHOLD = 256 << 20
TOP_PAD = 16 << 20
MMAP_THRESHOLD = 32 << 20

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Tune glibc malloc once per process; True if it is (now or already) tuned."""
    global _applied
    if _applied is None:
        _applied = _apply()
    return _applied


def _apply() -> bool:
    if os.environ.get("GRIP_KEEP_MEMORY", "1") == "0":
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018  (glibc only: musl's mallopt is a no-op)
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    # each returns 1 on success; setting any of them fixes the thresholds (glibc then
    # stops adapting them), so all three are set together
    return all(mallopt(param, value) == 1 for param, value in (
        (_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD),
        (_M_TOP_PAD, TOP_PAD)))
