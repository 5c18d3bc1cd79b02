"""Fused CPU kernels in C, compiled on first use and called via ctypes, arguments checked.

``gru_cell.c``: the GRU step's pointwise part. A training step of GRIP++ on CPU spent a
quarter of its time in those ops (~17 tensor passes per step and net layer); one fused C
pass each way does the same math several times faster. Beside it, ``seq2seq_forward`` and
``block_forward``: the one-scene path's whole eval-mode Seq2Seq ensemble, and one
graph-conv block, each in one call, their products through the BLAS ``sgemm_`` torch links
(:func:`blas_sgemm`). ``gcn_block.c``: the BatchNorm,
dropout, shifted-copy, residual and ReLU passes of a graph-conv block (``tail``).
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
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

SOURCES = [Path(__file__).with_name(n) for n in ("gru_cell.c", "gcn_block.c", "attention.c")]
# -ffast-math lets gcc vectorise the gate loops (and the bias sums) freely. It is given to
# the compile step only: linking a shared library with it would pull in crtfastmath.o,
# which turns on flush-to-zero for the whole process.
CFLAGS = ["-O3", "-march=native", "-ffast-math", "-fopenmp", "-fPIC", "-std=c11"]
# the block and attention kernels pass NaN/inf through (ReLU, BatchNorm) as torch does, so that a
# diverging run still stops on its non-finite loss: no finite-math assumptions there
EXTRA_CFLAGS = {name: ["-fno-finite-math-only"] for name in ("gcn_block.c", "attention.c")}

_lib: ctypes.CDLL | None = None
_tried = False


# -- the kernels' signatures, checked on every call ------------------------------------------
class KernelArgumentError(ValueError):
    """A kernel call whose arguments do not match its C signature (a bug in the caller):
    raised instead of letting the C code read or write out of bounds."""


@dataclass(frozen=True)
class Arg:
    """One C parameter. ``kind``: ``f32`` / ``f64`` / ``u8`` / ``s64`` (a tensor passed as a
    pointer; ``s64``: int64),
    ``i64`` / ``double`` (a number), ``i64_out`` (a ``ctypes.c_int64`` passed by reference),
    ``fn`` (a function's address, an int).
    ``size``: the elements the kernel touches, from the integer arguments; ``out``: written
    (must be contiguous); ``strided``: read with its own stride between nets (``ss_*``),
    rows contiguous; ``optional``: may be None (NULL)."""

    name: str
    kind: str
    size: Callable[[dict[str, int]], int] | None = None
    out: bool = False
    strided: bool = False
    optional: bool = False


def _t(name: str, kind: str, size: Callable[[dict[str, int]], int], **kw: bool) -> Arg:
    return Arg(name, kind, size, **kw)


def _i(name: str) -> Arg:
    return Arg(name, "i64")


def _net_rows(width: int, stride: str) -> Callable[[dict[str, int]], int]:
    """S nets of M rows of ``width`` x H, nets ``stride`` elements apart."""
    return lambda a: ((a["S"] - 1) * a[stride] + a["M"] * width * a["H"]) if a["M"] else 0


def _bits(a: dict[str, int]) -> int:
    return (a["R"] * a["C"] + 7) // 8


_SMH, _SM2H, _SM3H = (lambda a, w=w: a["S"] * a["M"] * w * a["H"] for w in (1, 2, 3))
_RC = lambda a: a["R"] * a["C"]  # noqa: E731
_C = lambda a: a["C"]  # noqa: E731
_SLOTS = lambda a: a["max_threads"] * 2 * a["C"]  # noqa: E731


def _att_probs(a: dict[str, int]) -> int:
    return a["G"] * a["H"] * a["T"] * a["S"] * a["S"]


def _s2s_weights(a: dict[str, int]) -> int:
    return seq2seq_sizes(a["M"], a["T"], a["C"], a["H"], a["L"], a["S"], a["chunks"])[0]


def _s2s_work(a: dict[str, int]) -> int:
    return seq2seq_sizes(a["M"], a["T"], a["C"], a["H"], a["L"], a["S"], a["chunks"])[1]


def _s2s_params(a: dict[str, int]) -> int:
    return a["S"] * library().s2s_net_size(a["C"], a["H"], a["L"])


def _s2s_saved(a: dict[str, int]) -> int:
    return library().s2s_saved_size(a["M"], a["T"], a["H"], a["L"], a["S"], a["F"])


def _s2s_train_work(a: dict[str, int]) -> int:
    return library().s2s_work_size(a["M"], a["T"], a["C"], a["H"], a["L"], a["S"], a["F"],
                                   a["chunks"])


#: name -> parameters, in the order of the C prototypes (gru_cell.c, gcn_block.c,
#: attention.c; attention's heads are 16 channels wide: qkv rows of 3 x 16 H)
KERNELS: dict[str, list[Arg]] = {
    "gru_forward": [
        _t("gi", "f32", _net_rows(3, "ss_gi"), strided=True), _i("ss_gi"),
        _t("gh", "f32", _net_rows(3, "ss_gh"), strided=True), _i("ss_gh"),
        _t("b_i", "f32", lambda a: a["S"] * 3 * a["H"], optional=True),
        _t("b_hn", "f32", lambda a: a["S"] * a["H"]),
        _t("h", "f32", _net_rows(1, "ss_h"), strided=True), _i("ss_h"),
        _t("h_new", "f32", _SMH, out=True), _t("rz", "f32", _SM2H, out=True),
        _t("ghn", "f32", _SMH, out=True), _t("n", "f32", _SMH, out=True),
        _i("S"), _i("M"), _i("H"), _t("zeros", "f32", lambda a: 3 * a["H"]),
    ],
    "gru_backward": [
        _t("g", "f32", _SMH), _t("rz", "f32", _SM2H), _t("ghn", "f32", _SMH),
        _t("n", "f32", _SMH), _t("h", "f32", _net_rows(1, "ss_h"), strided=True), _i("ss_h"),
        _t("d_gi", "f32", _SM3H, out=True), _t("d_gh", "f32", _SM3H, out=True),
        _t("d_bi", "f32", lambda a: a["S"] * 3 * a["H"], out=True, optional=True),
        _t("d_bhn", "f32", lambda a: a["S"] * a["H"], out=True),
        _t("d_h", "f32", _SMH, out=True), _i("S"), _i("M"), _i("H"),
        # per-thread bias sums: S*H for b_hn, + S*3H when d_bi is wanted
        _t("partial", "f32", lambda a: a["max_threads"] * a["S"] * a["H"] * (1 + 3 * a["has_d_bi"]),
           out=True),
        _i("max_threads"),
    ],
    "bn_stats": [
        _t("x", "f32", _RC), _i("R"), _i("C"), Arg("eps", "double"),
        _t("partial", "f64", _SLOTS, out=True), _i("max_threads"),
        _t("mean", "f32", _C, out=True), _t("var", "f32", _C, out=True),
        _t("rstd", "f32", _C, out=True),
    ],
    "norm_drop_shift": [
        _t("y", "f32", _RC), _t("scale", "f32", _C), _t("shift", "f32", _C),
        _t("bits", "u8", _bits, optional=True),
        _t("cols", "f32", lambda a: a["R"] * a["K"] * a["C"], out=True),
        _i("R"), _i("T"), _i("C"), _i("K"),
    ],
    "norm_drop_shift_backward1": [
        _t("d_cols", "f32", lambda a: a["R"] * a["K"] * a["C"]), _t("y", "f32", _RC),
        _t("mean", "f32", _C), _t("rstd", "f32", _C), _t("bits", "u8", _bits, optional=True),
        _t("g_y", "f32", _RC, out=True), _i("R"), _i("T"), _i("C"), _i("K"),
        _t("partial", "f64", _SLOTS, out=True), _i("max_threads"), Arg("used", "i64_out"),
    ],
    "reduce_partials": [
        _t("partial", "f64", lambda a: a["used"] * 2 * a["C"]), _i("used"), _i("C"),
        _t("sum_g", "f32", _C, out=True), _t("sum_gh", "f32", _C, out=True),
    ],
    "bn_backward_apply": [
        _t("g", "f32", _RC, out=True), _t("x", "f32", _RC), _t("mean", "f32", _C),
        _t("rstd", "f32", _C), _t("gamma", "f32", _C), _t("sum_g", "f32", _C),
        _t("sum_gh", "f32", _C), _i("R"), _i("C"),
    ],
    "norm_add_relu": [
        _t("u", "f32", _RC), _t("scale", "f32", _C), _t("shift", "f32", _C),
        _t("res", "f32", _RC, optional=True), _t("out", "f32", _RC, out=True), _i("R"), _i("C"),
    ],
    "norm_add_relu_backward1": [
        _t("g_out", "f32", _RC), _t("out", "f32", _RC), _t("u", "f32", _RC),
        _t("mean", "f32", _C), _t("rstd", "f32", _C), _t("g_u", "f32", _RC, out=True),
        _t("g_res", "f32", _RC, out=True, optional=True), _i("R"), _i("C"),
        _t("partial", "f64", _SLOTS, out=True), _i("max_threads"), Arg("used", "i64_out"),
    ],
    "attend_forward": [
        _t("qkv", "f32", lambda a: a["G"] * a["S"] * a["T"] * 48 * a["H"]),
        _t("bias", "f32", lambda a: a["G"] * a["S"] * a["S"] * a["H"]),
        _t("keys", "u8", lambda a: a["G"] * a["T"] * a["S"]),
        _t("out", "f32", lambda a: a["G"] * a["S"] * a["T"] * 16 * a["H"], out=True),
        _t("probs", "f32", _att_probs, out=True),
        _t("work", "f32", lambda a: attend_work_size(a["S"], a["threads"], False), out=True),
        _i("G"), _i("S"), _i("T"), _i("H"), Arg("scale", "double"), _i("threads"),
    ],
    "attend_backward": [
        _t("g_out", "f32", lambda a: a["G"] * a["S"] * a["T"] * 16 * a["H"]),
        _t("qkv", "f32", lambda a: a["G"] * a["S"] * a["T"] * 48 * a["H"]),
        _t("probs", "f32", _att_probs),
        _t("d_qkv", "f32", lambda a: a["G"] * a["S"] * a["T"] * 48 * a["H"], out=True),
        _t("d_bias", "f32", lambda a: a["G"] * a["S"] * a["S"] * a["H"], out=True),
        _t("work", "f32", lambda a: attend_work_size(a["S"], a["threads"], True), out=True),
        _i("G"), _i("S"), _i("T"), _i("H"), Arg("scale", "double"), _i("threads"),
    ],
    "seq2seq_forward": [
        Arg("sgemm", "fn"), Arg("threads_local", "fn", optional=True),
        _t("x", "f32", lambda a: a["M"] * a["T"] * a["C"]),
        _t("start", "f32", lambda a: a["M"] * 2), _t("w", "f32", _s2s_weights),
        _t("preds", "f32", lambda a: a["S"] * a["F"] * a["M"] * 2, out=True),
        _t("out", "f32", lambda a: a["F"] * a["M"] * 2, out=True),
        _t("work", "f32", _s2s_work, out=True), _i("M"), _i("T"), _i("C"), _i("H"), _i("L"),
        _i("S"), _i("F"), _i("residual"), _i("chunks"), _i("threads"),
    ],
    "block_forward": [
        Arg("sgemm", "fn"), Arg("threads_local", "fn", optional=True),
        _t("h", "f32", lambda a: a["n"] * a["r"] * a["T"] * a["Cin"]),
        _t("w", "f32", lambda a: a["K"] * a["C"] * a["Cin"]),
        _t("b", "f32", lambda a: a["K"] * a["C"]),
        _t("gt", "f32", lambda a: a["out_agents"] * a["n"] * a["K"]),
        *(_t(name, "f32", lambda a: a["C"]) for name in ("s1", "t1")),
        _t("tw", "f32", lambda a: a["C"] * a["kt"] * a["C"]), _t("tb", "f32", lambda a: a["C"]),
        *(_t(name, "f32", lambda a: a["C"]) for name in ("s2", "t2")),
        _t("res", "f32", lambda a: a["out_agents"] * a["r"] * a["T"] * a["C"], optional=True),
        _t("out", "f32", lambda a: a["out_agents"] * a["r"] * a["T"] * a["C"], out=True),
        _t("work", "f32", lambda a: block_work_size(a["n"], a["r"], a["T"], a["C"], a["K"],
                                                     a["kt"]), out=True),
        _i("n"), _i("r"), _i("T"), _i("Cin"), _i("C"), _i("K"), _i("kt"), _i("out_agents"),
        _i("threads"),
    ],
    "s2s_train_forward": [
        Arg("sgemm", "fn"), Arg("threads_local", "fn", optional=True),
        _t("x", "f32", lambda a: a["M"] * a["T"] * a["C"]),
        _t("start", "f32", lambda a: a["M"] * 2), _t("w", "f32", _s2s_params),
        _t("rows", "s64", lambda a: a["F"]),
        _t("out", "f32", lambda a: a["M"] * a["F"] * 2, out=True),
        _t("saved", "f32", _s2s_saved, out=True), _t("work", "f32", _s2s_train_work, out=True),
        _i("M"), _i("T"), _i("C"), _i("H"), _i("L"), _i("S"), _i("F"), _i("residual"),
        _i("chunks"), _i("threads"),
    ],
    "s2s_train_backward": [
        Arg("sgemm", "fn"), Arg("threads_local", "fn", optional=True),
        _t("d_out", "f32", lambda a: a["M"] * a["F"] * 2),
        _t("x", "f32", lambda a: a["M"] * a["T"] * a["C"]), _t("w", "f32", _s2s_params),
        _t("rows", "s64", lambda a: a["F"]), _t("saved", "f32", _s2s_saved),
        _t("d_x", "f32", lambda a: a["M"] * a["T"] * a["C"], out=True),
        _t("d_start", "f32", lambda a: a["M"] * 2, out=True),
        _t("d_w", "f32", _s2s_params, out=True), _t("work", "f32", _s2s_train_work, out=True),
        _i("M"), _i("T"), _i("C"), _i("H"), _i("L"), _i("S"), _i("F"), _i("residual"),
        _i("chunks"), _i("threads"),
    ],
}
_CTYPES = {"f32": ctypes.c_void_p, "f64": ctypes.c_void_p, "u8": ctypes.c_void_p,
           "s64": ctypes.c_void_p,
           "i64": ctypes.c_int64, "double": ctypes.c_double, "i64_out": ctypes.c_void_p,
           "fn": ctypes.c_void_p}
#: the C functions that return a size (int64), not in KERNELS: they take only integers
SIZE_FUNCTIONS = {"seq2seq_weights_size": 4, "seq2seq_work_size": 6, "block_work_size": 6,
                  "s2s_net_size": 3, "s2s_saved_size": 6, "s2s_work_size": 8}
_DTYPES = {"f32": torch.float32, "f64": torch.float64, "u8": torch.uint8, "s64": torch.int64}


def _bad(kernel: str, arg: Arg, what: str) -> KernelArgumentError:
    return KernelArgumentError(f"{kernel}({arg.name}): {what}")


def _tensor_ptr(kernel: str, arg: Arg, value: Any, ints: dict[str, int]) -> int | None:
    """The data pointer of ``value`` after checking it can be the C argument ``arg``."""
    if value is None:
        if not arg.optional:
            raise _bad(kernel, arg, "a tensor is required, got None")
        return None
    if not isinstance(value, Tensor):
        raise _bad(kernel, arg, f"expected a tensor, got {type(value).__name__}")
    want = _DTYPES[arg.kind]
    if value.dtype is not want or not value.is_cpu:
        raise _bad(kernel, arg, f"expected a {want} CPU tensor, got {value.dtype} on "
                                f"{value.device}")
    need = arg.size(ints) if arg.size is not None else 0
    if arg.strided:
        if value.dim() and value.stride(-1) != 1 or (
                value.dim() >= 2 and value.size(-2) > 1
                and value.stride(-2) != value.size(-1)):
            raise _bad(kernel, arg, "the rows of each net must be contiguous and packed")
        if need:
            span = value.untyped_storage().nbytes() // value.element_size() \
                - value.storage_offset()
            if span < need:
                raise _bad(kernel, arg, f"the kernel reads {need} elements, the tensor's "
                                        f"storage holds {span} from its start")
    elif not value.is_contiguous():
        raise _bad(kernel, arg, "expected a contiguous tensor")
    elif value.numel() < need:
        raise _bad(kernel, arg, f"the kernel touches {need} elements, the tensor has "
                                f"{value.numel()} (shape {tuple(value.shape)})")
    return value.data_ptr()


def call(kernel: str, *args: Any) -> None:
    """Call a C kernel with tensors and numbers in its prototype's order, each checked
    against ``KERNELS`` first (dtype, device, layout, and that every buffer holds what the
    kernel will read or write): a mismatch is a ``KernelArgumentError``, not a crash."""
    spec = KERNELS[kernel]
    if len(args) != len(spec):
        raise KernelArgumentError(f"{kernel}: takes {len(spec)} arguments "
                                  f"({', '.join(a.name for a in spec)}), got {len(args)}")
    ints: dict[str, int] = {}
    for a, v in zip(spec, args, strict=True):
        if a.kind == "i64":
            if type(v) is not int or v < 0:
                raise _bad(kernel, a, f"expected an int >= 0, got {v!r}")
            ints[a.name] = v
        elif a.optional:  # sizes that depend on a NULL
            ints["has_" + a.name] = v is not None
    c_args: list[Any] = []
    for a, v in zip(spec, args, strict=True):
        kind = a.kind
        if kind == "i64":
            c_args.append(v)
        elif kind == "double":
            if type(v) is not float and type(v) is not int:
                raise _bad(kernel, a, f"expected a float, got {v!r}")
            c_args.append(v)
        elif kind == "fn":
            if v is None and a.optional:
                c_args.append(None)
            elif type(v) is not int or v <= 0:
                raise _bad(kernel, a, f"expected a function address (int > 0), got {v!r}")
            else:
                c_args.append(v)
        elif kind == "i64_out":
            if type(v) is not ctypes.c_int64:
                raise _bad(kernel, a, f"expected a ctypes.c_int64, got {v!r}")
            c_args.append(ctypes.byref(v))
        else:
            c_args.append(_tensor_ptr(kernel, a, v, ints))
    lib = library()
    if lib is None:
        raise RuntimeError("the native kernels are not available (see native.library())")
    getattr(lib, kernel)(*c_args)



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
    for name, spec in KERNELS.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = [_CTYPES[a.kind] for a in spec], None
    for name, count in SIZE_FUNCTIONS.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = [ctypes.c_int64] * count, ctypes.c_int64
    return lib


def library() -> ctypes.CDLL | None:
    """The loaded kernel library, building it on first call; None if unavailable."""
    global _lib, _tried
    if not _tried:
        _tried = True
        _lib = _load()
    return _lib


def seq2seq_sizes(m: int, t: int, c: int, h: int, layers: int, s: int, chunks: int
                  ) -> tuple[int, int]:
    """``seq2seq_forward``'s packed weights and work buffer, in floats (the C code's own
    count)."""
    lib = library()
    if lib is None or min(m, t, c, h, layers, s, chunks) < 1:
        raise KernelArgumentError(f"seq2seq_forward: sizes need M, T, C, H, L, S, chunks >= 1 "
                                  f"and the kernels, got {(m, t, c, h, layers, s, chunks)}")
    return (lib.seq2seq_weights_size(s, c, h, layers),
            lib.seq2seq_work_size(m, t, h, layers, s, chunks))


def attend_work_size(s: int, threads: int, backward: bool) -> int:
    """Floats of scratch ``attend_forward`` / ``attend_backward`` take for ``s`` slots on
    ``threads`` threads: per thread the keys (or values) transposed, 16 rows of
    ``s`` padded to whole vectors, and 5 (8 backward) rows of logits, mask, gradients."""
    return threads * (24 if backward else 21) * ((s + 15) // 16 * 16)


def block_work_size(n: int, r: int, t: int, c: int, k: int, kt: int) -> int:
    """``block_forward``'s work buffer, in floats (the C code's own count)."""
    lib = library()
    if lib is None:
        raise KernelArgumentError("block_forward: the kernels are not available")
    return lib.block_work_size(n, r, t, c, k, kt)


_sgemm: list[int | None] = []
_threads_local: list[int | None] = []


def blas_sgemm() -> int | None:
    """The address of the BLAS ``sgemm_`` (Fortran interface, 32-bit ints) in torch's own
    CPU library, or None where it is not known to be that: torch built without MKL (whose
    LP64 ``sgemm_`` it exports), or no such symbol. Then ``seq2seq_forward`` and
    ``block_forward`` are not used and the one-scene path runs its products as torch
    calls."""
    if not _sgemm:
        _sgemm.append(_find_sgemm())
    return _sgemm[0]


def blas_threads_local() -> int | None:
    """The address of MKL's ``MKL_Set_Num_Threads_Local`` (the C interface, an int by
    value; the lower-case name is Fortran's, by reference) in torch's CPU library, or None:
    ``seq2seq_forward`` sets its threads' BLAS to one thread with it (the parts are its
    parallelism), and back after."""
    if not _threads_local:
        _threads_local.append(_find_mkl("MKL_Set_Num_Threads_Local"))
    return _threads_local[0]


def _find_sgemm() -> int | None:
    return _find_mkl("sgemm_")


def _find_mkl(symbol: str) -> int | None:
    if not torch.backends.mkl.is_available():
        return None
    folder = Path(torch.__file__).parent / "lib"
    for name in ("libtorch_cpu.so", "libtorch_cpu.dylib"):
        try:
            fn = getattr(ctypes.CDLL(str(folder / name)), symbol)
        except (OSError, AttributeError):
            continue
        return ctypes.cast(fn, ctypes.c_void_p).value
    return None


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
    s, m, hid = h.shape
    b_hn = b_hn.reshape(s, hid).contiguous()  # (S, 1, H) slice of the stacked biases
    bi = None if b_i is None else b_i.reshape(s, 3 * hid).contiguous()
    h_new, ghn, n = (h.new_empty(s, m, hid) for _ in range(3))
    rz = h.new_empty(s, m, 2 * hid)
    zeros = _zeros(3 * hid)
    call("gru_forward", gi, gi.stride(0), gh, gh.stride(0), bi, b_hn, h, h.stride(0), h_new,
         rz, ghn, n, s, m, hid, zeros)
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
    g = g.contiguous()
    s, m, hid = h.shape
    d_gi, d_gh = g.new_empty(s, m, 3 * hid), g.new_empty(s, m, 3 * hid)
    d_bi = g.new_empty(s, 1, 3 * hid) if with_b_i else None
    d_b, d_h = g.new_empty(s, 1, hid), g.new_empty(s, m, hid)
    threads = torch.get_num_threads()
    partial = g.new_empty(threads, s * hid * (4 if with_b_i else 1))  # per-thread bias sums
    call("gru_backward", g, rz, ghn, n, h, h.stride(0), d_gi, d_gh, d_bi, d_b, d_h, s, m, hid,
         partial, threads)
    return d_gi, d_gh, d_bi, d_b, d_h
