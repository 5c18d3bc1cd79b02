"""The fused C kernel of the GRU step against the torch ops it replaces."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from grip_lightning.models import GripPP
from grip_lightning.models.fast import native
from grip_lightning.models.fast.ops import gru_math as _gru_math


def _gru_cell(*a: torch.Tensor) -> torch.Tensor:
    """h' of grip::gru_cell (b_i optional), through its registered backward."""
    return torch.ops.grip.gru_cell(*a, *([None] if len(a) == 4 else []))[0]

pytestmark = pytest.mark.skipif(native.library() is None, reason="no C compiler here")


def _inputs(s: int, m: int, h: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    # gi as the encoder's per-step slice of an (S, T, M, 3H) tensor: strided between nets
    gi = (3 * torch.randn(s, 4, m, 3 * h, generator=g))[:, 2]
    gh = 3 * torch.randn(s, m, 3 * h, generator=g)
    b_hn = torch.randn(s, 3 * h, generator=g)[:, None, 2 * h :]  # a slice, as stacked
    hid = torch.randn(s, m, h, generator=g)
    return gi, gh, b_hn, hid


@pytest.mark.parametrize(("s", "m", "h"), [(3, 659, 60), (1, 1, 5), (2, 0, 8), (3, 7, 17)])
@pytest.mark.parametrize("with_b_i", [False, True])
def test_forward_equals_torch_ops(s: int, m: int, h: int, with_b_i: bool) -> None:
    gi, gh, b_hn, hid = _inputs(s, m, h)
    b_i = torch.randn(s, 1, 3 * h) if with_b_i else None
    assert native.usable(gi, gh, b_hn, hid, b_i)
    for got, want in zip(native.gru_forward(gi, gh, b_hn, hid, b_i),
                         _gru_math(gi, gh, b_hn, hid, b_i), strict=True):
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize(("s", "m", "h"), [(3, 659, 60), (1, 1, 5), (3, 7, 17)])
@pytest.mark.parametrize("with_b_i", [False, True])
def test_backward_equals_torch_ops(s: int, m: int, h: int, with_b_i: bool) -> None:
    """Same gradients for all inputs as the plain-ops backward (kernel off)."""
    inputs = [*_inputs(s, m, h)] + ([torch.randn(s, 1, 3 * h)] if with_b_i else [])
    inputs = [t.detach().clone().requires_grad_() for t in inputs]
    up = torch.randn(s, m, h, generator=torch.Generator().manual_seed(1))
    got = torch.autograd.grad(_gru_cell(*inputs), inputs, up)
    native.set_enabled(False)
    try:
        want = torch.autograd.grad(_gru_cell(*inputs), inputs, up)
    finally:
        native.set_enabled(True)
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_other_dtypes_and_layouts_fall_back() -> None:
    gi, gh, b_hn, hid = _inputs(2, 5, 4)
    assert not native.usable(gi.double(), gh.double(), b_hn.double(), hid.double())
    assert not native.usable(gi, gh.transpose(0, 1).contiguous().transpose(0, 1), b_hn, hid)


@pytest.mark.parametrize("dropout", [0.0, 0.5])
def test_training_step_native_equals_plain_ops(dropout: float) -> None:
    """A whole GRIP++ forward/backward in training mode (fused GRU steps and block tails,
    the same dropout bits): loss and every gradient agree with the kernels off."""
    from test_models import SMALL, collate, make_scene

    batch = collate([make_scene(6, 1), make_scene(3, 2), make_scene(1, 3)], 8)

    def grads() -> list[torch.Tensor]:
        torch.manual_seed(0)
        model = GripPP(**{**SMALL, "dropout": dropout})
        # a conv bias right before BatchNorm has gradient 0 up to rounding noise: skipped
        params = [p for k, p in model.named_parameters() if not k.endswith("temporal.bias")]
        out = model(*batch)
        return [out, *torch.autograd.grad(out.square().sum(), params)]

    got = grads()
    native.set_enabled(False)
    try:
        want = grads()
    finally:
        native.set_enabled(True)
    for a, b in zip(got, want, strict=True):  # float32 rounding, summed over the graph
        assert (a - b).norm() <= 1e-5 * b.norm() + 1e-6


def test_loading_keeps_denormals() -> None:
    """The library must not switch the process to flush-to-zero (crtfastmath)."""
    tiny = torch.tensor([1e-39], dtype=torch.float32)
    assert (tiny / 2).item() != 0.0


def test_unusable_compiler_warns_and_falls_back(tmp_path) -> None:  # noqa: ANN001
    code = (
        "import warnings, torch\n"
        "from grip_lightning.models.fast import native\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    assert native.library() is None\n"
        "print(w[0].message)\n"
    )
    env = {"CC": "/bin/false", "GRIP_NATIVE_CACHE": str(tmp_path), "PATH": "/usr/bin:/bin"}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, check=True)
    assert "could not build the fused kernels" in done.stdout
    assert "plain torch ops" in done.stdout
    assert not list(tmp_path.glob("*.so"))  # nothing half-written left in the cache


def test_a_mismatched_kernel_call_is_an_error_not_a_crash() -> None:
    """Every kernel argument is checked against its C prototype before the call: dtype,
    device, layout, count, and that each buffer holds what the kernel reads or writes."""
    from grip_lightning.models.fast.native import KERNELS, KernelArgumentError, call

    r, c, threads = 6, 4, torch.get_num_threads()

    def stats_args() -> list:
        return [torch.randn(r, c), r, c, 1e-5, torch.empty(threads * 2 * c, dtype=torch.float64),
                threads, torch.empty(c), torch.empty(c), torch.empty(c)]

    call("bn_stats", *stats_args())  # the right arguments go through
    bad = {
        "too small": (6, torch.empty(c - 1)),
        "float64 for float32": (0, torch.randn(r, c, dtype=torch.float64)),
        "not contiguous": (0, torch.randn(c, r).t()),
        "input shorter than R*C": (0, torch.randn(r - 1, c)),
        "a float for an int": (1, 6.0),
        "a negative count": (2, -4),
        "None for a required tensor": (4, None),
    }
    for why, (k, value) in bad.items():
        args = stats_args()
        args[k] = value
        with pytest.raises(KernelArgumentError, match=r"bn_stats\("):
            call("bn_stats", *args)
        assert why
    with pytest.raises(KernelArgumentError, match="takes 9 arguments"):
        call("bn_stats", *stats_args()[:-1])
    # the GRU step: a gate buffer of the wrong width for H
    gi, gh, b_hn, hid = _inputs(2, 5, 8)
    s, m, h = hid.shape
    outs = [hid.new_empty(s, m, h), hid.new_empty(s, m, 2 * h), hid.new_empty(s, m, h),
            hid.new_empty(s, m, h)]
    args = [gi, gi.stride(0), gh, gh.stride(0), None, b_hn.reshape(s, h).contiguous(), hid,
            hid.stride(0), *outs, s, m, h, torch.zeros(3 * h)]
    call("gru_forward", *args)
    args[2] = gh[:, :, : 2 * h].contiguous()  # (S, M, 2H): the kernel would read past it
    with pytest.raises(KernelArgumentError, match=r"gru_forward\(gh\)"):
        call("gru_forward", *args)
    args[2] = torch.randn(s, m, 4 * h)[:, :, : 3 * h]  # rows not packed: wrong rows read
    with pytest.raises(KernelArgumentError, match="packed"):
        call("gru_forward", *args)
    # the fused Seq2Seq: a weight block one short, and a non-address for the sgemm
    m, t, c, h, layers, nets, chunks = 3, 4, 8, 6, 2, 2, 2
    n_w, n_work = native.seq2seq_sizes(m, t, c, h, layers, nets, chunks)
    s2s = [native.blas_sgemm() or 1, native.blas_threads_local(), torch.randn(m * t, c),
           torch.randn(m, 2), torch.randn(n_w), torch.empty(nets * 6 * m * 2),
           torch.empty(6 * m * 2), torch.empty(n_work), m, t, c, h, layers, nets, 6, 1,
           chunks, 1]
    if native.blas_sgemm() is not None:
        call("seq2seq_forward", *s2s)
        assert torch.isfinite(s2s[6]).all()
        s2s[1] = None  # no MKL thread control: the BLAS's own threading, the same sums
        call("seq2seq_forward", *s2s)
        assert torch.isfinite(s2s[6]).all()
    for k, value, what in ((4, torch.randn(n_w - 1), r"seq2seq_forward\(w\)"),
                           (7, torch.empty(n_work - 1), r"seq2seq_forward\(work\)"),
                           (0, 0, r"seq2seq_forward\(sgemm\)"),
                           (0, None, r"seq2seq_forward\(sgemm\)"),
                           (1, 0, r"seq2seq_forward\(threads_local\)"),
                           (0, 1.5, r"seq2seq_forward\(sgemm\)")):
        args = list(s2s)
        args[k] = value
        with pytest.raises(KernelArgumentError, match=what):
            call("seq2seq_forward", *args)
    with pytest.raises(KernelArgumentError, match=">= 1"):
        native.seq2seq_sizes(0, t, c, h, layers, nets, chunks)
    # the attention: probs one scene short, and qkv rows narrower than 3 x 16 per head
    g, size, t, heads = 2, 5, 3, 2
    att = [torch.randn(g, size, t, 96), torch.randn(g, size, size, heads),
           torch.ones(g, t, size, dtype=torch.uint8), torch.empty(g, size, t, 32),
           torch.empty(g, heads, t, size, size),
           torch.empty(native.attend_work_size(size, 1, False)), g, size, t, heads, 0.25, 1]
    call("attend_forward", *att)
    short = torch.empty(g - 1, heads, t, size, size)
    for k, value, what in ((4, short, r"attend_forward\(probs\)"),
                           (0, torch.randn(g, size, t, 60), r"attend_forward\(qkv\)"),
                           (5, torch.empty(20), r"attend_forward\(work\)")):
        args = list(att)
        args[k] = value
        with pytest.raises(KernelArgumentError, match=what):
            call("attend_forward", *args)
    # the training-mode ensemble: saved states one short, rows not int64, work too small
    lib = native.library()
    n_p = nets * lib.s2s_net_size(c, h, layers)
    n_saved, n_work = lib.s2s_saved_size(m, t, h, layers, nets, 6), lib.s2s_work_size(
        m, t, c, h, layers, nets, 6, chunks)
    train = [native.blas_sgemm() or 1, native.blas_threads_local(), torch.randn(m * t, c),
             torch.randn(m, 2), torch.randn(n_p), torch.full((6,), m), torch.empty(m * 6 * 2),
             torch.empty(n_saved), torch.empty(n_work), m, t, c, h, layers, nets, 6, 1, chunks,
             1]
    if native.blas_sgemm() is not None:
        call("s2s_train_forward", *train)
        assert torch.isfinite(train[6]).all()
    for k, value, what in ((7, torch.empty(n_saved - 1), r"s2s_train_forward\(saved\)"),
                           (5, torch.full((6,), float(m)), r"s2s_train_forward\(rows\)"),
                           (5, torch.full((5,), m), r"s2s_train_forward\(rows\)"),
                           (8, torch.empty(n_work - 1), r"s2s_train_forward\(work\)")):
        args = list(train)
        args[k] = value
        with pytest.raises(KernelArgumentError, match=what):
            call("s2s_train_forward", *args)
    assert set(KERNELS) == {"gru_forward", "gru_backward", "bn_stats", "norm_drop_shift",
                            "norm_drop_shift_backward1", "reduce_partials", "bn_backward_apply",
                            "norm_add_relu", "norm_add_relu_backward1", "seq2seq_forward",
                            "block_forward", "attend_forward", "attend_backward",
                            "s2s_train_forward", "s2s_train_backward"}
