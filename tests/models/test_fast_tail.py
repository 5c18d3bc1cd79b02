"""A graph-conv block's fused training-mode tail (grip::norm_drop_shift / norm_add_relu,
gcn_block.c) against the block op by op."""

from __future__ import annotations

import copy

import pytest
import torch

from grip_lightning.models.fast import block as fast_block
from grip_lightning.models.fast import native
from grip_lightning.models.grip_pp import GraphConvBlock

C = 16

pytestmark = pytest.mark.skipif(
    native.library() is None, reason="native kernels unavailable (no compiler, GRIP_NATIVE=0)")


def reference_tail(block: GraphConvBlock, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The block's tail op by op: the same dropout bits as the fused operators."""
    out = fast_block.dropout(block.bn_graph(y), block.dropout.p, True)
    out = block.bn_temporal(fast_block.temporal_conv(block.temporal, out))
    return torch.relu(out + x if block.residual else out)


def make_block(k: int, p: float, residual: bool, momentum: float | None = 0.1, c: int = C
               ) -> GraphConvBlock:
    torch.manual_seed(0)
    block = GraphConvBlock(c, 2, k, p, True, residual, True, 8).train()
    with torch.no_grad():
        for bn in (block.bn_graph, block.bn_temporal):
            bn.momentum = momentum
            bn.weight.uniform_(0.5, 1.5)
            bn.bias.normal_()
            bn.running_mean.normal_()
            bn.running_var.uniform_(0.5, 2.0)
    return block


@pytest.mark.parametrize(
    ("m", "t", "k", "p", "residual", "c"),
    [(40, 6, 3, 0.5, True, C), (7, 6, 3, 0.5, False, C), (13, 6, 5, 0.0, True, C),
     (5, 2, 3, 0.5, True, C), (3, 6, 1, 0.5, True, C), (1, 6, 5, 0.5, True, C),
     (400, 6, 3, 0.5, True, C), (9, 6, 3, 0.5, True, 12), (400, 6, 3, 0.5, True, 12),
     (40, 6, 3, 0.3, True, C), (9, 6, 3, 0.3, False, 12), (400, 6, 3, 0.3, True, C),
     (40, 6, 3, 0.9, True, C)],
)
def test_fused_tail_equals_module_path(m: int, t: int, k: int, p: float, residual: bool,
                                       c: int) -> None:
    """Output, every gradient and the BatchNorm running statistics agree (float32
    rounding); short histories (T < k), one agent, no skip, no dropout, dropout other than
    1/2 (its 1 / (1 - p) folded into BatchNorm's affine map), channels that are not whole
    bytes of dropout bits, and a size large enough for the kernels' threaded branches."""
    fused = make_block(k, p, residual, c=c)
    plain = copy.deepcopy(fused)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(m, t, c, generator=g).relu()
    y = torch.randn(m, t, c, generator=g) * 3 + 1
    grad = torch.randn(m, t, c, generator=g)
    results = []
    for block, fn in ((fused, GraphConvBlock._fused_tail), (plain, reference_tail)):
        xx, yy = x.clone().requires_grad_(), y.clone().requires_grad_()
        torch.manual_seed(7)  # the same dropout bits for both
        out = fn(block, xx, yy)
        out.backward(grad)
        results.append((out.detach(), xx.grad, yy.grad, block))
    (o1, gx1, gy1, b1), (o2, gx2, gy2, b2) = results
    torch.testing.assert_close(o1, o2, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(gx1, gx2, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(gy1, gy2, rtol=1e-4, atol=1e-5)
    tail = [name for name, q in b2.named_parameters() if q.grad is not None]
    assert tail and all(q.grad is None for name, q in b1.named_parameters() if name not in tail)
    g1 = torch.cat([q.grad.flatten() for name, q in b1.named_parameters() if name in tail])
    g2 = torch.cat([q.grad.flatten() for name, q in b2.named_parameters() if name in tail])
    # one scale for all: the conv bias before BatchNorm has a ~0 gradient (rounding only)
    torch.testing.assert_close(g1, g2, rtol=1e-4, atol=1e-5 * float(g2.abs().max()))
    for (name, s1), s2 in zip(b1.named_buffers(), b2.buffers(), strict=True):
        torch.testing.assert_close(s1, s2, rtol=1e-5, atol=1e-5, msg=name)


def test_cumulative_running_average_when_momentum_is_none() -> None:
    fused = make_block(3, 0.5, True, momentum=None)
    plain = copy.deepcopy(fused)
    x, y = torch.randn(9, 6, C).relu(), torch.randn(9, 6, C)
    for step in range(3):
        torch.manual_seed(step)
        fused._fused_tail(x, y)
        torch.manual_seed(step)
        reference_tail(plain, x, y)
    for (name, s1), s2 in zip(fused.named_buffers(), plain.buffers(), strict=True):
        torch.testing.assert_close(s1, s2, rtol=1e-5, atol=1e-5, msg=name)


def test_block_uses_the_fused_tail_in_training_only(monkeypatch) -> None:
    """Training mode with BatchNorm and p < 1 takes the fused tail; eval mode, p = 1, no
    BatchNorm, or autocast run op by op."""
    calls = []
    orig = GraphConvBlock._fused_tail
    monkeypatch.setattr(GraphConvBlock, "_fused_tail",
                        lambda block, x, y: calls.append(1) or orig(block, x, y))
    graph_t = torch.eye(4).repeat(1, 2)[None]  # (1, N_w, N_v * K): self-loops
    idx = torch.arange(4)
    x = torch.randn(4, 6, C)

    def run(block: GraphConvBlock) -> int:
        calls.clear()
        block(x, graph_t, idx, 1, 4)
        return len(calls)

    assert run(make_block(3, 0.5, True)) == 1
    assert run(make_block(3, 0.5, True).eval()) == 0
    for frozen in ("bn_graph", "bn_temporal", "dropout"):  # e.g. BatchNorm frozen to fine-tune
        block = make_block(3, 0.5, True)
        getattr(block, frozen).eval()
        assert run(block) == 0, frozen
    assert run(make_block(3, 0.3, True)) == 1
    assert run(make_block(3, 1.0, True)) == 0
    assert run(GraphConvBlock(C, 2, 3, 0.5, False, True, True, 8).train()) == 0
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert run(make_block(3, 0.5, True)) == 0
    assert make_block(3, 0.5, True).fuses_tail()
    assert not GraphConvBlock(C, 2, 3, 0.5, True, True, True, 8, relu_after_graph=True
                              ).fuses_tail()


def test_non_finite_values_reach_the_output_as_through_the_modules() -> None:
    """A NaN must not be zeroed by the fused ReLU / variance (training would go on with a
    dead channel instead of stopping on the non-finite loss)."""
    block = make_block(3, 0.0, True)
    x, y = torch.randn(5, 6, C).relu(), torch.randn(5, 6, C)
    y[2, 3, 4] = float("nan")
    fused = block._fused_tail(x, y)
    plain = reference_tail(copy.deepcopy(make_block(3, 0.0, True)), x, y)
    assert torch.isnan(plain).any() and torch.equal(torch.isnan(fused), torch.isnan(plain))


def test_single_row_is_refused_as_batchnorm_does() -> None:
    """One agent with one step: BatchNorm refuses training on it; so does the block."""
    block = make_block(3, 0.5, True)
    x = torch.randn(1, 1, C)
    with pytest.raises(ValueError, match="more than 1 value"):
        block(x, torch.ones(1, 1, 2), torch.arange(1), 1, 1)


@pytest.mark.parametrize("p", [0.3, 0.5])
def test_keep_bits_are_the_op_by_op_mask(p: float) -> None:
    """``keep_bits`` packs the mask ``dropout`` draws op by op (the same draws), and the
    torch packing (compile, CUDA) equals numpy's; about 1 - p of the bits are set."""
    from grip_lightning.models.fast.ops import unpack_bits

    n = 10_003
    torch.manual_seed(4)
    bits = fast_block.keep_bits(n, p)
    torch.manual_seed(4)
    kept = fast_block.dropout(torch.ones(n), p, True) > 0
    assert torch.equal(unpack_bits(bits, n).bool(), kept)
    assert abs(kept.float().mean().item() - (1 - p)) < 0.02
    if p != 0.5:
        torch.manual_seed(4)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(fast_block, "capturing", lambda: True)
            assert torch.equal(fast_block.keep_bits(n, p), bits)
