"""The fused GRU Seq2Seq ensemble (``models.fast.ensemble``: one C call each way) against
the step-by-step path it replaces, which the reference backend's tests hold to the
per-net ``Seq2Seq.forward``."""

from __future__ import annotations

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from grip_lightning.models.fast import ensemble, native
from grip_lightning.models.grip_pp import Seq2Seq, Seq2SeqEnsemble, _step_rows

pytestmark = pytest.mark.skipif(native.library() is None or native.blas_sgemm() is None,
                                reason="no C compiler or no MKL sgemm here")


def _ensemble(nets: int, hid: int, layers: int, residual: bool, c: int = 6,
              rnn: str = "gru") -> Seq2SeqEnsemble:
    torch.manual_seed(0)
    return Seq2SeqEnsemble([Seq2Seq(c, hid, layers, rnn, residual) for _ in range(nets)])


def _run(ens: Seq2SeqEnsemble, feat: torch.Tensor, start: torch.Tensor, future: int,
         horizon: torch.Tensor | None, fused: bool) -> list[torch.Tensor]:
    """The output and the gradients of a random projection of it, w.r.t. the inputs and
    every parameter, with the fused path on or off."""
    was, ensemble.enabled = ensemble.enabled, fused
    try:
        feat, start = feat.clone().requires_grad_(), start.clone().requires_grad_()
        out = ens(feat, start, future, horizon)
        g = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
        grads = torch.autograd.grad((out * g).sum(), [feat, start, *ens.parameters()])
    finally:
        ensemble.enabled = was
    return [out.detach(), *grads]


def _close(got: list[torch.Tensor], want: list[torch.Tensor]) -> None:
    for a, b in zip(got, want, strict=True):  # float32 rounding, summed over rows and steps
        assert a.shape == b.shape
        assert (a - b).norm() <= 2e-5 * b.norm() + 1e-6


def _horizon(m: int, future: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(1, future + 1, (m,), generator=g).sort(descending=True).values


@pytest.mark.parametrize(("nets", "hid", "layers", "residual", "m"),
                         [(1, 8, 2, True, 9), (3, 12, 2, True, 10), (2, 5, 1, False, 5),
                          (3, 16, 3, True, 1), (1, 120, 2, True, 37)])
@pytest.mark.parametrize("with_horizon", [False, True])
def test_fused_equals_the_step_path(nets: int, hid: int, layers: int, residual: bool, m: int,
                                    with_horizon: bool) -> None:
    """Output, the inputs' and every parameter's gradient: one agent, odd and even row
    counts, 1-3 layers and nets, with and without the decoder's residual, rows dropping out
    at their horizons (a prefix a step, 0 past it)."""
    ens, future = _ensemble(nets, hid, layers, residual), 5
    g = torch.Generator().manual_seed(2)
    feat, start = torch.randn(m, 4, 6, generator=g), torch.randn(m, 2, generator=g)
    horizon = _horizon(m, future, 3) if with_horizon else None
    got = _run(ens, feat, start, future, horizon, fused=True)
    _close(got, _run(ens, feat, start, future, horizon, fused=False))
    if horizon is not None:  # past the rows a step runs, the forecast is 0
        for step, rows in enumerate(_step_rows(m, future, horizon)):
            assert (got[0][rows:, step] == 0).all()
            assert rows >= int((horizon > step).sum())


def test_rows_that_stop_early_and_a_horizon_of_one() -> None:
    """Every row stopping after step 1, and most after step 1 of 6 with one going on: the
    decoder's later steps run on 2 rows (rounded to even) or none."""
    ens = _ensemble(3, 10, 2, True)
    feat, start = torch.randn(8, 3, 6), torch.randn(8, 2)
    for horizon in (torch.ones(8, dtype=torch.long), torch.tensor([6, 1, 1, 1, 1, 1, 1, 1])):
        got = _run(ens, feat, start, 6, horizon, fused=True)
        _close(got, _run(ens, feat, start, 6, horizon, fused=False))
        assert (got[0][2:, 1:] == 0).all()


def test_the_result_does_not_depend_on_the_thread_count() -> None:
    """1 and 2 threads cut the rows into different parts (at equal work: with horizons not
    at equal rows), one net or three: the same numbers up to float32 rounding, and bit for
    bit again on a rerun with the same count."""
    for nets, horizon in ((3, None), (3, _horizon(40, 5, 4)), (1, _horizon(40, 5, 5))):
        _same_across_threads(_ensemble(nets, 12, 2, True), horizon, 2)
    # many parts, most rows decoding one step: parts of cheap rows hold more rows than
    # S M / parts (the work buffer's bound, s2s_rmax)
    few = torch.tensor([5] * 4 + [1] * 36)
    _same_across_threads(_ensemble(1, 12, 2, True), few, 7)


def _same_across_threads(ens: Seq2SeqEnsemble, horizon: torch.Tensor | None, many: int
                         ) -> None:
    feat, start = torch.randn(40, 4, 6), torch.randn(40, 2)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = _run(ens, feat, start, 5, horizon, fused=True)
        torch.set_num_threads(many)
        two = _run(ens, feat, start, 5, horizon, fused=True)
        again = _run(ens, feat, start, 5, horizon, fused=True)
    finally:
        torch.set_num_threads(threads)
    _close(two, one)
    _close(two, _run(ens, feat, start, 5, horizon, fused=False))
    for a, b in zip(two, again, strict=True):
        assert torch.equal(a, b)


def test_states_kept_for_a_second_backward_and_between_calls() -> None:
    """The forward's states live in pooled buffers: a graph kept for a second backward
    (``retain_graph``) gives the same gradients twice, and graphs alive at once (their
    backwards in reverse order) never share a buffer."""
    ens = _ensemble(2, 8, 2, True)
    feat = torch.randn(6, 4, 6, requires_grad=True)
    start = torch.randn(6, 2)
    out = ens(feat, start, 4)
    first = torch.autograd.grad(out.sum(), feat, retain_graph=True)[0]
    for _ in range(3):  # other calls in between take buffers from the pool
        ens(torch.randn(6, 4, 6), start, 4).sum().backward()
    assert torch.equal(torch.autograd.grad(out.sum(), feat)[0], first)
    feats = [torch.randn(6, 4, 6, requires_grad=True) for _ in range(4)]
    outs = [ens(f, start, 4) for f in feats]
    want = []
    ensemble.enabled = False
    try:
        for f in feats:
            want.append(torch.autograd.grad(ens(f, start, 4).sum(), f)[0])
    finally:
        ensemble.enabled = True
    for f, o, w in reversed(list(zip(feats, outs, want, strict=True))):
        torch.testing.assert_close(torch.autograd.grad(o.sum(), f)[0], w, atol=1e-5,
                                   rtol=1e-4)


def test_where_the_fused_path_stands_down() -> None:
    """LSTM nets, float64, a dispatch mode (FlopCounterMode: the step path's products are
    what ``grip bench`` counts, the same either way), no rows, and the switch."""
    feat = torch.randn(4, 3, 6)
    gru = list(_ensemble(2, 8, 2, True))
    assert ensemble.usable(gru, feat)
    assert not ensemble.usable(list(_ensemble(2, 8, 2, True, rnn="lstm")), feat)
    assert not ensemble.usable(gru, feat.double())
    assert not ensemble.usable(gru, feat[:0])
    with FlopCounterMode(display=False):
        assert not ensemble.usable(gru, feat)
    ensemble.enabled = False
    try:
        assert not ensemble.usable(gru, feat)
    finally:
        ensemble.enabled = True
    ens = _ensemble(3, 8, 2, True)
    counts = []
    for fused in (True, False):
        ensemble.enabled = fused
        try:
            with FlopCounterMode(display=False) as fc:
                ens(feat, torch.randn(4, 2), 5).sum()
            counts.append(fc.get_total_flops())
        finally:
            ensemble.enabled = True
    assert counts[0] == counts[1] > 0


def test_a_training_step_takes_the_fused_path() -> None:
    """GripPP's default Seq2Seq (GRU, no decoder dropout) in training runs the fused
    Function: its backward node is in the loss's graph."""
    from test_models import SMALL, collate, make_scene

    from grip_lightning.models import GripPP

    torch.manual_seed(0)
    model = GripPP(**SMALL).train()
    out = model(*collate([make_scene(5, 1), make_scene(2, 2)], 8))
    seen, todo = set(), [out.grad_fn]
    while todo:
        node = todo.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        todo.extend(n for n, _ in node.next_functions)
    assert "grip::seq2seq_gruBackward" in {type(n).__name__ for n in seen}


def test_inference_in_slices_equals_one_call(monkeypatch) -> None:  # noqa: ANN001
    """Without gradients the rows run in slices of ``SLICE_ROWS`` (the states a call keeps
    stay bounded): the same forecast as one call and as the step path, horizons included;
    the pool keeps at most ``keep`` buffers."""
    ens = _ensemble(3, 10, 2, True)
    feat, start = torch.randn(23, 4, 6), torch.randn(23, 2)
    horizon = _horizon(23, 5, 6)
    with torch.no_grad():
        whole = ens(feat, start, 5, horizon)
        monkeypatch.setattr(ensemble, "SLICE_ROWS", 4)
        sliced = ens(feat, start, 5, horizon)
        ensemble.enabled = False
        try:
            steps = ens(feat, start, 5, horizon)
        finally:
            ensemble.enabled = True
    torch.testing.assert_close(sliced, whole, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(sliced, steps, rtol=1e-5, atol=1e-6)
    assert len(ensemble._pool.free) <= ensemble._Pool.keep
