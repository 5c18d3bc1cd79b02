"""Fused CPU kernels in C, compiled on first use and called via ctypes.

``gru_cell.c``: the GRU step's pointwise part. A training step of GRIP++ on CPU spent a
quarter of its time in those ops (~17 tensor passes per step and net layer); one fused C
pass each way does the same math several times faster. ``gcn_block.c``: the BatchNorm,
dropout, shifted-copy, residual and ReLU passes of a graph-conv block (``fused_block``).
Plain C (no torch headers) compiles in about a second with the system's C compiler, so
there is no build step at install time.

The library is cached per source, compiler, flags and CPU in ``$GRIP_NATIVE_CACHE``
(default ``~/.cache/grip_lightning``). Without a working compiler, or with
``GRIP_NATIVE=0``, everything runs on the plain torch ops instead (one warning says so);
results agree to float32 rounding either way.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import torch
from torch import Tensor

SOURCES = [Path(__file__).with_name(n) for n in ("gru_cell.c", "gcn_block.c")]
# -ffast-math lets gcc vectorise the gate loops (and the bias sums) freely. It is given to
# the compile step only: linking a shared library with it would pull in crtfastmath.o,
# which turns on flush-to-zero for the whole process.
CFLAGS = ["-O3", "-march=native", "-ffast-math", "-fopenmp", "-fPIC", "-std=c11"]
# the block kernels pass NaN/inf through (ReLU, BatchNorm) as torch does, so that a
# diverging run still stops on its non-finite loss: no finite-math assumptions there
EXTRA_CFLAGS = {"gcn_block.c": ["-fno-finite-math-only"]}

_lib: ctypes.CDLL | None = None
_tried = False


def _cpu_key() -> str:
    """What -march=native depends on: the CPU's feature flags (cache shared across hosts)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def _build(cc: str, cache: Path) -> Path:
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout
    key = hashlib.sha256(
        b"\0".join([*(src.read_bytes() for src in SOURCES), repr((CFLAGS, EXTRA_CFLAGS)).encode(),
                    version.encode(), _cpu_key().encode()])
    ).hexdigest()[:16]
    target = cache / f"grip_native-{key}.so"
    if target.exists():
        return target
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        objs = [str(Path(tmp) / f"{src.stem}.o") for src in SOURCES]
        lib = Path(tmp) / "grip_native.so"
        cmds = [[cc, *CFLAGS, *EXTRA_CFLAGS.get(src.name, []), "-c", str(src), "-o", obj]
                for src, obj in zip(SOURCES, objs, strict=True)]
        for cmd in [*cmds, [cc, "-shared", "-fopenmp", *objs, "-o", str(lib), "-lm"]]:
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)}: {done.stderr.strip()[:500]}")
        os.replace(lib, target)  # atomic: concurrent builders each publish a whole file
    return target


def _load() -> ctypes.CDLL | None:
    if os.environ.get("GRIP_NATIVE", "1") == "0":
        return None
    cc = _compiler()
    if cc is None:
        warnings.warn("no C compiler found (set CC): the GRU steps and graph-conv blocks "
                      "run on plain torch ops, slower", stacklevel=3)
        return None
    cache = Path(os.environ.get("GRIP_NATIVE_CACHE", Path.home() / ".cache" / "grip_lightning"))
    try:
        lib = ctypes.CDLL(str(_build(cc, cache)))
    except (OSError, RuntimeError) as err:
        warnings.warn(f"could not build the fused kernels ({err}); the GRU steps and "
                      "graph-conv blocks run on plain torch ops, slower", stacklevel=3)
        return None
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    lib.gru_forward.argtypes = [ptr, i64, ptr, i64, ptr, ptr, ptr, i64, ptr, ptr, ptr, ptr,
                                i64, i64, i64, ptr]
    lib.gru_backward.argtypes = [ptr, ptr, ptr, ptr, ptr, i64, ptr, ptr, ptr, ptr, ptr,
                                 i64, i64, i64, ptr, i64]
    lib.gru_forward.restype = lib.gru_backward.restype = None
    dbl = ctypes.c_double
    signatures = {
        "bn_stats": [ptr, i64, i64, dbl, ptr, i64, ptr, ptr, ptr],
        "norm_drop_shift": [ptr, ptr, ptr, ptr, ptr, i64, i64, i64, i64],
        "norm_drop_shift_backward1": [ptr, ptr, ptr, ptr, ptr, ptr, i64, i64, i64, i64,
                                      ptr, i64, ptr],
        "reduce_partials": [ptr, i64, i64, ptr, ptr],
        "bn_backward_apply": [ptr, ptr, ptr, ptr, ptr, ptr, ptr, i64, i64],
        "norm_add_relu": [ptr, ptr, ptr, ptr, ptr, i64, i64],
        "norm_add_relu_backward1": [ptr, ptr, ptr, ptr, ptr, ptr, ptr, i64, i64, ptr, i64,
                                    ptr],
    }
    for name, args in signatures.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, None
    return lib


def library() -> ctypes.CDLL | None:
    """The loaded kernel library, building it on first call; None if unavailable."""
    global _lib, _tried
    if not _tried:
        _tried = True
        _lib = _load()
    return _lib


def set_enabled(enabled: bool) -> None:
    """Turn the kernel on (rebuilding/loading as needed) or off; for tests and benchmarks."""
    global _lib, _tried
    if enabled:
        _tried = False
        os.environ.pop("GRIP_NATIVE", None)
        library()
    else:
        _lib, _tried = None, True


def _rows_ok(t: Tensor, width: int) -> bool:
    """(S, M, width) float32 on CPU with contiguous rows inside each net."""
    m = t.shape[1]
    return (t.dtype == torch.float32 and t.device.type == "cpu" and t.dim() == 3
            and t.stride(2) == 1 and (m <= 1 or t.stride(1) == width))


def usable(gi: Tensor, gh: Tensor, b_hn: Tensor, h: Tensor, b_i: Tensor | None = None
           ) -> bool:
    """Whether the fused kernel can take these GRU-step inputs (else use torch ops)."""
    if library() is None:
        return False
    hid = h.shape[-1]
    return (_rows_ok(gi, 3 * hid) and _rows_ok(gh, 3 * hid) and _rows_ok(h, hid)
            and b_hn.dtype == torch.float32 and b_hn.numel() == h.shape[0] * hid
            and (b_i is None or (b_i.dtype == torch.float32
                                 and b_i.numel() == h.shape[0] * 3 * hid)))


def gru_forward(gi: Tensor, gh: Tensor, b_hn: Tensor, h: Tensor, b_i: Tensor | None = None
                ) -> tuple[Tensor, ...]:
    """Same outputs as ``_gru_math``: (h', rz, ghn, n); inputs as checked by ``usable``.

    ``b_i`` (S, 1, 3H), if given, is added to ``gi`` inside the kernel."""
    lib = library()
    assert lib is not None
    s, m, hid = h.shape
    b_hn = b_hn.reshape(s, hid).contiguous()  # (S, 1, H) slice of the stacked biases
    bi = None if b_i is None else b_i.reshape(s, 3 * hid).contiguous()
    h_new, ghn, n = (h.new_empty(s, m, hid) for _ in range(3))
    rz = h.new_empty(s, m, 2 * hid)
    zeros = _zeros(3 * hid)
    lib.gru_forward(gi.data_ptr(), gi.stride(0), gh.data_ptr(), gh.stride(0),
                    None if bi is None else bi.data_ptr(), b_hn.data_ptr(), h.data_ptr(),
                    h.stride(0), h_new.data_ptr(), rz.data_ptr(), ghn.data_ptr(),
                    n.data_ptr(), s, m, hid, zeros.data_ptr())
    return h_new, rz, ghn, n


_zero_rows: dict[int, Tensor] = {}


def _zeros(width: int) -> Tensor:
    """A cached float32 row of zeros: the kernel's b_i when gi already holds the bias."""
    if width not in _zero_rows:
        _zero_rows[width] = torch.zeros(width, dtype=torch.float32)
    return _zero_rows[width]


def backward_usable(g: Tensor, rz: Tensor, ghn: Tensor, n: Tensor, h: Tensor) -> bool:
    """Whether ``gru_backward`` can take these (saved) tensors."""
    if library() is None:
        return False
    hid = h.shape[-1]
    return (g.dtype == torch.float32 and g.device.type == "cpu" and _rows_ok(h, hid)
            and all(t.dtype == torch.float32 and t.is_contiguous() for t in (rz, ghn, n)))


def gru_backward(g: Tensor, rz: Tensor, ghn: Tensor, n: Tensor, h: Tensor,
                 with_b_i: bool = False) -> tuple[Tensor | None, ...]:
    """Gradients (d_gi, d_gh, d_b_i (S, 1, 3H) or None, d_b_hn (S, 1, H), g * z)."""
    lib = library()
    assert lib is not None
    g = g.contiguous()
    s, m, hid = h.shape
    d_gi, d_gh = g.new_empty(s, m, 3 * hid), g.new_empty(s, m, 3 * hid)
    d_bi = g.new_empty(s, 1, 3 * hid) if with_b_i else None
    d_b, d_h = g.new_empty(s, 1, hid), g.new_empty(s, m, hid)
    threads = torch.get_num_threads()
    partial = g.new_empty(threads, s * hid * (4 if with_b_i else 1))  # per-thread bias sums
    lib.gru_backward(g.data_ptr(), rz.data_ptr(), ghn.data_ptr(), n.data_ptr(),
                     h.data_ptr(), h.stride(0), d_gi.data_ptr(), d_gh.data_ptr(),
                     None if d_bi is None else d_bi.data_ptr(), d_b.data_ptr(),
                     d_h.data_ptr(), s, m, hid, partial.data_ptr(), threads)
    return d_gi, d_gh, d_bi, d_b, d_h
