"""The fused C kernels of GRIP++ as torch custom operators (namespace ``grip``).

Why operators: GripPP has one forward. Its modules call ``grip::gru_cell``,
``grip::norm_drop_shift``, ``grip::norm_add_relu`` and ``grip::attend`` (the agent
attention's logits, softmax and weighted sum) like any torch op, and which kernel
runs is the operator's business: the C kernel of ``native`` (CPU float32, the layouts it
takes), else the same math in torch ops (CUDA, other dtypes, no C compiler,
``GRIP_NATIVE=0``). Each operator has a fake (meta) implementation and a registered
backward (itself an operator, ``*_backward``), so ``torch.compile`` and ``torch.export``
see one opaque node per call instead of failing on a ctypes call or an
``autograd.Function``; the tests run ``torch.library.opcheck`` on each.

``reference`` holds the same functions in plain torch ops (autograd differentiates
them): ``GripPP(backend="torch")`` calls those, the contract the equivalence tests check.
Traces for other runtimes (``torch.jit.trace``, the ONNX exporter) also get the plain ops,
since TorchScript and ONNX readers know no ``grip::`` operators.
"""

from __future__ import annotations

import ctypes
import functools
import types
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.flop_counter import register_flop_formula

from grip_lightning.models.fast import native


def capturing() -> bool:
    """Inside torch.compile / torch.export / torch.jit.trace: the eager-only shortcuts of
    the callers (weight caches, row splits that need a concrete agent count) stand down."""
    exporting = getattr(torch.compiler, "is_exporting", lambda: False)()
    return torch.jit.is_tracing() or exporting or torch.compiler.is_compiling()


def _foreign_trace() -> bool:
    """A trace for a runtime without ``grip::`` operators (TorchScript, ONNX)."""
    return torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()


# -- the math in torch ops (the operators' fallbacks and the reference) ----------------------
def gru_math(gi: Tensor, gh: Tensor, b_hn: Tensor, h: Tensor, b_i: Tensor | None = None
             ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """PyTorch's GRU step (the gate layout of ``nn.GRU``) -> (h', rz, ghn, n); ``gi``
    (+ ``b_i`` if given) holds b_ih and b_hr/b_hz, ``gh`` = h W_hh^T without bias.

    r, z = σ(gi_rz + gh_rz); n = tanh(gi_n + r (gh_n + b_hn)); h' = n + z (h - n).
    """
    dt = gh.dtype  # the matmul's dtype: under autocast, gi / h / b_hn may differ
    if b_i is not None:
        gi = gi + b_i
    gi, b_hn, h = gi.to(dt), b_hn.to(dt), h.to(dt)
    hid = h.shape[-1]
    rz = torch.add(gi[..., : 2 * hid], gh[..., : 2 * hid]).sigmoid_()
    ghn = gh[..., 2 * hid :] + b_hn
    n = torch.addcmul(gi[..., 2 * hid :], rz[..., :hid], ghn).tanh_()
    return torch.lerp(n, h, rz[..., hid:]), rz, ghn, n


def _gru_backward_math(g: Tensor, rz: Tensor, ghn: Tensor, n: Tensor, h: Tensor,
                       with_b_i: bool) -> tuple[Tensor, ...]:
    """The GRU step's gradients written out (autograd's version adds zero-fills and
    concatenations for the sliced gates): (d_gi, d_gh, d_b_hn, d_h, d_b_i or empty)."""
    hid = h.shape[-1]
    r, z = rz[..., :hid], rz[..., hid:]
    d_gi = g.new_empty(*g.shape[:-1], 3 * hid)
    d_ar, d_az, d_an = d_gi.split(hid, dim=-1)
    gz = g * z  # dh' / dh through the update gate
    aten = torch.ops.aten
    aten.tanh_backward.grad_input(g - gz, n, grad_input=d_an)
    aten.sigmoid_backward.grad_input(g * (h - n), z, grad_input=d_az)
    aten.sigmoid_backward.grad_input(d_an * ghn, r, grad_input=d_ar)
    d_gh = torch.empty_like(d_gi)
    d_gh[..., : 2 * hid] = d_gi[..., : 2 * hid]
    d_ghn = torch.mul(d_an, r, out=d_gh[..., 2 * hid :])
    d_bi = d_gi.sum(dim=-2, keepdim=True) if with_b_i else g.new_empty(0)
    return d_gi, d_gh, d_ghn.sum(dim=-2, keepdim=True), gz, d_bi


def unpack_bits(bits: Tensor, n: int) -> Tensor:
    """The first n bits of uint8 ``bits`` as 0/1 uint8, most significant bit of each byte
    first (numpy's ``unpackbits`` order, the one the C kernels read)."""
    shifts = torch.arange(7, -1, -1, dtype=torch.uint8, device=bits.device)
    return ((bits[:, None] >> shifts) & 1).reshape(-1)[:n]


def shifted_columns(x: Tensor, k: int) -> Tensor:
    """(M, T, C) -> (M, T, k*C): block j holds x[:, t + j - k//2] (0 outside), same padding."""
    t = x.shape[1]
    xp = F.pad(x, (0, 0, k // 2, k // 2))
    return torch.cat([xp[:, j : j + t] for j in range(k)], dim=-1)


def _batch_stats(x: Tensor, eps: float) -> tuple[Tensor, Tensor, Tensor]:
    """Per-channel mean, biased variance and 1/sqrt(var + eps) of x (R, C)."""
    var, mean = torch.var_mean(x, dim=0, correction=0)
    return mean, var, (var + eps).rsqrt()


def norm_drop_shift_math(y: Tensor, gamma: Tensor, beta: Tensor, bits: Tensor | None, k: int,
                         t: int, eps: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """y (R = M*T, C) -> (cols (R, k*C), mean, var, rstd): BatchNorm with batch statistics,
    dropout 1/2 keeping element i where bit i of ``bits`` is set (None: no dropout), then the
    time-shifted copies of ``shifted_columns`` that the temporal conv's GEMM reads."""
    r, c = y.shape
    mean, var, rstd = _batch_stats(y, eps)
    a = (y - mean) * (rstd * gamma) + beta
    if bits is not None:
        a = a * (unpack_bits(bits, r * c).view(r, c).to(a.dtype) * 2)
    return shifted_columns(a.view(r // t, t, c), k).view(r, k * c), mean, var, rstd


def norm_add_relu_math(u: Tensor, gamma: Tensor, beta: Tensor, res: Tensor | None, eps: float
                       ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """u, res (R, C) -> (relu(BatchNorm(u) + res), mean, var, rstd), batch statistics."""
    mean, var, rstd = _batch_stats(u, eps)
    v = (u - mean) * (rstd * gamma) + beta
    return torch.relu(v if res is None else v + res), mean, var, rstd


def _bn_backward_math(g: Tensor, x: Tensor, gamma: Tensor, mean: Tensor, rstd: Tensor
                      ) -> tuple[Tensor, Tensor, Tensor]:
    """BatchNorm's backward (batch statistics): g at its output -> (at its input, d_gamma,
    d_beta)."""
    r = x.shape[0]
    xhat = (x - mean) * rstd
    d_beta, d_gamma = g.sum(0), (g * xhat).sum(0)
    return gamma * rstd * (g - d_beta / r - xhat * (d_gamma / r)), d_gamma, d_beta


def attend_math(qkv: Tensor, bias: Tensor, keys: Tensor, heads: int, scale: float
                ) -> tuple[Tensor, Tensor]:
    """Attention within G groups of S slots at each of T steps (``AgentAttention``):
    qkv (G, S, T, 3C) q | k | v, bias (G, S, S, H) a logit bias per (query, key, head),
    keys (G, T, S) bool: the slots that are keys at each step, the diagonal always ->
    (out (G, S, T, C), probs (G, H, T, S, S))."""
    g, size, t, c3 = qkv.shape
    c = c3 // 3
    d = c // heads
    q, k, v = qkv.view(g, size, t, 3, heads, d).permute(3, 0, 2, 4, 1, 5).unbind(0)
    allowed = keys[:, :, None, :] | torch.eye(size, dtype=torch.bool, device=qkv.device)
    logits = torch.matmul(q, k.transpose(-1, -2)) * scale  # (G, T, H, S_q, S_k)
    logits = logits + bias.permute(0, 3, 1, 2)[:, None]
    logits = logits.masked_fill(~allowed[:, :, None], float("-inf"))
    p = torch.softmax(logits, dim=-1)
    out = torch.matmul(p, v).permute(0, 3, 1, 2, 4).reshape(g, size, t, c)
    return out, p.transpose(1, 2)


def _attend_backward_math(g_out: Tensor, qkv: Tensor, probs: Tensor, heads: int, scale: float
                          ) -> tuple[Tensor, Tensor]:
    """(d_qkv, d_bias) of ``attend_math`` from its probs (attention.c's formulas)."""
    g, size, t, c3 = qkv.shape
    c = c3 // 3
    d = c // heads
    q, k, v = qkv.view(g, size, t, 3, heads, d).permute(3, 0, 2, 4, 1, 5).unbind(0)
    p = probs.transpose(1, 2)  # (G, T, H, S, S)
    go = g_out.view(g, size, t, heads, d).permute(0, 2, 3, 1, 4)  # (G, T, H, S, D)
    dp = torch.matmul(go, v.transpose(-1, -2))
    ds = p * (dp - (p * dp).sum(-1, keepdim=True))
    dq = torch.matmul(ds, k) * scale
    dk = torch.matmul(ds.transpose(-1, -2), q) * scale
    dv = torch.matmul(p.transpose(-1, -2), go)
    d_qkv = torch.stack([dq, dk, dv], 3)  # (G, T, H, 3, S, D)
    d_qkv = d_qkv.permute(0, 4, 1, 3, 2, 5).reshape(g, size, t, c3)
    return d_qkv, ds.sum(1).permute(0, 2, 3, 1).contiguous()


# -- the kernels' calls (ctypes) -------------------------------------------------------------
def _partial(c: int) -> Tensor:
    """Per-thread slots for the kernels' deterministic sums (threads x 2C doubles)."""
    return torch.empty(torch.get_num_threads() * 2 * c, dtype=torch.float64)


def _stats(x: Tensor, eps: float) -> tuple[Tensor, Tensor, Tensor]:
    r, c = x.shape
    mean, var, rstd = (x.new_empty(c) for _ in range(3))
    partial = _partial(c)  # held here: a temporary's memory could be reused mid-call
    native.call("bn_stats", x, r, c, eps, partial, torch.get_num_threads(), mean, var, rstd)
    return mean, var, rstd


def _bn_backward(g: Tensor, x: Tensor, gamma: Tensor, mean: Tensor, rstd: Tensor,
                 partial: Tensor, used: ctypes.c_int64) -> tuple[Tensor, Tensor]:
    """BatchNorm's backward from pass 1's per-thread sums: turns g (the gradient at the
    BatchNorm output) into the input's gradient in place; returns (d_gamma, d_beta)."""
    r, c = x.shape
    sum_g, sum_gh = (g.new_empty(c) for _ in range(2))
    native.call("reduce_partials", partial, used.value, c, sum_g, sum_gh)
    native.call("bn_backward_apply", g, x, mean, rstd, gamma.contiguous(), sum_g, sum_gh, r, c)
    return sum_gh, sum_g


def _block_kernel_usable(*tensors: Tensor | None, bits: Tensor | None = None) -> bool:
    """The block kernels take float32 CPU tensors and uint8 CPU bits, once the library
    has loaded."""
    return (native.library() is not None
            and all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors
                    if t is not None)
            and (bits is None or (bits.device.type == "cpu" and bits.dtype == torch.uint8)))


def _eager(forward: Any, setup_context: Any, backward: Any, backward_op: Any) -> Any:
    """An operator's eager twin: its implementation, setup and backward (with the backward
    operator's implementation) in an ``autograd.Function``, so eager calls skip the
    dispatcher (~50 µs a call, 60 calls a training step: measured 25 % of a paper-size
    step) and compute the same numbers with the same code. Under compile / export the
    registered operator runs instead; which one is the operator's business, not the
    model's. The Function is named after the operator (``grip::gru_cell``, its backward
    node ``grip::gru_cellBackward``), so a profile shows the kernels by name
    (``experiments.op_profile``)."""
    # looked up at each call, as the forward's: one definition, whatever wraps it
    backward = functools.partial(backward, bwd=lambda *a: backward_op._init_fn(*a))

    def fwd(ctx: Any, *inputs: Any) -> Any:
        out = forward._init_fn(*inputs)
        setup_context(ctx, inputs, out)
        return out

    def bwd(ctx: Any, *grads: Any) -> Any:
        return backward(ctx, *grads)

    body = {"forward": staticmethod(fwd), "backward": staticmethod(bwd)}
    # types.new_class runs autograd's metaclass, which makes the backward node's class
    # (``_qualname``: CustomOpDef's "grip::name", private like ``_init_fn``; torch < 3)
    Eager = types.new_class(getattr(forward, "_qualname", "Eager"), (torch.autograd.Function,),
                            exec_body=lambda ns: ns.update(body))

    def call(*inputs: Any) -> Any:
        # no autograd at inference (no_grad): the implementation itself, no Function either
        return Eager.apply(*inputs) if torch.is_grad_enabled() else forward._init_fn(*inputs)

    return call


# -- grip::gru_cell --------------------------------------------------------------------------
@torch.library.custom_op("grip::gru_cell", mutates_args=(),
                         schema="(Tensor gi, Tensor gh, Tensor b_hn, Tensor h, Tensor? b_i)"
                                " -> (Tensor, Tensor, Tensor, Tensor)")
def _gru_cell_op(gi, gh, b_hn, h, b_i):  # noqa: ANN001, ANN202
    """One GRU step of S stacked nets: (h', rz, ghn, n), the last three for the backward.
    One fused C pass where ``native.usable`` (float32 CPU), ``gru_math`` elsewhere."""
    h = h if h.dtype == gh.dtype else h.to(gh.dtype)
    if native.usable(gi, gh, b_hn, h, b_i):
        return native.gru_forward(gi, gh, b_hn, h, b_i)
    return tuple(x.contiguous() for x in gru_math(gi, gh, b_hn, h, b_i))


@_gru_cell_op.register_fake
def _(gi, gh, b_hn, h, b_i):  # noqa: ANN001, ANN202
    hid = h.shape[-1]
    lead = h.shape[:-1]
    return (gh.new_empty(*lead, hid), gh.new_empty(*lead, 2 * hid), gh.new_empty(*lead, hid),
            gh.new_empty(*lead, hid))


@torch.library.custom_op("grip::gru_cell_backward", mutates_args=(),
                         schema="(Tensor g, Tensor rz, Tensor ghn, Tensor n, Tensor h, "
                                "bool with_b_i) -> (Tensor, Tensor, Tensor, Tensor, Tensor)")
def _gru_cell_backward_op(g, rz, ghn, n, h, with_b_i):  # noqa: ANN001, ANN202
    """(d_gi, d_gh, d_b_hn, d_h, d_b_i) of ``grip::gru_cell`` (d_b_i empty without b_i);
    one fused C pass where the kernel takes the tensors."""
    if native.backward_usable(g, rz, ghn, n, h):
        d_gi, d_gh, d_bi, d_b, d_h = native.gru_backward(g, rz, ghn, n, h, with_b_i)
        return d_gi, d_gh, d_b, d_h, d_bi if with_b_i else g.new_empty(0)
    return tuple(x.contiguous() for x in _gru_backward_math(g, rz, ghn, n, h, with_b_i))


@_gru_cell_backward_op.register_fake
def _(g, rz, ghn, n, h, with_b_i):  # noqa: ANN001, ANN202
    s, hid = h.shape[0], h.shape[-1]
    lead = h.shape[:-1]
    d_bi = g.new_empty(s, 1, 3 * hid) if with_b_i else g.new_empty(0)
    return (g.new_empty(*lead, 3 * hid), g.new_empty(*lead, 3 * hid), g.new_empty(s, 1, hid),
            g.new_empty(*lead, hid), d_bi)


def _gru_setup(ctx, inputs, output) -> None:  # noqa: ANN001
    gi, gh, b_hn, h, b_i = inputs
    _, rz, ghn, n = output
    ctx.save_for_backward(rz, ghn, n, h if h.dtype == gh.dtype else h.to(gh.dtype))
    ctx.with_b_i = b_i is not None
    ctx.mark_non_differentiable(rz, ghn, n)
    _no_zero_grads(ctx)


def _no_zero_grads(ctx) -> None:  # noqa: ANN001
    """The outputs beyond the first are saved state (non-differentiable): no zero tensor is
    made for each one's gradient (autograd's default; in a training step of the default
    net, 72 tensors of 3.7 M floats in all), the backward gets None for them."""
    ctx.set_materialize_grads(False)


def _gru_backward(ctx, g, *_, bwd=None):  # noqa: ANN001, ANN202
    if g is None:  # h' took no part in what is differentiated
        return None, None, None, None, None
    rz, ghn, n, h = ctx.saved_tensors
    bwd = bwd or torch.ops.grip.gru_cell_backward
    d_gi, d_gh, d_bhn, d_h, d_bi = bwd(g, rz, ghn, n, h, ctx.with_b_i)
    return d_gi, d_gh, d_bhn, d_h, d_bi if ctx.with_b_i else None


_gru_cell_op.register_autograd(_gru_backward, setup_context=_gru_setup)


# -- grip::norm_drop_shift -------------------------------------------------------------------
@torch.library.custom_op("grip::norm_drop_shift", mutates_args=(),
                         schema="(Tensor y, Tensor gamma, Tensor beta, Tensor? bits, int k, "
                                "int t, float eps) -> (Tensor, Tensor, Tensor, Tensor)")
def _norm_drop_shift_op(y, gamma, beta, bits, k, t, eps):  # noqa: ANN001, ANN202
    """(cols, mean, var, rstd) of ``norm_drop_shift_math``: in C one statistics pass and
    one apply pass, where eager torch makes ~12 passes over y."""
    if not _block_kernel_usable(y, gamma, beta, bits=bits):
        return tuple(x.contiguous() for x in
                     norm_drop_shift_math(y, gamma, beta, bits, k, t, eps))
    y = y.contiguous()
    r, c = y.shape
    mean, var, rstd = _stats(y, eps)
    scale = rstd * gamma
    shift = beta - mean * scale
    cols = y.new_empty(r, k * c)
    native.call("norm_drop_shift", y, scale, shift, None if bits is None else bits.contiguous(),
                cols, r, t, c, k)
    return cols, mean, var, rstd


@_norm_drop_shift_op.register_fake
def _(y, gamma, beta, bits, k, t, eps):  # noqa: ANN001, ANN202
    r, c = y.shape
    return y.new_empty(r, k * c), y.new_empty(c), y.new_empty(c), y.new_empty(c)


@torch.library.custom_op("grip::norm_drop_shift_backward", mutates_args=(),
                         schema="(Tensor d_cols, Tensor y, Tensor gamma, Tensor mean, "
                                "Tensor rstd, Tensor? bits, int k, int t) "
                                "-> (Tensor, Tensor, Tensor)")
def _norm_drop_shift_backward_op(d_cols, y, gamma, mean, rstd, bits, k, t):  # noqa: ANN001, ANN202
    """(d_y, d_gamma, d_beta) of ``grip::norm_drop_shift``: two C passes."""
    r, c = y.shape
    if not _block_kernel_usable(d_cols, y, gamma, mean, rstd, bits=bits):
        d = d_cols.reshape(r // t, t, k, c)
        p = k // 2
        g = d[:, :, p].clone()  # block j read step t + j - p: its gradient goes back there
        for j in range(k):
            s = j - p
            if s < 0:
                g[:, : t + s] += d[:, -s:, j]
            elif s > 0:
                g[:, s:] += d[:, : t - s, j]
        g = g.reshape(r, c)
        if bits is not None:
            g = g * (unpack_bits(bits, r * c).view(r, c).to(g.dtype) * 2)
        return tuple(x.contiguous() for x in _bn_backward_math(g, y, gamma, mean, rstd))
    d_cols, y = d_cols.contiguous(), y.contiguous()
    bits = None if bits is None else bits.contiguous()
    g_y, partial, used = torch.empty_like(y), _partial(c), ctypes.c_int64(1)
    native.call("norm_drop_shift_backward1", d_cols, y, mean, rstd, bits, g_y, r, t, c, k,
                partial, torch.get_num_threads(), used)
    d_gamma, d_beta = _bn_backward(g_y, y, gamma, mean, rstd, partial, used)
    return g_y, d_gamma, d_beta


@_norm_drop_shift_backward_op.register_fake
def _(d_cols, y, gamma, mean, rstd, bits, k, t):  # noqa: ANN001, ANN202
    c = y.shape[1]
    return torch.empty_like(y, memory_format=torch.contiguous_format), y.new_empty(c), \
        y.new_empty(c)


def _nds_setup(ctx, inputs, output) -> None:  # noqa: ANN001
    y, gamma, _, bits, k, t, _ = inputs
    _, mean, var, rstd = output
    ctx.save_for_backward(y, gamma, mean, rstd, bits)
    ctx.k, ctx.t = k, t
    ctx.mark_non_differentiable(mean, var, rstd)
    _no_zero_grads(ctx)


def _nds_backward(ctx, d_cols, *_, bwd=None):  # noqa: ANN001, ANN202
    if d_cols is None:
        return None, None, None, None, None, None, None
    y, gamma, mean, rstd, bits = ctx.saved_tensors
    bwd = bwd or torch.ops.grip.norm_drop_shift_backward
    g_y, d_gamma, d_beta = bwd(d_cols, y, gamma, mean, rstd, bits, ctx.k, ctx.t)
    return g_y, d_gamma, d_beta, None, None, None, None


_norm_drop_shift_op.register_autograd(_nds_backward, setup_context=_nds_setup)


# -- grip::norm_add_relu ---------------------------------------------------------------------
@torch.library.custom_op("grip::norm_add_relu", mutates_args=(),
                         schema="(Tensor u, Tensor gamma, Tensor beta, Tensor? res, float eps)"
                                " -> (Tensor, Tensor, Tensor, Tensor)")
def _norm_add_relu_op(u, gamma, beta, res, eps):  # noqa: ANN001, ANN202
    """(out, mean, var, rstd) of ``norm_add_relu_math``: two C passes."""
    if not _block_kernel_usable(u, gamma, beta, res):
        return tuple(x.contiguous() for x in norm_add_relu_math(u, gamma, beta, res, eps))
    u = u.contiguous()
    r, c = u.shape
    mean, var, rstd = _stats(u, eps)
    scale = rstd * gamma
    shift = beta - mean * scale
    out = torch.empty_like(u)
    native.call("norm_add_relu", u, scale, shift, None if res is None else res.contiguous(),
                out, r, c)
    return out, mean, var, rstd


@_norm_add_relu_op.register_fake
def _(u, gamma, beta, res, eps):  # noqa: ANN001, ANN202
    c = u.shape[1]
    return (torch.empty_like(u, memory_format=torch.contiguous_format), u.new_empty(c),
            u.new_empty(c), u.new_empty(c))


@torch.library.custom_op("grip::norm_add_relu_backward", mutates_args=(),
                         schema="(Tensor g_out, Tensor out, Tensor u, Tensor gamma, "
                                "Tensor mean, Tensor rstd, bool has_res) "
                                "-> (Tensor, Tensor, Tensor, Tensor)")
def _norm_add_relu_backward_op(g_out, out, u, gamma, mean, rstd, has_res):  # noqa: ANN001, ANN202
    """(d_u, d_gamma, d_beta, d_res) of ``grip::norm_add_relu`` (d_res empty without res)."""
    r, c = u.shape
    if not _block_kernel_usable(g_out, out, u, gamma, mean, rstd):
        g_v = torch.where(out > 0, g_out, 0.0)
        g_u, d_gamma, d_beta = _bn_backward_math(g_v, u, gamma, mean, rstd)
        g_res = g_v.clone() if has_res else g_out.new_empty(0)
        return g_u.contiguous(), d_gamma, d_beta, g_res.contiguous()
    g_out, out, u = g_out.contiguous(), out.contiguous(), u.contiguous()
    g_u, partial, used = torch.empty_like(u), _partial(c), ctypes.c_int64(1)
    g_res = torch.empty_like(u) if has_res else None
    native.call("norm_add_relu_backward1", g_out, out, u, mean, rstd, g_u, g_res, r, c,
                partial, torch.get_num_threads(), used)
    d_gamma, d_beta = _bn_backward(g_u, u, gamma, mean, rstd, partial, used)
    return g_u, d_gamma, d_beta, g_res if has_res else u.new_empty(0)


@_norm_add_relu_backward_op.register_fake
def _(g_out, out, u, gamma, mean, rstd, has_res):  # noqa: ANN001, ANN202
    c = u.shape[1]
    full = torch.empty_like(u, memory_format=torch.contiguous_format)
    res = torch.empty_like(full) if has_res else u.new_empty(0)
    return full, u.new_empty(c), u.new_empty(c), res


def _nar_setup(ctx, inputs, output) -> None:  # noqa: ANN001
    u, gamma, _, res, _ = inputs
    out, mean, var, rstd = output
    ctx.save_for_backward(u, out, gamma, mean, rstd)
    ctx.has_res = res is not None
    ctx.mark_non_differentiable(mean, var, rstd)
    _no_zero_grads(ctx)


def _nar_backward(ctx, g_out, *_, bwd=None):  # noqa: ANN001, ANN202
    if g_out is None:
        return None, None, None, None, None
    u, out, gamma, mean, rstd = ctx.saved_tensors
    bwd = bwd or torch.ops.grip.norm_add_relu_backward
    g_u, d_gamma, d_beta, g_res = bwd(g_out, out, u, gamma, mean, rstd, ctx.has_res)
    return g_u, d_gamma, d_beta, g_res if ctx.has_res else None, None


_norm_add_relu_op.register_autograd(_nar_backward, setup_context=_nar_setup)


# -- grip::attend ----------------------------------------------------------------------------
def _attend_kernel_usable(qkv: Tensor, heads: int, *tensors: Tensor) -> bool:
    """attention.c takes float32 CPU tensors and heads of 16 channels."""
    return (native.library() is not None and qkv.shape[-1] == 48 * heads
            and all(x.device.type == "cpu" and x.dtype == torch.float32
                    for x in (qkv, *tensors)))


@torch.library.custom_op("grip::attend", mutates_args=(),
                         schema="(Tensor qkv, Tensor bias, Tensor keys, int heads, float scale)"
                                " -> (Tensor, Tensor)")
def _attend_op(qkv, bias, keys, heads, scale):  # noqa: ANN001, ANN202
    """(out, probs) of ``attend_math``: one C call."""
    if not _attend_kernel_usable(qkv, heads, bias):
        return tuple(x.contiguous() for x in attend_math(qkv, bias, keys, heads, scale))
    g, size, t, c3 = qkv.shape
    qkv, bias = qkv.contiguous(), bias.contiguous()
    out = qkv.new_empty(g, size, t, c3 // 3)
    probs = qkv.new_empty(g, heads, t, size, size)
    threads = torch.get_num_threads()
    work = qkv.new_empty(native.attend_work_size(size, threads, False))
    native.call("attend_forward", qkv, bias, keys.contiguous().view(torch.uint8), out, probs,
                work, g, size, t, heads, float(scale), threads)
    return out, probs


@_attend_op.register_fake
def _(qkv, bias, keys, heads, scale):  # noqa: ANN001, ANN202
    g, size, t, c3 = qkv.shape
    return qkv.new_empty(g, size, t, c3 // 3), qkv.new_empty(g, heads, t, size, size)


@torch.library.custom_op("grip::attend_backward", mutates_args=(),
                         schema="(Tensor g_out, Tensor qkv, Tensor probs, int heads, "
                                "float scale) -> (Tensor, Tensor)")
def _attend_backward_op(g_out, qkv, probs, heads, scale):  # noqa: ANN001, ANN202
    """(d_qkv, d_bias) of ``grip::attend``."""
    if not _attend_kernel_usable(qkv, heads, g_out, probs):
        return tuple(x.contiguous() for x in _attend_backward_math(g_out, qkv, probs, heads,
                                                                   scale))
    g, size, t, _ = qkv.shape
    d_qkv, d_bias = torch.empty_like(qkv), qkv.new_empty(g, size, size, heads)
    threads = torch.get_num_threads()
    work = qkv.new_empty(native.attend_work_size(size, threads, True))
    native.call("attend_backward", g_out.contiguous(), qkv.contiguous(), probs.contiguous(),
                d_qkv, d_bias, work, g, size, t, heads, float(scale), threads)
    return d_qkv, d_bias


@_attend_backward_op.register_fake
def _(g_out, qkv, probs, heads, scale):  # noqa: ANN001, ANN202
    g, size, _, _ = qkv.shape
    return (torch.empty_like(qkv, memory_format=torch.contiguous_format),
            qkv.new_empty(g, size, size, heads))


def _attend_setup(ctx, inputs, output) -> None:  # noqa: ANN001
    qkv, _, _, heads, scale = inputs
    _, probs = output
    ctx.save_for_backward(qkv, probs)
    ctx.heads, ctx.scale = heads, scale
    ctx.mark_non_differentiable(probs)
    _no_zero_grads(ctx)


def _attend_backward(ctx, g_out, *_, bwd=None):  # noqa: ANN001, ANN202
    if g_out is None:
        return None, None, None, None, None
    qkv, probs = ctx.saved_tensors
    bwd = bwd or torch.ops.grip.attend_backward
    d_qkv, d_bias = bwd(g_out, qkv, probs, ctx.heads, ctx.scale)
    return d_qkv, d_bias, None, None, None


_attend_op.register_autograd(_attend_backward, setup_context=_attend_setup)


def _attend_flops(qkv_shape, bias_shape, keys_shape, heads, scale, *_, **__) -> int:  # noqa: ANN001
    """The products ``attend_math`` runs, as FlopCounterMode counts its two matmuls:
    2 x (2 G T H S^2 D)."""
    g, size, t, c3 = qkv_shape
    return 4 * g * t * size * size * (c3 // 3)


def _attend_backward_flops(g_shape, qkv_shape, probs_shape, heads, scale, *_, **__  # noqa: ANN001
                           ) -> int:
    """Their gradients: two products each."""
    return 2 * _attend_flops(qkv_shape, None, None, heads, scale)


register_flop_formula(torch.ops.grip.attend)(_attend_flops)
register_flop_formula(torch.ops.grip.attend_backward)(_attend_backward_flops)


# -- what the model calls --------------------------------------------------------------------
_GRU = torch.ops.grip.gru_cell.default
_NDS = torch.ops.grip.norm_drop_shift.default
_NAR = torch.ops.grip.norm_add_relu.default
_GRU_EAGER = _eager(_gru_cell_op, _gru_setup, _gru_backward, _gru_cell_backward_op)
_NDS_EAGER = _eager(_norm_drop_shift_op, _nds_setup, _nds_backward,
                    _norm_drop_shift_backward_op)
_NAR_EAGER = _eager(_norm_add_relu_op, _nar_setup, _nar_backward, _norm_add_relu_backward_op)
_ATT = torch.ops.grip.attend.default
_ATT_EAGER = _eager(_attend_op, _attend_setup, _attend_backward, _attend_backward_op)


def gru_cell(gi: Tensor, gh: Tensor, b_hn: Tensor, h: Tensor, b_i: Tensor | None = None
             ) -> Tensor:
    """h' of one GRU step of S stacked nets (``gru_math``), through ``grip::gru_cell``."""
    if not capturing():  # eager: checked first, it is the cheap test (0.6 µs, the other 3)
        return _GRU_EAGER(gi, gh, b_hn, h, b_i)[0]
    if _foreign_trace():
        return gru_math(gi, gh, b_hn, h, b_i)[0]
    return _GRU(gi, gh, b_hn, h, b_i)[0]


def norm_drop_shift(y: Tensor, gamma: Tensor, beta: Tensor, bits: Tensor | None, k: int,
                    t: int, eps: float) -> tuple[Tensor, Tensor, Tensor]:
    """(cols, mean, var) of ``norm_drop_shift_math``, through ``grip::norm_drop_shift``."""
    if not capturing():  # eager: checked first, it is the cheap test (0.6 µs, the other 3)
        return _NDS_EAGER(y, gamma, beta, bits, k, t, eps)[:3]
    if _foreign_trace():
        return norm_drop_shift_math(y, gamma, beta, bits, k, t, eps)[:3]
    return _NDS(y, gamma, beta, bits, k, t, eps)[:3]


def norm_add_relu(u: Tensor, gamma: Tensor, beta: Tensor, res: Tensor | None, eps: float
                  ) -> tuple[Tensor, Tensor, Tensor]:
    """(out, mean, var) of ``norm_add_relu_math``, through ``grip::norm_add_relu``."""
    if not capturing():  # eager: checked first, it is the cheap test (0.6 µs, the other 3)
        return _NAR_EAGER(u, gamma, beta, res, eps)[:3]
    if _foreign_trace():
        return norm_add_relu_math(u, gamma, beta, res, eps)[:3]
    return _NAR(u, gamma, beta, res, eps)[:3]


def attend(qkv: Tensor, bias: Tensor, keys: Tensor, heads: int, scale: float) -> Tensor:
    """The output of ``attend_math``, through ``grip::attend``. Under a dispatch mode
    (``FlopCounterMode`` in ``grip bench``) through the registered operator, whose FLOP
    formula counts the products the torch ops would."""
    if not capturing() and not torch._C._len_torch_dispatch_stack():
        return _ATT_EAGER(qkv, bias, keys, heads, scale)[0]
    if _foreign_trace():
        return attend_math(qkv, bias, keys, heads, scale)[0]
    return _ATT(qkv, bias, keys, heads, scale)[0]


class Ops(NamedTuple):
    """The fused steps a GripPP calls: the operators, or their plain-torch math."""

    gru_cell: object
    norm_drop_shift: object
    norm_add_relu: object
    attend: object


#: the operators (``GripPP(backend="auto")``)
operators = Ops(gru_cell, norm_drop_shift, norm_add_relu, attend)
#: the same math in plain torch ops, differentiated by autograd (``backend="torch"``)
reference = Ops(lambda gi, gh, b_hn, h, b_i=None: gru_math(gi, gh, b_hn, h, b_i)[0],
                lambda *a: norm_drop_shift_math(*a)[:3],
                lambda *a: norm_add_relu_math(*a)[:3],
                lambda *a: attend_math(*a)[0])
