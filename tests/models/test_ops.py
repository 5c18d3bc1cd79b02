"""The ``grip::`` custom operators: opcheck, the C kernels against their torch fallbacks,
the fallbacks against autograd over the plain math."""

from __future__ import annotations

import pytest
import torch
import torch._inductor.config

from grip_lightning.models.fast import native, ops

GRU = torch.ops.grip.gru_cell.default
NDS = torch.ops.grip.norm_drop_shift.default
NAR = torch.ops.grip.norm_add_relu.default
ATT = torch.ops.grip.attend.default


def _gru_inputs(s: int, m: int, h: int, b_i: bool, dtype: torch.dtype = torch.float32,
                seed: int = 0) -> tuple:
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g, dtype=dtype).requires_grad_()

    return rnd(s, m, 3 * h), rnd(s, m, 3 * h), rnd(s, 1, h), rnd(s, m, h), \
        (rnd(s, 1, 3 * h) if b_i else None)


def _attend_inputs(g: int, s: int, t: int, heads: int, d: int, dtype: torch.dtype = torch.float32,
                   seed: int = 0) -> tuple:
    """qkv, bias, keys and the scale of ``grip::attend``: keys at random, one slot that is
    never a key and one step with no key at all (only the diagonal)."""
    gen = torch.Generator().manual_seed(seed)
    qkv = torch.randn(g, s, t, 3 * heads * d, generator=gen, dtype=dtype).requires_grad_()
    bias = torch.randn(g, s, s, heads, generator=gen, dtype=dtype).requires_grad_()
    keys = torch.rand(g, t, s, generator=gen) > 0.3
    keys[:, :, -1] = False
    keys[:, -1] = False
    return qkv, bias, keys, heads, 1.0 / d ** 0.5


def _detached(inputs: tuple) -> tuple:
    return tuple(t.detach() if isinstance(t, torch.Tensor) else t for t in inputs)


def _block_inputs(r: int, c: int, dtype: torch.dtype = torch.float32, seed: int = 0) -> tuple:
    g = torch.Generator().manual_seed(seed)
    y = (torch.randn(r, c, generator=g, dtype=dtype) * 3 + 1).requires_grad_()
    gamma = (torch.rand(c, generator=g, dtype=dtype) + 0.5).requires_grad_()
    beta = torch.randn(c, generator=g, dtype=dtype).requires_grad_()
    bits = torch.randint(0, 256, ((r * c + 7) // 8,), generator=g, dtype=torch.uint8)
    res = torch.randn(r, c, generator=g, dtype=dtype).relu().requires_grad_()
    return y, gamma, beta, bits, res


def _both_ways(fn):  # noqa: ANN001, ANN202
    """fn() with the kernels on (where they load) and with them off (torch fallbacks)."""
    on = fn()
    native.set_enabled(False)
    try:
        off = fn()
    finally:
        native.set_enabled(True)
    return on, off


@pytest.mark.parametrize("kernels", [True, False])
def test_opcheck_every_operator(kernels: bool) -> None:
    """Schema, autograd registration, fake tensors and AOT dispatch, for the forward
    operators and their backward operators, on the C kernels and on the fallbacks."""
    if kernels and native.library() is None:
        pytest.skip("native kernels unavailable")
    if not kernels:
        native.set_enabled(False)
    try:
        for b_i in (True, False):
            torch.library.opcheck(GRU, _gru_inputs(3, 7, 5, b_i))
        y, gamma, beta, bits, res = _block_inputs(12, 8)
        for b in (bits, None):
            torch.library.opcheck(NDS, (y, gamma, beta, b, 3, 6, 1e-5))
        for r in (res, None):
            torch.library.opcheck(NAR, (y, gamma, beta, r, 1e-5))
        for d in (16, 5):  # heads of 16 (the C kernel where it loads), other widths
            torch.library.opcheck(ATT, _attend_inputs(2, 5, 3, 2, d))
        # the backward operators on their own (what the registered backwards call)
        gi, gh, b_hn, h, _ = _detached(_gru_inputs(2, 4, 3, True))
        _, rz, ghn, n = GRU(gi, gh, b_hn, h, None)
        for with_b_i in (True, False):
            torch.library.opcheck(torch.ops.grip.gru_cell_backward.default,
                                  (torch.randn_like(h), rz, ghn, n, h, with_b_i))
        y, gamma = y.detach(), gamma.detach()
        _, mean, _, rstd = NDS(y, gamma, beta.detach(), bits, 3, 6, 1e-5)
        torch.library.opcheck(torch.ops.grip.norm_drop_shift_backward.default,
                              (torch.randn(12, 24), y, gamma, mean, rstd, bits, 3, 6))
        out, mean, _, rstd = NAR(y, gamma, beta.detach(), res.detach(), 1e-5)
        for has_res in (True, False):
            torch.library.opcheck(torch.ops.grip.norm_add_relu_backward.default,
                                  (torch.randn(12, 8), out, y, gamma, mean, rstd, has_res))
        qkv, bias, keys, heads, scale = _detached(_attend_inputs(2, 5, 3, 2, 16))
        att_out, probs = ATT(qkv, bias, keys, heads, scale)
        torch.library.opcheck(torch.ops.grip.attend_backward.default,
                              (torch.randn_like(att_out), qkv, probs, heads, scale))
    finally:
        native.set_enabled(True)


def _grads(op, inputs: tuple, weights: tuple) -> list:  # noqa: ANN001
    outs = op(*inputs)
    outs = outs if isinstance(outs, tuple) else (outs,)
    loss = sum((o * w).sum() for o, w in zip(outs, weights, strict=False))
    leaves = [t for t in inputs if isinstance(t, torch.Tensor) and t.requires_grad]
    return [o.detach() for o in outs] + list(torch.autograd.grad(loss, leaves))


@pytest.mark.parametrize(("s", "m", "h"), [(3, 659, 60), (1, 1, 5), (3, 7, 17)])
@pytest.mark.parametrize("b_i", [False, True])
def test_gru_cell_kernel_equals_fallback_equals_autograd(s: int, m: int, h: int, b_i: bool
                                                         ) -> None:
    """h' and every input's gradient: the C kernel, the torch fallback and autograd over
    ``gru_math`` (the reference) agree; float64 goes to the fallback and is exact against
    autograd up to float64 rounding."""
    inputs = _gru_inputs(s, m, h, b_i)
    w = (torch.randn(s, m, h, generator=torch.Generator().manual_seed(1)),)
    on, off = _both_ways(lambda: _grads(lambda *a: GRU(*a)[0], inputs, w))
    ref = _grads(lambda *a: ops.gru_math(*a)[0], inputs, w)
    for a, b, c in zip(on, off, ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(b, c, atol=1e-5, rtol=1e-4)
    inputs = _gru_inputs(s, m, h, b_i, torch.float64)
    got = _grads(lambda *a: GRU(*a)[0], inputs, (w[0].double(),))
    want = _grads(lambda *a: ops.gru_math(*a)[0], inputs, (w[0].double(),))
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize(("r", "t", "k", "c", "dropout"),
                         [(240, 6, 3, 16, True), (12, 2, 3, 16, False), (18, 6, 5, 12, True),
                          (2400, 6, 3, 12, True), (6, 6, 1, 8, True)])
def test_block_operators_kernel_equals_fallback_equals_autograd(r: int, t: int, k: int, c: int,
                                                                dropout: bool) -> None:
    """Both block operators: outputs, batch statistics and gradients of the C kernels, the
    fallbacks and autograd over the plain math (channels that are not whole bytes of bits,
    histories shorter than the kernel, sizes for the threaded branches)."""
    y, gamma, beta, bits, res = _block_inputs(r, c)
    bits = bits if dropout else None
    g = torch.Generator().manual_seed(2)
    w_cols = (torch.randn(r, k * c, generator=g),)
    w_out = (torch.randn(r, c, generator=g),)
    cases = [
        (lambda *a: NDS(*a)[:3], lambda *a: ops.norm_drop_shift_math(*a)[:3],
         (y, gamma, beta, bits, k, t, 1e-5), w_cols),
        (lambda *a: NAR(*a)[:3], lambda *a: ops.norm_add_relu_math(*a)[:3],
         (y, gamma, beta, res, 1e-5), w_out),
        (lambda *a: NAR(*a)[:3], lambda *a: ops.norm_add_relu_math(*a)[:3],
         (y, gamma, beta, None, 1e-5), w_out),
    ]
    for op, math, inputs, w in cases:
        on, off = _both_ways(lambda op=op, inputs=inputs, w=w: _grads(op, inputs, w))
        ref = _grads(math, inputs, w)
        for a, b, c_ in zip(on, off, ref, strict=True):
            scale = float(c_.abs().max()) + 1e-6
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * scale)
            torch.testing.assert_close(b, c_, rtol=1e-4, atol=1e-5 * scale)


class _Allocations(torch.utils._python_dispatch.TorchDispatchMode):
    """The zero-filled tensors made while it is on (``zeros``, ``zeros_like``, ...)."""

    def __init__(self) -> None:
        super().__init__()
        self.zero_filled: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204
        name = func._overloadpacket.__name__
        if name in ("zeros", "zeros_like", "new_zeros", "zero_", "fill_"):
            self.zero_filled.append(name)
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("kernels", [True, False])
def test_backward_makes_no_zero_gradients_for_the_saved_state(kernels: bool) -> None:
    """The operators' outputs beyond the first (the GRU's gates, the blocks' batch
    statistics) are state for the backward, not results: autograd must not fill a zero
    gradient for each of them before every backward call (in a training step of the
    default net that was 72 tensors, 3.7 M floats)."""
    if kernels and native.library() is None:
        pytest.skip("native kernels unavailable")
    y, gamma, beta, bits, res = _block_inputs(24, 8)
    calls = [
        lambda: ops.gru_cell(*_gru_inputs(1, 6, 4, True)),
        lambda: ops.norm_drop_shift(y, gamma, beta, bits, 3, 6, 1e-5)[0],
        lambda: ops.norm_add_relu(y, gamma, beta, res, 1e-5)[0],
        lambda: ops.attend(*_attend_inputs(2, 5, 3, 2, 16)),
    ]
    native.set_enabled(kernels)
    try:
        for call in calls:
            out = call()
            with _Allocations() as seen:
                out.backward(torch.ones_like(out))
            assert seen.zero_filled == [], seen.zero_filled
    finally:
        native.set_enabled(True)


@pytest.mark.parametrize(("g", "s", "t", "heads", "d"),
                         [(8, 30, 6, 4, 16), (1, 1, 6, 4, 16), (3, 7, 2, 2, 16), (2, 17, 6, 1, 16),
                          (2, 44, 6, 4, 16), (2, 9, 3, 3, 12)])
def test_attend_kernel_equals_fallback_equals_autograd(g: int, s: int, t: int, heads: int,
                                                       d: int) -> None:
    """The output and both gradients of ``grip::attend``: the C kernel (heads of 16), the
    torch fallback and autograd over ``attend_math`` agree, over slots that are never keys,
    steps with none, one agent and more than one block of 16 keys; heads of another width
    take the fallback; float64 is exact against autograd up to float64 rounding."""
    inputs = _attend_inputs(g, s, t, heads, d)
    w = (torch.randn(g, s, t, heads * d, generator=torch.Generator().manual_seed(1)),)
    on, off = _both_ways(lambda: _grads(lambda *a: ATT(*a)[0], inputs, w))
    ref = _grads(lambda *a: ops.attend_math(*a)[0], inputs, w)
    for a, b, c in zip(on, off, ref, strict=True):
        torch.testing.assert_close(a, b, atol=2e-6, rtol=1e-5)
        torch.testing.assert_close(b, c, atol=2e-6, rtol=1e-5)
    inputs = _attend_inputs(g, s, t, heads, d, torch.float64)
    got = _grads(lambda *a: ATT(*a)[0], inputs, (w[0].double(),))
    want = _grads(lambda *a: ops.attend_math(*a)[0], inputs, (w[0].double(),))
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b)


def test_attend_passes_nan_through_and_counts_the_products_flops() -> None:
    """A NaN in one agent's query reaches that head's output (a diverging run stops on its
    loss), and FlopCounterMode counts the operator's products as the torch ops' matmuls,
    forward and backward (the FLOP rates of ``grip bench`` do not move with the kernel)."""
    from torch.utils.flop_counter import FlopCounterMode

    qkv, bias, keys, heads, scale = _attend_inputs(2, 7, 3, 2, 16)
    bad = qkv.detach().clone()
    bad[1, 2, 0, 0] = float("nan")
    out = ops.attend(bad, bias.detach(), keys, heads, scale)
    assert out[1, 2, 0, :16].isnan().all() and not out[1, 2, 0, 16:].isnan().any()
    assert not out[0].isnan().any()
    counts = []
    for attend in (ops.attend, lambda *a: ops.attend_math(*a)[0]):
        with FlopCounterMode(display=False) as fc:
            attend(qkv, bias, keys, heads, scale).sum().backward()
        counts.append(fc.get_total_flops())
    assert counts[0] == counts[1] == 12 * 2 * 3 * 7 * 7 * 32


def test_kernel_arguments_of_other_layouts_fall_back() -> None:
    """A strided (transposed) input, or float64, goes to the fallback or is made
    contiguous inside the operator: the same values either way."""
    y, gamma, beta, bits, res = _block_inputs(12, 8)
    yt = y.detach().t().contiguous().t()  # same values, column-major
    a = NAR(yt, gamma.detach(), beta.detach(), res.detach(), 1e-5)[0]
    b = NAR(y.detach(), gamma.detach(), beta.detach(), res.detach(), 1e-5)[0]
    torch.testing.assert_close(a, b)
    gi, gh, b_hn, h, _ = _detached(_gru_inputs(2, 5, 4, False))
    assert not native.usable(gi.double(), gh.double(), b_hn.double(), h.double())
    torch.testing.assert_close(GRU(gi.double(), gh.double(), b_hn.double(), h.double(), None)[0],
                               GRU(gi, gh, b_hn, h, None)[0].double(), atol=1e-6, rtol=1e-5)


def test_the_model_functions_use_the_operators_and_plain_ops_for_foreign_traces() -> None:
    """``ops.gru_cell`` runs ``grip::gru_cell``; under torch.jit.trace (TorchScript readers
    know no grip:: operators) it records the plain ops."""
    gi, gh, b_hn, h, _ = _detached(_gru_inputs(2, 3, 4, False))
    traced = torch.jit.trace(lambda a, b, c, d: ops.gru_cell(a, b, c, d), (gi, gh, b_hn, h))
    assert "grip::" not in str(traced.graph)
    torch.testing.assert_close(traced(gi, gh, b_hn, h), ops.gru_cell(gi, gh, b_hn, h))


# ---------------------------------------------------------------- compile / export


def _tiny_model() -> tuple:
    from test_models import collate, make_scene

    from grip_lightning.models import GripPP

    torch.manual_seed(0)
    model = GripPP(hidden_channels=8, r=2, num_seq2seq=2, num_blocks=1, max_agents=8,
                   eval_rotations=2, canonical_frame=True)
    return model, collate([make_scene(5, 1), make_scene(3, 2)], 6)


def test_export_keeps_the_operators_in_the_graph() -> None:
    model, batch = _tiny_model()
    program = torch.export.export(model.eval(), batch)
    names = {str(n.target) for n in program.graph.nodes if n.op == "call_function"}
    assert "grip.gru_cell.default" in names
    with torch.no_grad():
        torch.testing.assert_close(program.module()(*batch), model(*batch))


@torch._dynamo.config.patch(allow_rnn=True)  # the nn.GRU modules only hold parameters here
@torch._inductor.config.patch(fallback_random=True)  # eager's RNG: the same dropout bits
def test_compile_fullgraph_eval_model_and_training_pieces() -> None:
    """The whole model under torch.compile(fullgraph=True), in eval and in training
    (aot_eager: inductor cannot lower a bmm over the data-dependent agent count), the
    grip:: operators in its graph; the stacked ensemble and a block in training on
    inductor: outputs and gradients equal eager."""
    from grip_lightning.models.grip_pp import GraphConvBlock

    torch._dynamo.reset()
    model, batch = _tiny_model()
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    with torch.no_grad():
        torch.testing.assert_close(compiled.eval()(*batch), model.eval()(*batch))
    results = []
    for run in (model.train(), compiled.train()):
        torch.manual_seed(5)
        out = run(*batch)
        results.append([out, *torch.autograd.grad(out.square().sum(), list(model.parameters()))])
    # eager runs the fused Seq2Seq (models.fast.ensemble), compiled the step path: the same
    # math summed in another order, so a gradient that is 0 but for rounding (a bias right
    # before BatchNorm) differs by float32 noise of the step's largest gradients
    noise = 1e-6 * max(g.abs().max() for g in results[1][1:])
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=max(1e-5, float(noise)))
    ens = model.seq2seq.train()
    feat = torch.randn(6, 6, 8, requires_grad=True)
    start = torch.randn(6, 2)
    block = GraphConvBlock(8, 2, 3, 0.5, True, True, False, 8).train()
    graph_t = torch.eye(4).repeat(1, 2)[None]
    x = torch.randn(4, 6, 8, requires_grad=True)
    cases = [(ens, (feat, start, 6), feat), (block, (x, graph_t, torch.arange(4), 1, 4), x)]
    for module, args, leaf in cases:
        results = []
        for run in (module, torch.compile(module, fullgraph=True)):
            torch.manual_seed(5)
            out = run(*args)
            params = [leaf, *module.parameters()]
            results.append([out, *torch.autograd.grad(out.square().sum(), params)])
        for a, b in zip(*results, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
