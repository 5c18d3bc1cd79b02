"""The stacked GRU Seq2Seq ensemble in one C call each way (``gru_cell.c``'s
``s2s_train_forward`` / ``s2s_train_backward``).

Why: in a training step the ensemble's encoder and decoder loops (``Seq2SeqEnsemble.encode``
/ ``decode``: a bmm, a GRU step and their slices per layer and step) were about half of the
step's torch calls each way, each a few microseconds of dispatch and autograd bookkeeping on
matrices of a few hundred rows. Here the same math is one ``autograd.Function``: every
product through the BLAS sgemm torch links (one thread inside each of ``chunks`` parts of
the nets' rows, cut at equal work: rows sorted by horizon decode fewer steps towards the
end), every state the backward needs kept by the forward, the gradients of all nets'
parameters in one flat buffer.

It applies where :func:`usable` says so (eager, CPU float32, GRU, the kernels and sgemm
present, no dispatch mode or autocast); elsewhere ``Seq2SeqEnsemble`` runs its step-by-step
path, the one the tests compare this with. Under ``FlopCounterMode`` (a dispatch mode) the
step-by-step path runs, so ``grip bench`` counts the same products either way.
"""

from __future__ import annotations

import threading
import types
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from grip_lightning.models.fast import native

#: the fused path on (tests and ``grip bench`` turn it off to compare with the step path)
enabled = True
#: the most rows one call runs without gradients (inference); more are cut into slices
SLICE_ROWS = 512


def seq2seq_chunks(rows: int, nets: int, threads: int) -> int:
    """How many equal parts the one-scene Seq2Seq cuts its ``nets`` x ``rows`` into: one a
    thread, so every thread carries the same load (3 nets on 2 threads: a net and a half
    each). Measured on 2 threads, the paper-size net's 3 nets, the call alone, median ms
    (2026-12-24): 12 agents 0.54 against 0.58 a net a part and 0.69 each net halved; 120
    agents 2.57 against 3.25 and 2.74. The training kernels (this module) take as many, cut
    at equal shares of the work rather than of the rows."""
    return max(1, min(threads, rows * nets))


def usable(nets: Sequence[nn.Module], feat: Tensor) -> bool:
    """Whether the fused ensemble can compute this eager call (else the step-by-step
    path; the caller checks for compile / export)."""
    if not enabled or nets[0].lstm or torch._C._len_torch_dispatch_stack():
        return False
    if feat.device.type != "cpu" or feat.dtype != torch.float32 or feat.shape[0] == 0:
        return False
    if torch.is_autocast_enabled("cpu"):
        return False
    if native.library() is None or native.blas_sgemm() is None:
        return False
    params = list(nets[0].parameters())  # nn.GRU's 4 a layer twice, and the head's 2
    return len(params) == 8 * nets[0].encoder.num_layers + 2 and all(
        p.dtype == torch.float32 and p.device.type == "cpu" for p in params)


class _Pool(threading.local):
    """Float32 buffers kept for reuse, per thread. The forward's saved states are tens of MB
    (57 MB for the paper-size net's 3 nets on 650 rows): allocated afresh, every call pays
    the page faults of a new mapping (glibc maps anything over 32 MB anew each time; the
    fused forward ran at 0.5x the step path that way, 2026-12-25)."""

    keep = 2  # a training step's and the one before it, whose graph goes after the next forward

    def __init__(self) -> None:
        self.free: list[Tensor] = []

    def take(self, n: int) -> Tensor:
        """A buffer of at least ``n`` floats: the smallest kept one that holds it, else a
        new one with a quarter to spare (the batches' row counts vary)."""
        fits = [i for i, b in enumerate(self.free) if b.numel() >= n]
        if fits:
            return self.free.pop(min(fits, key=lambda i: self.free[i].numel()))
        return torch.empty(n + n // 4, dtype=torch.float32)

    def give(self, buf: Tensor) -> None:
        self.free.append(buf)
        if len(self.free) > self.keep:
            self.free.pop(min(range(len(self.free)), key=lambda i: self.free[i].numel()))


_pool = _Pool()


class _Lease:
    """A pooled buffer held by an autograd node (``ctx.lease``): back to the pool when the
    node goes, so a graph kept for a second backward (``retain_graph``) keeps its states."""

    def __init__(self, n: int) -> None:
        self.pool, self.buf = _pool, _pool.take(n)

    def __del__(self) -> None:
        self.pool.give(self.buf)


class _Seq2SeqGRU(torch.autograd.Function):
    """(feat, start, rows, dims, *params) -> (M, F, 2), the nets' mean; ``params``: every
    net's parameters in ``nn.Module`` order (the C code's ``w`` layout once flattened)."""

    @staticmethod
    def forward(ctx, feat: Tensor, start: Tensor, rows: Tensor, dims: tuple[int, ...],  # type: ignore[override]  # noqa: ANN001
                *params: Tensor) -> Tensor:
        m, t, c = feat.shape
        hid, layers, s, future, residual = dims
        threads = torch.get_num_threads()
        chunks = seq2seq_chunks(m, s, threads)
        lib = native.library()
        w = torch.cat([p.detach().reshape(-1) for p in params])
        n_saved = lib.s2s_saved_size(m, t, hid, layers, s, future)
        lease = _Lease(n_saved)
        saved = lease.buf[:n_saved]
        work = _Lease(lib.s2s_work_size(m, t, c, hid, layers, s, future, chunks))
        out = feat.new_empty(m, future, 2)
        feat = feat.detach().contiguous()
        native.call("s2s_train_forward", native.blas_sgemm(), native.blas_threads_local(),
                    feat, start.detach().contiguous(), w, rows, out, saved, work.buf, m, t,
                    c, hid, layers, s, future, residual, chunks, threads)
        ctx.save_for_backward(feat, w, rows)
        ctx.lease, ctx.n_saved = lease, n_saved  # not saved_tensors: the pool needs it back
        ctx.dims, ctx.chunks = dims, chunks
        ctx.shapes = [p.shape for p in params]
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, d_out: Tensor) -> tuple[Tensor | None, ...]:  # noqa: ANN001
        feat, w, rows = ctx.saved_tensors
        saved = ctx.lease.buf[: ctx.n_saved]
        m, t, c = feat.shape
        hid, layers, s, future, residual = ctx.dims
        chunks, threads = ctx.chunks, torch.get_num_threads()
        lib = native.library()
        d_x, d_start, d_w = torch.empty_like(feat), feat.new_empty(m, 2), torch.empty_like(w)
        work = _Lease(lib.s2s_work_size(m, t, c, hid, layers, s, future, chunks))
        native.call("s2s_train_backward", native.blas_sgemm(), native.blas_threads_local(),
                    d_out.contiguous(), feat, w, rows, saved, d_x, d_start, d_w, work.buf, m, t,
                    c, hid, layers, s, future, residual, chunks, threads)
        grads = d_w.split([shape.numel() for shape in ctx.shapes])
        return (d_x, d_start, None, None,
                *(g.view(shape) for g, shape in zip(grads, ctx.shapes, strict=True)))


# named as grip's operators are (autograd's metaclass names the backward node after the
# class): a profile shows ``grip::seq2seq_gru`` and ``grip::seq2seq_gruBackward``
_Fused = types.new_class("grip::seq2seq_gru", (_Seq2SeqGRU,))


def seq2seq_gru(nets: Sequence[nn.Module], feat: Tensor, start: Tensor, future: int,
                rows: Sequence[int]) -> Tensor:
    """The mean over ``nets`` (``Seq2Seq`` GRU nets of one shape) of their forecasts:
    feat (M, T, C), start (M, 2) -> (M, future, 2); ``rows[k]``: the rows (a prefix, non-
    increasing in k) decoder step k runs, 0 past them."""
    first = nets[0]
    dims = (first.encoder.hidden_size, first.encoder.num_layers, len(nets), future,
            int(first.decoder_residual))
    params = [p for net in nets for p in net.parameters()]
    m = feat.shape[0]
    tracked = torch.is_grad_enabled() and (feat.requires_grad or start.requires_grad
                                           or any(p.requires_grad for p in params))
    if tracked or m <= SLICE_ROWS:
        return _Fused.apply(feat, start, torch.tensor(list(rows), dtype=torch.int64), dims,
                            *params)
    # no gradient (inference): slices of rows, so the states a call keeps stay bounded
    # (a batch of 128 test scenes is ~2000 rows: 176 MB of states for the paper-size net)
    outs = []
    for a in range(0, m, SLICE_ROWS):
        b = min(m, a + SLICE_ROWS)
        part = torch.tensor([min(max(k - a, 0), b - a) for k in rows], dtype=torch.int64)
        outs.append(_Fused.apply(feat[a:b], start[a:b], part, dims, *params))
    return torch.cat(outs)
