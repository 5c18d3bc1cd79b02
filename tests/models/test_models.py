"""Tests for GRIP++ and the baselines: shapes, padding invariance, switches, learning."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from grip_lightning.data.graph import fixed_adjacency
from grip_lightning.models import ConstantVelocity, GripPP, build_features, build_model
from grip_lightning.models.fast import ensemble, native
from grip_lightning.models.fast.block import _TemporalConvFn, dropout, temporal_conv
from grip_lightning.models.grip_pp import Seq2Seq, Seq2SeqEnsemble, TemporalConv

TH, TF = 6, 6
D_CLOSE = 10.0

# small but complete configuration so the file stays fast; defaults are tested for shape
SMALL = dict(hidden_channels=16, r=4, num_seq2seq=2, max_agents=32)


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """Tiny tensors: one thread is fastest, and immune to OpenMP stalls on a busy machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def make_scene(n: int, seed: int = 0, holes: bool = False) -> tuple[Tensor, Tensor]:
    """One scene of n straight-line tracks: pos (n, TH+TF, 2), valid (n, TH+TF)."""
    g = torch.Generator().manual_seed(seed)
    start = torch.rand(n, 2, generator=g) * 40.0
    vel = torch.randn(n, 2, generator=g)
    t = torch.arange(TH + TF, dtype=torch.float32)
    pos = start[:, None] + vel[:, None] * t[None, :, None]
    valid = torch.ones(n, TH + TF, dtype=torch.bool)
    if holes:
        valid &= torch.rand(n, TH + TF, generator=g) > 0.3
        valid[0, :3] = False  # appears late
        if n > 1:
            valid[1, 3:] = False  # vanishes
    return pos * valid[..., None], valid


def collate(
    scenes: list[tuple[Tensor, Tensor]], n_slots: int, garbage: bool = False, hops: int = 1
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Pad scenes to n_slots; returns hist_pos, hist_valid, adjacency, agent_mask.

    With ``garbage`` the padded slots get random positions, validity and graph entries,
    which the model must ignore.
    """
    b = len(scenes)
    pos = torch.zeros(b, n_slots, TH + TF, 2)
    valid = torch.zeros(b, n_slots, TH + TF, dtype=torch.bool)
    mask = torch.zeros(b, n_slots, dtype=torch.bool)
    for i, (p, v) in enumerate(scenes):
        pos[i, : len(p)] = p
        valid[i, : len(p)] = v
        mask[i, : len(p)] = True
    adj = fixed_adjacency(pos[:, :, TH - 1], valid[:, :, TH - 1], D_CLOSE, hops, real=mask)
    if garbage:
        pad = ~mask
        pos[pad] = torch.randn(int(pad.sum()), TH + TF, 2) * 100
        valid[pad] = torch.rand(int(pad.sum()), TH + TF) > 0.5
        pair_pad = (pad[:, :, None] | pad[:, None, :])[:, None].expand_as(adj)
        adj = torch.where(pair_pad, torch.rand_like(adj) * 5, adj)
    return pos[:, :, :TH], valid[:, :, :TH], adj, mask


def warm_batchnorm(model: nn.Module, n: int = 5, hops: int = 1) -> None:
    """A few train-mode passes so running statistics are not the trivial 0/1."""
    model.train()
    with torch.no_grad():
        for s in range(n):
            model(*collate([make_scene(9, 100 + s), make_scene(4, 200 + s)], 12, hops=hops))
    model.eval()


def perturb_graph(model: GripPP, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for block in model.blocks:
            block.graph.g_train.copy_(torch.randn(block.graph.g_train.shape, generator=g) * 0.3)


# ---------------------------------------------------------------- shapes


@pytest.mark.parametrize("n", [1, 80])
def test_output_shape_default_model(n: int) -> None:
    model = GripPP().eval()
    with torch.no_grad():
        out = model(*collate([make_scene(n)], n + 3))
    assert out.shape == (1, n + 3, TF, 2)
    assert torch.isfinite(out).all()
    assert (out[:, n:] == 0).all()


def test_output_shape_with_validity_holes() -> None:
    model = GripPP(**SMALL).eval()
    batch = collate([make_scene(7, 1, holes=True), make_scene(3, 2, holes=True)], 9)
    with torch.no_grad():
        out = model(*batch)
    assert out.shape == (2, 9, TF, 2)
    assert torch.isfinite(out).all()
    assert (out[1, 3:] == 0).all()


# ---------------------------------------------------------------- padding invariance


@pytest.mark.parametrize("kw", [{"trainable_graph": True}, {"trainable_graph": False},
                                {"trainable_graph": False, "attention_layers": 2,
                                 "attention_heads": 2},
                                {"trainable_graph": False, "attention_layers": 1,
                                 "time_attention_layers": 2, "attention_heads": 2},
                                {"trainable_graph": False, "agent_frame": "agent"},
                                {"trainable_graph": False, "decoder_attention_layers": 1,
                                 "attention_heads": 2}],
                         ids=["trainable-graph", "fixed-graph", "attention",
                              "time-attention", "agent-frame", "decoder-attention"])
def test_extra_padding_and_garbage_do_not_change_predictions(kw: dict) -> None:
    torch.manual_seed(0)
    model = GripPP(**SMALL, **kw)
    if kw["trainable_graph"]:
        perturb_graph(model)
    warm_batchnorm(model)
    a, b = make_scene(6, 3, holes=True), make_scene(10, 4)
    with torch.no_grad():
        alone = model(*collate([a], 6))
        batched = model(*collate([a, b], 17, garbage=True))
        batched_b = model(*collate([b, a], 25, garbage=True))
    torch.testing.assert_close(batched[0, :6], alone[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(batched_b[1, :6], alone[0], atol=1e-5, rtol=0)
    assert (batched[0, 6:] == 0).all()


def test_padding_does_not_change_train_mode_statistics() -> None:
    """BatchNorm statistics come from real agents only, so padding is invisible in training."""
    torch.manual_seed(0)
    model = GripPP(**SMALL, dropout=0.0).train()
    perturb_graph(model)
    scenes = [make_scene(6, 5), make_scene(9, 6)]
    with torch.no_grad():
        tight = model(*collate(scenes, 9))
        loose = model(*collate(scenes, 20, garbage=True))
    torch.testing.assert_close(loose[:, :9], tight, atol=1e-5, rtol=0)


def test_far_agent_does_not_change_fixed_graph_predictions() -> None:
    torch.manual_seed(0)
    model = GripPP(**SMALL, trainable_graph=False)
    warm_batchnorm(model)
    pos, valid = make_scene(5, 7)
    far = torch.full((1, TH + TF, 2), 1000.0)  # far beyond D_CLOSE from everyone
    pos2 = torch.cat([pos, far + torch.arange(TH + TF)[None, :, None]], dim=0)
    valid2 = torch.ones(6, TH + TF, dtype=torch.bool)
    with torch.no_grad():
        base = model(*collate([(pos, valid)], 8))
        more = model(*collate([(pos2, valid2)], 8))
    torch.testing.assert_close(more[0, :5], base[0, :5], atol=1e-5, rtol=0)


def test_near_agent_changes_predictions() -> None:
    """Sanity check of the test above: a close agent does influence its neighbours."""
    torch.manual_seed(0)
    model = GripPP(**SMALL, trainable_graph=False)
    warm_batchnorm(model)
    pos, valid = make_scene(5, 7)
    near = pos[:1] + torch.tensor([1.0, 1.0])
    pos2 = torch.cat([pos, near], dim=0)
    valid2 = torch.ones(6, TH + TF, dtype=torch.bool)
    with torch.no_grad():
        base = model(*collate([(pos, valid)], 8))
        more = model(*collate([(pos2, valid2)], 8))
    assert not torch.allclose(more[0, 0], base[0, 0], atol=1e-4)


def test_too_many_agents_for_trainable_graph_raises() -> None:
    batch = collate([make_scene(5)], 40)
    with pytest.raises(ValueError, match="max_agents"):
        GripPP(**SMALL)(*batch)
    out = GripPP(**{**SMALL, "trainable_graph": False}).eval()(*batch)
    assert out.shape == (1, 40, TF, 2)


def test_wrong_number_of_graph_matrices_raises() -> None:
    batch = collate([make_scene(5)], 8, hops=2)
    with pytest.raises(ValueError, match="K="):
        GripPP(**SMALL, hops=1)(*batch)
    assert GripPP(**SMALL, hops=2).eval()(*batch).shape == (1, 8, TF, 2)


# ---------------------------------------------------------------- switches


def n_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def test_rnn_switch_builds_gru_or_lstm() -> None:
    gru, lstm = GripPP(**SMALL, rnn="gru"), GripPP(**SMALL, rnn="lstm")
    assert all(isinstance(s.encoder, nn.GRU) and isinstance(s.decoder, nn.GRU) for s in gru.seq2seq)
    assert all(isinstance(s.encoder, nn.LSTM) for s in lstm.seq2seq)
    assert not any(isinstance(m, nn.LSTM) for m in gru.modules())
    assert n_params(lstm) > n_params(gru)
    out = lstm.eval()(*collate([make_scene(4)], 5))
    assert out.shape == (1, 5, TF, 2)


def test_block_seq2seq_and_hidden_counts() -> None:
    m = GripPP(**{**SMALL, "num_blocks": 5, "num_seq2seq": 1, "r": 7})
    assert len(m.blocks) == 5 and len(m.seq2seq) == 1
    assert m.seq2seq[0].encoder.hidden_size == 14 and m.seq2seq[0].decoder.hidden_size == 14
    assert m.seq2seq[0].encoder.num_layers == 2
    default = GripPP()
    assert len(default.blocks) == 3 and len(default.seq2seq) == 3
    assert default.seq2seq[0].encoder.hidden_size == 60
    assert default.seq2seq[0].encoder.input_size == 64
    assert n_params(GripPP(**{**SMALL, "num_blocks": 4})) > n_params(GripPP(**SMALL))


def test_batchnorm_and_residual_switches() -> None:
    with_bn, no_bn = GripPP(**SMALL), GripPP(**SMALL, batchnorm=False)
    assert any(isinstance(m, nn.BatchNorm1d) for m in with_bn.modules())
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in no_bn.modules())
    torch.manual_seed(0)
    res = GripPP(**SMALL).eval()
    nores = GripPP(**SMALL, residual=False).eval()
    nores.load_state_dict(res.state_dict())
    assert all(b.residual for b in res.blocks) and not any(b.residual for b in nores.blocks)
    batch = collate([make_scene(5)], 5)
    with torch.no_grad():
        assert not torch.allclose(res(*batch), nores(*batch))


def test_temporal_kernel_switch() -> None:
    m = GripPP(**SMALL, temporal_kernel=5)
    assert all(b.temporal.kernel_size == (5,) for b in m.blocks)
    assert all(b.temporal.kernel_size == (3,) for b in GripPP(**SMALL).blocks)
    assert m.eval()(*collate([make_scene(3)], 3)).shape == (1, 3, TF, 2)
    with pytest.raises(ValueError):
        GripPP(temporal_kernel=4)


def test_trainable_graph_switch() -> None:
    on, off = GripPP(**SMALL), GripPP(**SMALL, trainable_graph=False)
    for b in on.blocks:
        assert isinstance(b.graph.g_train, nn.Parameter)
        assert b.graph.g_train.shape == (2, 32, 32)
    assert all(b.graph.g_train is None for b in off.blocks)
    assert n_params(on) - n_params(off) == 3 * 2 * 32 * 32
    assert GripPP(**SMALL, hops=2).blocks[0].graph.g_train.shape == (3, 32, 32)


def test_trainable_graph_starts_as_fixed_graph() -> None:
    """Zero init: an untrained model with the trainable graph equals the fixed-graph one."""
    torch.manual_seed(0)
    on = GripPP(**SMALL).eval()
    off = GripPP(**SMALL, trainable_graph=False).eval()
    off.load_state_dict({k: v for k, v in on.state_dict().items() if "g_train" not in k})
    batch = collate([make_scene(6, 1), make_scene(3, 2)], 7)
    with torch.no_grad():
        torch.testing.assert_close(on(*batch), off(*batch))
        perturb_graph(on)
        assert not torch.allclose(on(*batch), off(*batch))


def test_decoder_residual_switch_changes_output() -> None:
    torch.manual_seed(0)
    a = GripPP(**SMALL).eval()
    b = GripPP(**SMALL, decoder_residual=False).eval()
    b.load_state_dict(a.state_dict())
    batch = collate([make_scene(5)], 5)
    with torch.no_grad():
        assert not torch.allclose(a(*batch), b(*batch))


def test_velocity_features_of_straight_track_are_constant() -> None:
    pos, valid = make_scene(3, 9)
    f = build_features(pos[None, :, :TH], valid[None, :, :TH], "velocity")
    assert f.shape == (1, 3, TH, 3)
    vel = pos[:, 1] - pos[:, 0]
    torch.testing.assert_close(f[0, :, 1:, :2], vel[:, None].expand(3, TH - 1, 2))
    assert (f[0, :, 0, :2] == 0).all()
    assert (f[..., 2] == 1).all()


def test_velocity_features_zero_where_an_end_is_missing() -> None:
    pos, valid = make_scene(1, 9)
    valid[0, 3] = False
    pos = pos * valid[..., None]
    f = build_features(pos[None, :, :TH], valid[None, :, :TH], "velocity")[0, 0]
    assert (f[3:5, :2] == 0).all() and f[3, 2] == 0 and f[4, 2] == 1
    assert (f[2, :2] != 0).any() and (f[5, :2] != 0).any()


def test_position_features_are_scaled_positions() -> None:
    pos, valid = make_scene(4, 9, holes=True)
    hp, hv = pos[None, :, :TH], valid[None, :, :TH]
    f = build_features(hp, hv, "position", position_scale=50.0)
    torch.testing.assert_close(f[..., :2], hp / 50.0)
    torch.testing.assert_close(f[..., 2], hv.float())
    assert not torch.allclose(f, build_features(hp, hv, "velocity"))


def test_position_mode_model_runs() -> None:
    m = GripPP(**SMALL, input="position", batchnorm=False, residual=False, rnn="lstm")
    out = m.eval()(*collate([make_scene(4)], 6))
    assert out.shape == (1, 6, TF, 2) and torch.isfinite(out).all()


# ---------------------------------------------------------------- constant velocity


def test_constant_velocity_exact_on_straight_track() -> None:
    pos, valid = make_scene(4, 11)
    batch = collate([(pos, valid)], 6)
    out = ConstantVelocity()(*batch)
    torch.testing.assert_close(out[0, :4], pos[:, TH:], atol=1e-4, rtol=0)
    assert (out[0, 4:] == 0).all()
    assert list(ConstantVelocity().parameters()) == []


def test_constant_velocity_missing_second_to_last_step() -> None:
    pos, valid = make_scene(2, 12)
    valid[0, TH - 2] = False
    valid[1, TH - 1] = False  # absent at the last step: anchored where last seen
    pos = pos * valid[..., None]
    out = ConstantVelocity()(*collate([(pos, valid)], 2))
    torch.testing.assert_close(out[0, 0], pos[0, TH - 1].expand(TF, 2))
    torch.testing.assert_close(out[0, 1], pos[1, TH - 2].expand(TF, 2))


def test_build_model() -> None:
    assert isinstance(build_model("grip_pp", **SMALL), GripPP)
    cv = build_model("constant_velocity", future=3)
    assert isinstance(cv, ConstantVelocity) and cv.future == 3
    with pytest.raises(ValueError, match="unknown model"):
        build_model("nope")


# ---------------------------------------------------------------- learning


def test_gradients_flow_to_every_parameter() -> None:
    torch.manual_seed(0)
    model = GripPP(**SMALL).train()
    pos, valid = make_scene(7, 13, holes=True)
    hp, hv, adj, mask = collate([(pos, valid)], 9)
    pred = model(hp, hv, adj, mask)
    target = torch.zeros(1, 9, TF, 2)
    target[0, :7] = pos[:, TH:]
    loss = (pred - target).norm(dim=-1)[mask].mean()
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_adam_steps_reduce_loss_on_constant_velocity_data() -> None:
    torch.manual_seed(0)
    model = GripPP(**SMALL, dropout=0.0)
    scenes = [make_scene(5, 20 + i) for i in range(8)]
    hp, hv, adj, mask = collate(scenes, 5)
    target = torch.stack([p[:, TH:] for p, _ in scenes])
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)

    def loss_fn() -> Tensor:
        return (model(hp, hv, adj, mask) - target).norm(dim=-1)[mask].mean()

    first = loss_fn().item()
    for _ in range(25):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
    assert loss_fn().item() < 0.7 * first


# ---------------------------------------------------------------- fast pieces = references


@pytest.mark.parametrize("rnn", ["gru", "lstm"])
@pytest.mark.parametrize("rows", [20, 7])
def test_stacked_ensemble_equals_separate_nets(rnn: str, rows: int) -> None:
    """The stacked ensemble (grip::gru_cell steps) is the average of the nets, each on its
    own nn.GRU / nn.LSTM modules: forward and every gradient, odd and even row counts."""
    torch.manual_seed(0)
    nets = [Seq2Seq(16, 10, 2, rnn, True) for _ in range(3)]  # type: ignore[arg-type]
    feat = torch.randn(rows, TH, 16, requires_grad=True)
    start = torch.randn(rows, 2)
    ref = sum(net(feat, start, TF) for net in nets) / 3
    fused = Seq2SeqEnsemble(nets)(feat, start, TF)
    torch.testing.assert_close(fused, ref, atol=1e-5, rtol=1e-5)
    params = [p for net in nets for p in net.parameters()] + [feat]
    g_ref = torch.autograd.grad(ref.square().sum(), params)
    g_fused = torch.autograd.grad(fused.square().sum(), params)
    for a, b in zip(g_fused, g_ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_temporal_conv_equals_conv1d() -> None:
    """The module (plain) and the fast path's one-GEMM version both equal F.conv1d's
    forward and all gradients, training (custom backward) and not."""
    torch.manual_seed(0)
    for k in (1, 3, 5):
        conv = TemporalConv(8, k).double()
        x = torch.randn(4, TH, 8, dtype=torch.float64, requires_grad=True)
        ref = F.conv1d(x.transpose(1, 2), conv.weight, conv.bias, padding=k // 2)
        ref = ref.transpose(1, 2)
        for run in (conv, lambda x, conv=conv: temporal_conv(conv, x)):
            out = run(x)
            torch.testing.assert_close(out, ref)
            g = torch.randn_like(ref)
            got = torch.autograd.grad(out, (x, conv.weight, conv.bias), g)
            want = torch.autograd.grad(ref, (x, conv.weight, conv.bias), g, retain_graph=True)
            for a, b in zip(got, want, strict=True):
                torch.testing.assert_close(a, b)
            with torch.no_grad():
                torch.testing.assert_close(run(x), ref)


def test_temporal_conv_gradcheck_short_history() -> None:
    """T shorter than the kernel: every shifted block is partly outside the window."""
    torch.manual_seed(0)
    conv = TemporalConv(3, 5).double()
    x = torch.randn(2, 2, 3, dtype=torch.float64, requires_grad=True)
    w = conv.weight.permute(0, 2, 1).reshape(3, -1).detach().requires_grad_()
    b = conv.bias.detach().requires_grad_()
    assert torch.autograd.gradcheck(lambda *a: _TemporalConvFn.apply(*a, 5), (x, w, b))


@pytest.mark.parametrize("p", [0.5, 0.3])
def test_fast_dropout(p: float) -> None:
    """Keep rate 1 - p, kept values scaled by 1 / (1 - p), reproducible from the seed,
    gradient through the same mask; identity in eval."""
    def drop(x, training=True):
        return dropout(x, p, training)

    x = torch.ones(300, 101, requires_grad=True)  # numel not a multiple of 64
    torch.manual_seed(1)
    y = drop(x)
    scale = 1.0 / (1.0 - p)
    vals = y.unique().tolist()
    assert len(vals) == 2 and vals[0] == 0.0 and vals[1] == pytest.approx(scale)
    kept = (y > 0).double()
    assert abs(kept.mean().item() - (1 - p)) < 0.01
    # neighbouring elements are independent coins (no bit pattern leaks through)
    agree = (kept[:, 1:] == kept[:, :-1]).double().mean().item()
    assert abs(agree - (p * p + (1 - p) * (1 - p))) < 0.01
    (grad,) = torch.autograd.grad(y.sum(), x)
    torch.testing.assert_close(grad, y.detach())
    torch.manual_seed(1)
    assert torch.equal(drop(x), y)
    assert not torch.equal(drop(x), y)
    assert torch.equal(drop(x, training=False), x)


def test_gru_cell_backward_gradcheck() -> None:
    """grip::gru_cell's registered backward (float64: the torch fallback) against finite
    differences."""
    torch.manual_seed(0)

    def cell(*a: Tensor) -> Tensor:
        return torch.ops.grip.gru_cell(*a, *([None] if len(a) == 4 else []))[0]

    s, m, h = 2, 3, 4
    args = (
        torch.randn(s, m, 3 * h, dtype=torch.float64, requires_grad=True),
        torch.randn(s, m, 3 * h, dtype=torch.float64, requires_grad=True),
        torch.randn(s, 1, h, dtype=torch.float64, requires_grad=True),
        torch.randn(s, m, h, dtype=torch.float64, requires_grad=True),
    )
    assert torch.autograd.gradcheck(cell, args)
    b_i = torch.randn(s, 1, 3 * h, dtype=torch.float64, requires_grad=True)  # decoder form
    assert torch.autograd.gradcheck(cell, (*args, b_i))


# ---------------------------------------------------------------- export


@pytest.mark.parametrize("rotations", [1, 2])
def test_export_with_data_dependent_agent_count(rotations: int) -> None:
    """Tensor-only forward: torch.export works and generalises over M (real agents)."""
    torch.manual_seed(0)
    model = GripPP(**SMALL, eval_rotations=rotations).eval()
    batch = collate([make_scene(6, 1), make_scene(3, 2)], 8)
    exported = torch.export.export(model, batch).module()
    other = collate([make_scene(7, 3), make_scene(2, 4)], 8)
    with torch.no_grad():
        torch.testing.assert_close(exported(*other), model(*other), atol=1e-5, rtol=0)


def test_agents_absent_at_last_step_are_held_where_last_seen():
    """Only agents present at the last observed step are decoded; the others stay put."""
    torch.manual_seed(0)
    pos = torch.randn(1, 3, 6, 2) * 5
    valid = torch.ones(1, 3, 6, dtype=torch.bool)
    valid[0, 2, 4:] = False  # vanished two steps before the end
    pos[~valid] = 0
    mask = torch.ones(1, 3, dtype=torch.bool)
    adj = fixed_adjacency(pos[:, :, -1], valid[:, :, -1], 10.0, 1, real=mask)
    net = GripPP().eval()
    with torch.no_grad():
        out = net(pos, valid, adj, mask)
    torch.testing.assert_close(out[0, 2], pos[0, 2, 3].expand(6, 2))
    assert not torch.allclose(out[0, 0], pos[0, 0, -1].expand(6, 2))


def test_training_step_under_bf16_autocast() -> None:
    """Mixed precision (Lightning's bf16-mixed) runs through the custom backward passes:
    finite gradients for every parameter, loss within bf16 rounding of float32's."""
    torch.manual_seed(0)
    model = GripPP(**{**SMALL, "dropout": 0.0})
    batch = collate([make_scene(6, 1), make_scene(3, 2)], 8)
    ref = model(*batch).square().mean()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(*batch)
    loss = out.float().square().mean()
    assert abs(loss.item() - ref.item()) < 0.05 * ref.item()
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


def test_need_skips_decoders_of_unneeded_agents_only() -> None:
    """``need`` drops agents from the decoders: the needed predictions and every gradient
    they produce are unchanged, the others are held where last seen like absent agents."""
    torch.manual_seed(0)
    model = GripPP(**{**SMALL, "dropout": 0.0})
    batch = collate([make_scene(7, 3, holes=True), make_scene(1, 4), make_scene(5, 5)], 8)
    hist_pos, hist_valid, _, mask = batch
    need = mask.clone()
    need[0, 2:5] = False
    need[2, 0] = False
    full = model(*batch)
    part = model(*batch, need=need)
    torch.testing.assert_close(part[need], full[need])
    skipped = mask & ~need & hist_valid[:, :, -1]
    assert skipped.any() and not torch.allclose(part[skipped], full[skipped])
    last = hist_pos[:, :, -1][skipped]
    torch.testing.assert_close(part[skipped], last[:, None].expand(-1, TF, 2))
    grads = []
    for out in (full, part):
        model.zero_grad()
        (out * need[:, :, None, None]).square().sum().backward(retain_graph=True)
        grads.append([p.grad.clone() for p in model.parameters()])
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("rnn", ["gru", "lstm"])
def test_need_as_steps_stops_each_agents_decoder_at_its_horizon(rnn: str) -> None:
    """An integer ``need``: the decoders run each agent only for its first steps; those steps
    and the gradients of a loss on them are unchanged (odd and even row counts). float64,
    so that only the logic, not the order of float32 sums, is compared."""
    torch.manual_seed(0)
    model = GripPP(**{**SMALL, "dropout": 0.0, "rnn": rnn}).double()
    for scenes in ([make_scene(7, 3), make_scene(5, 5)], [make_scene(6, 1), make_scene(5, 2)]):
        batch = tuple(x.double() if x.is_floating_point() else x for x in collate(scenes, 8))
        mask = batch[3]
        need = torch.randint(0, TF + 1, mask.shape) * mask
        need[0, 0] = TF
        need[1, :3] = torch.tensor([1, 0, 3])
        steps = torch.arange(TF)[None, None, :] < need[:, :, None]  # (B, N, Tf) used
        full = model(*batch)
        part = model(*batch, need=need)
        torch.testing.assert_close(part[steps], full[steps])
        assert not torch.allclose(part[1, 0, 1:], full[1, 0, 1:])  # not decoded past step 1
        grads = []
        for out in (full, part):
            model.zero_grad()
            (out * steps[..., None]).square().sum().backward()
            grads.append([p.grad.clone() for p in model.parameters()])
        for a, b in zip(*grads, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_unsorted_horizon_is_refused() -> None:
    model = GripPP(**SMALL)
    with pytest.raises(ValueError, match="non-increasing"):
        model.seq2seq(torch.randn(3, TH, 16), torch.randn(3, 2), TF, torch.tensor([2, 6, 1]))


# ---------------------------------------------------------------- backends: the contract


def _backend_pair(seed: int = 0, **kwargs) -> tuple[GripPP, GripPP]:
    """The same parameters under both backends (``auto``: the grip:: operators, ``torch``:
    the same forward on their plain-torch math, gradients by autograd)."""
    torch.manual_seed(seed)
    args = {**SMALL, **kwargs}
    auto = GripPP(**args)
    plain = GripPP(**args, backend="torch")
    plain.load_state_dict(auto.state_dict())
    perturb_graph(auto, seed)
    perturb_graph(plain, seed)
    return auto, plain


BACKEND_CASES = [
    {},
    {"rnn": "lstm"},
    {"input": "position", "batchnorm": False, "residual": False, "decoder_residual": False,
     "trainable_graph": True, "num_blocks": 4, "rnn": "lstm", "num_seq2seq": 1},
    {"temporal_kernel": 5, "hops": 2},
    {"relu_after_graph": True, "input_batchnorm": True, "graph_init": "ones",
     "dropout_at": "decoder"},
    {"agent_frame": "agent", "attention_layers": 1, "attention_heads": 2},
    # heads of 16 channels: grip::attend's C kernel against its torch math
    {"attention_layers": 2, "attention_heads": 1},
    {"decoder_attention_layers": 1, "attention_heads": 2, "num_seq2seq": 3},
]


@pytest.mark.parametrize("kwargs", BACKEND_CASES)
def test_backends_agree_in_eval(kwargs: dict) -> None:
    """Eval mode (running BatchNorm statistics): the fast path computes the plain model's
    function, agents appearing and vanishing, one-agent scenes and padding included."""
    auto, plain = _backend_pair(**kwargs)
    hops = kwargs.get("hops", 1)
    batch = collate([make_scene(7, 1, holes=True), make_scene(1, 2), make_scene(4, 3)], 9,
                    hops=hops)
    warm_batchnorm(auto, hops=hops)
    plain.load_state_dict(auto.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(auto.eval()(*batch), plain.eval()(*batch), rtol=1e-4,
                                   atol=1e-4)


@pytest.mark.parametrize("kwargs", BACKEND_CASES)
def test_backends_agree_in_training(kwargs: dict) -> None:
    """Training mode (batch statistics, dropout off so both draw nothing): same loss and
    the same gradient for every parameter; with ``need`` the fast path decodes fewer rows
    and steps, and what the loss reads is unchanged."""
    auto, plain = _backend_pair(dropout=0.0, **kwargs)
    hops = kwargs.get("hops", 1)
    batch = collate([make_scene(8, 4, holes=True), make_scene(5, 5, holes=True)], 10, hops=hops)
    need = torch.randint(0, TF + 1, batch[3].shape, generator=torch.Generator().manual_seed(0))
    steps = torch.arange(1, TF + 1)
    used = (steps[None, None, :] <= need[:, :, None]) & batch[3][:, :, None]
    used &= batch[1][:, :, -1:]  # decoded agents: present at the last observed step
    out_auto = auto.train()(*batch, need=need)
    out_plain = plain.train()(*batch, need=need)
    torch.testing.assert_close(out_auto[used], out_plain[used], rtol=1e-4, atol=1e-4)
    weights = torch.randn(out_plain.shape, generator=torch.Generator().manual_seed(1))
    (out_auto * weights * used[..., None]).sum().backward()
    (out_plain * weights * used[..., None]).sum().backward()
    # one scale for all: a conv bias before BatchNorm has a ~0 gradient (rounding only)
    scale = max(float(p.grad.abs().max()) for p in plain.parameters() if p.grad is not None)
    for (name, a), b in zip(auto.named_parameters(), plain.parameters(), strict=True):
        if b.grad is None:
            assert a.grad is None or not a.grad.any(), name
            continue
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-3, atol=1e-5 * scale, msg=name)


def _grip_ops_called(fn) -> set[str]:  # noqa: ANN001
    """Names of the grip:: operators whose implementation ``fn()`` runs (forward and
    backward): in eager mode through their eager twins (no dispatcher), so counted at the
    implementations, not in the profiler."""
    from grip_lightning.models.fast import ops

    defs = [ops._gru_cell_op, ops._gru_cell_backward_op, ops._norm_drop_shift_op,
            ops._norm_drop_shift_backward_op, ops._norm_add_relu_op,
            ops._norm_add_relu_backward_op]
    called: set[str] = set()
    saved = [d._init_fn for d in defs]

    def counting(d, impl):  # noqa: ANN001, ANN202
        def run(*args):  # noqa: ANN002, ANN202
            called.add(d._qualname)
            return impl(*args)
        return run

    try:
        for d, impl in zip(defs, saved, strict=True):
            d._init_fn = counting(d, impl)
        fn()
    finally:
        for d, impl in zip(defs, saved, strict=True):
            d._init_fn = impl
    return called


def test_backend_switch_changes_the_path_not_the_parameters() -> None:
    """``backend='torch'`` runs no grip:: operator; ``auto`` runs each, forward and
    backward, in training; one state dict."""
    auto, plain = _backend_pair(dropout=0.5)
    assert auto.state_dict().keys() == plain.state_dict().keys()
    batch = collate([make_scene(5), make_scene(3, 1)], 6)

    def step(model: GripPP) -> None:
        model.train()(*batch).square().sum().backward()

    assert _grip_ops_called(lambda: step(plain)) == set()
    # the GRU steps run in the fused ensemble where it applies (models.fast.ensemble)
    gru = () if ensemble.usable(list(auto.seq2seq), batch[0]) else ("gru_cell",)
    assert _grip_ops_called(lambda: step(auto)) == {
        f"grip::{name}{part}" for name in (*gru, "norm_drop_shift", "norm_add_relu")
        for part in ("", "_backward")}
    with torch.no_grad():
        assert _grip_ops_called(lambda: auto.eval()(*batch)) == {f"grip::{n}" for n in gru}
    ensemble.enabled = False
    try:
        assert "grip::gru_cell_backward" in _grip_ops_called(lambda: step(auto))
    finally:
        ensemble.enabled = True
    with pytest.raises(ValueError, match="backend"):
        GripPP(backend="cuda")  # type: ignore[arg-type]


def test_backends_agree_in_training_with_block_dropout() -> None:
    """Block dropout draws the same bits in both backends (one random bit per element):
    the training forward and its gradients agree with dropout on."""
    auto, plain = _backend_pair(dropout=0.5)
    batch = collate([make_scene(8, 4, holes=True), make_scene(5, 5)], 10)
    outs = []
    for model in (auto, plain):
        torch.manual_seed(3)
        out = model.train()(*batch)
        out.square().sum().backward()
        outs.append(out)
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-4, atol=1e-4)
    scale = max(float(p.grad.abs().max()) for p in plain.parameters() if p.grad is not None)
    for (name, a), b in zip(auto.named_parameters(), plain.parameters(), strict=True):
        if b.grad is not None:
            torch.testing.assert_close(a.grad, b.grad, rtol=1e-3, atol=1e-5 * scale, msg=name)


# ---------------------------------------------------------------- the authors' switches


def test_relu_after_graph_feeds_the_temporal_conv_non_negative_values() -> None:
    """With the switch the temporal conv only sees values >= 0 (a ReLU after the graph op's
    BatchNorm); without it, it sees negative ones."""
    seen: list[Tensor] = []
    for on in (False, True):
        torch.manual_seed(0)
        # eval: the block runs op by op (its fused training tail has no conv module call)
        model = GripPP(**SMALL, relu_after_graph=on, dropout=0.0, backend="torch").eval()
        hook = model.blocks[0].temporal.register_forward_pre_hook(
            lambda mod, args: seen.append(args[0].detach()))
        model(*collate([make_scene(6, 1), make_scene(3, 2)], 8))
        hook.remove()
    assert (seen[0] < 0).any() and (seen[1] >= 0).all()


def test_dropout_at_moves_dropout_from_the_blocks_to_the_decoder() -> None:
    paper = GripPP(**SMALL, dropout=0.5)
    theirs = GripPP(**SMALL, dropout=0.5, dropout_at="decoder")
    assert all(b.dropout.p == 0.5 for b in paper.blocks)
    assert all(n.dropout.p == 0.0 for n in paper.seq2seq)
    assert all(b.dropout.p == 0.0 for b in theirs.blocks)
    assert all(n.dropout.p == 0.5 for n in theirs.seq2seq)
    batch = collate([make_scene(6, 1)], 6)
    theirs.train()
    for block in theirs.blocks:  # only the decoder can make two passes differ
        block.bn_graph.eval()
        block.bn_temporal.eval()
    torch.manual_seed(1)
    a = theirs(*batch)
    torch.manual_seed(2)
    b = theirs(*batch)
    assert not torch.allclose(a, b)
    theirs.eval()
    with torch.no_grad():
        torch.testing.assert_close(theirs(*batch), theirs(*batch))
    with pytest.raises(ValueError, match="dropout_at"):
        GripPP(dropout_at="head")  # type: ignore[arg-type]


def test_input_batchnorm_normalises_the_lift_input_over_real_agents() -> None:
    seen: list[Tensor] = []
    for on in (False, True):
        torch.manual_seed(0)
        model = GripPP(**SMALL, input_batchnorm=on, backend="torch").train()
        hook = model.lift.register_forward_pre_hook(lambda m, a: seen.append(a[0].detach()))
        model(*collate([make_scene(6, 1), make_scene(3, 2)], 9, garbage=True))
        hook.remove()
    off, on_ = (x.reshape(-1, 3) for x in seen)
    assert off[:, 2].mean() > 0.9  # the raw validity channel: all ones here
    torch.testing.assert_close(on_.mean(0), torch.zeros(3), atol=1e-5, rtol=0)
    assert isinstance(GripPP(input_batchnorm=True).input_bn, nn.BatchNorm1d)


def test_graph_init_ones_starts_the_trainable_graph_at_ones() -> None:
    zeros, ones = GripPP(**SMALL), GripPP(**SMALL, graph_init="ones")
    assert all(not b.graph.g_train.any() for b in zeros.blocks)
    assert all(bool((b.graph.g_train == 1).all()) for b in ones.blocks)
    ones.load_state_dict(zeros.state_dict())  # the same parameters otherwise
    with torch.no_grad():
        for b in ones.blocks:
            b.graph.g_train.fill_(1.0)
    batch = collate([make_scene(6, 1)], 6)
    zeros.eval(), ones.eval()
    with torch.no_grad():
        assert not torch.allclose(zeros(*batch), ones(*batch))


def test_execution_path_says_which_code_runs() -> None:
    assert GripPP(backend="torch").execution_path().startswith("reference: plain torch ops")
    assert "blocks: grip:: operators" in GripPP().execution_path()
    fused = native.library() is not None and native.blas_sgemm() is not None
    assert ("grip::seq2seq_gru" if fused else "stacked ensemble, grip::gru_cell") in \
        GripPP().execution_path()
    assert "stacked ensemble (LSTM" in GripPP(rnn="lstm").execution_path()
    assert "blocks: op by op" in GripPP(relu_after_graph=True).execution_path()
    assert "net by net (decoder dropout)" in GripPP(dropout_at="decoder").execution_path()


def test_decoder_dropout_in_training_falls_back_to_the_plain_decoders() -> None:
    """The stacked ensemble draws no decoder dropout: in training the decoders then run net
    by net (Seq2Seq.forward), with the same draws in both backends."""
    auto, plain = _backend_pair(dropout=0.5, dropout_at="decoder")
    batch = collate([make_scene(7, 3), make_scene(4, 4)], 8)
    torch.manual_seed(5)
    a = auto.train()(*batch)
    torch.manual_seed(5)
    b = plain.train()(*batch)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------- extra input channels


def _types_and_heading(batch: tuple[Tensor, ...], seed: int = 0) -> tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    mask = batch[3]
    types = torch.randint(1, 6, mask.shape, generator=g) * mask
    heading = (torch.rand(batch[1].shape, generator=g) * 6.3 - 3.15) * batch[1]
    return types, heading


def test_agent_types_one_hot_changes_predictions_only_through_the_type() -> None:
    batch = collate([make_scene(6, 1, holes=True), make_scene(1, 2)], 8)
    types, _ = _types_and_heading(batch)
    on = GripPP(**SMALL, agent_types=5).eval()
    off = GripPP(**SMALL).eval()
    assert on.extra_inputs == ("agent_type",) and off.extra_inputs == ()
    assert on.lift.in_features == 8 and off.lift.in_features == 3
    with torch.no_grad():
        a = on(*batch, agent_type=types)
        b = on(*batch, agent_type=types.roll(1, dims=1) * batch[3])
        torch.testing.assert_close(off(*batch, agent_type=types), off(*batch))  # ignored
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="agent_type"):
        on(*batch)
    with pytest.raises(ValueError, match="agent_types"):
        GripPP(agent_types=-1)


def test_heading_input_is_cos_sin_so_a_full_turn_changes_nothing() -> None:
    batch = collate([make_scene(5, 3, holes=True), make_scene(3, 4)], 6)
    _, heading = _types_and_heading(batch)
    model = GripPP(**SMALL, heading_input=True).eval()
    assert model.extra_inputs == ("hist_heading",) and model.lift.in_features == 5
    with torch.no_grad():
        a = model(*batch, hist_heading=heading)
        turned = model(*batch, hist_heading=heading + 2 * torch.pi)
        other = model(*batch, hist_heading=heading + 1.0)
    torch.testing.assert_close(a, turned, rtol=1e-4, atol=1e-4)
    assert not torch.allclose(a, other)
    with pytest.raises(ValueError, match="hist_heading"):
        model(*batch)


def test_size_input_is_log1p_of_length_and_width_on_observed_steps() -> None:
    """``size_input``: two channels, log(1 + length) and log(1 + width) of each agent on its
    observed steps, 0 elsewhere (checked against a by-hand tensor); the forecast depends on
    the sizes only when on; a size does not turn with the scene, so with eval-time turns it
    is fed unchanged to every turn."""
    from grip_lightning.models.grip_pp import context_features

    batch = collate([make_scene(6, 1, holes=True), make_scene(1, 2)], 8)
    hist_pos, hist_valid, adj, mask = batch
    g = torch.Generator().manual_seed(3)
    size = torch.rand(*mask.shape, 2, generator=g) * 10 * mask[..., None]
    feats = context_features(hist_valid, agent_size=size)
    want = torch.zeros(*hist_valid.shape, 2)
    for b, n, t in hist_valid.nonzero().tolist():
        want[b, n, t] = torch.tensor([math.log(1 + size[b, n, 0]), math.log(1 + size[b, n, 1])])
    torch.testing.assert_close(feats, want)
    on = GripPP(**SMALL, size_input=True).eval()
    off = GripPP(**SMALL).eval()
    assert on.extra_inputs == ("agent_size",) and on.lift.in_features == 5
    with torch.no_grad():
        a = on(*batch, agent_size=size)
        b = on(*batch, agent_size=size.flip(-1))
        torch.testing.assert_close(off(*batch, agent_size=size), off(*batch))  # ignored
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="agent_size"):
        on(*batch)
    turns = GripPP(**SMALL, size_input=True, eval_rotations=2).eval()
    turns.load_state_dict(on.state_dict())
    with torch.no_grad():
        got = turns(*batch, agent_size=size)
        c, sn = math.cos(math.pi), math.sin(math.pi)
        rot = torch.tensor([[c, -sn], [sn, c]])
        turned = (hist_pos @ rot.T) * hist_valid[..., None]
        by_hand = (on(*batch, agent_size=size)
                   + on(turned, hist_valid, adj, mask, agent_size=size) @ rot) / 2
    torch.testing.assert_close(got, by_hand, rtol=1e-4, atol=1e-4)


def test_position_input_breaks_translation_equivariance_only_when_on() -> None:
    """Velocities do not see where a scene is: moving every agent by c moves the forecast
    by c. With ``position_input`` the scene-frame positions are two more channels, so the
    forecast depends on them; unobserved steps stay 0 either way."""
    batch = collate([make_scene(6, 1, holes=True), make_scene(1, 2)], 8)
    hist_pos, hist_valid, adj, mask = batch
    shift = torch.tensor([3.0, -2.0])
    moved = (hist_pos + shift) * hist_valid.unsqueeze(-1)
    on = GripPP(**SMALL, position_input=True, position_scale=10.0).eval()
    off = GripPP(**SMALL).eval()
    assert on.lift.in_features == 5 and off.lift.in_features == 3 and on.extra_inputs == ()
    keep = mask[:, :, None, None]
    with torch.no_grad():
        torch.testing.assert_close(off(moved, hist_valid, adj, mask),
                                   (off(*batch) + shift) * keep, rtol=1e-4, atol=1e-4)
        a = on(*batch)
        b = on(moved, hist_valid, adj, mask)
    assert not torch.allclose(b, (a + shift) * keep, atol=1e-3)


@pytest.mark.parametrize("kwargs", [{"agent_types": 5}, {"heading_input": True,
                                    "agent_types": 3, "input_batchnorm": True},
                                    {"position_input": True, "input_batchnorm": True},
                                    {"size_input": True, "agent_types": 5}])
def test_backends_agree_with_extra_inputs(kwargs: dict) -> None:
    auto, plain = _backend_pair(**kwargs)
    batch = collate([make_scene(7, 1, holes=True), make_scene(1, 2), make_scene(4, 3)], 9)
    types, heading = _types_and_heading(batch, 5)
    extra = {"agent_type": types}
    if kwargs.get("heading_input"):
        extra["hist_heading"] = heading
    if kwargs.get("size_input"):
        extra["agent_size"] = types[..., None].float() * torch.tensor([0.7, 0.3])
    auto.train()
    with torch.no_grad():
        for _ in range(3):
            auto(*batch, **extra)
    plain.load_state_dict(auto.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(auto.eval()(*batch, **extra), plain.eval()(*batch, **extra),
                                   rtol=1e-4, atol=1e-4)


def test_eval_rotations_average_the_forecast_over_turned_scenes() -> None:
    """k turns: in eval the forecast is the mean over the scene turned by 360/k * j and each
    forecast turned back (checked by hand for k = 2: 0 and 180 degrees); training ignores
    it; a straight track stays exact (each turn of it is a straight track)."""
    batch = collate([make_scene(6, 1, holes=True), make_scene(1, 2)], 7)
    one = GripPP(**SMALL).eval()
    two = GripPP(**SMALL, eval_rotations=2).eval()
    two.load_state_dict(one.state_dict())
    hist_pos, hist_valid, adj, mask = batch
    with torch.no_grad():
        by_hand = (one(*batch) - one(-hist_pos, hist_valid, adj, mask)) / 2
        torch.testing.assert_close(two(*batch), by_hand, rtol=1e-5, atol=1e-5)
        assert not torch.allclose(two(*batch), one(*batch))
    two.train(), one.train()
    torch.manual_seed(0)
    a = two(*batch)
    torch.manual_seed(0)
    torch.testing.assert_close(a, one(*batch))
    with pytest.raises(ValueError, match="eval_rotations"):
        GripPP(eval_rotations=0)


def _turned(pos: Tensor, angle: float) -> Tensor:
    c, s = torch.cos(torch.tensor(angle)), torch.sin(torch.tensor(angle))
    return torch.stack([c * pos[..., 0] - s * pos[..., 1], s * pos[..., 0] + c * pos[..., 1]],
                       -1)


def _each_turned_by_hand(net: GripPP, batch: tuple[Tensor, ...], angles: Tensor) -> Tensor:
    """``net``'s forecast of each scene b turned by minus ``angles[b]``, turned back."""
    hist_pos, hist_valid, adj, mask = batch
    keep = hist_valid.unsqueeze(-1)
    return torch.cat([_turned(net(_turned(hist_pos[i:i + 1], -a) * keep[i:i + 1],
                                  hist_valid[i:i + 1], adj[i:i + 1], mask[i:i + 1]), a)
                      for i, a in enumerate(angles.tolist())])


def test_scene_axis_is_the_axis_of_motion_modulo_a_half_turn() -> None:
    """Agents moving along 30° one way and the other, one standing and a padded slot: the
    axis is 30°; turned by α it is 30° + α modulo 180°; a still scene's axis is 0."""
    from grip_lightning.models.grip_pp import scene_axis

    t = torch.arange(TH, dtype=torch.float32)[:, None]
    d = torch.tensor([math.cos(math.pi / 6), math.sin(math.pi / 6)])
    pos = torch.stack([t * d, 5 - 2 * t * d, torch.ones(TH, 2), torch.zeros(TH, 2)])[None]
    valid = torch.ones(1, 4, TH, dtype=torch.bool)
    valid[0, 3] = False
    torch.testing.assert_close(scene_axis(pos, valid), torch.tensor([math.pi / 6]))
    for alpha in (0.5, 1.5, -2.0):
        got = scene_axis(_turned(pos, alpha), valid)
        diff = (got - (math.pi / 6 + alpha)) / math.pi
        assert abs(diff - diff.round()).item() < 1e-5
    torch.testing.assert_close(scene_axis(torch.ones(1, 4, TH, 2), valid), torch.zeros(1))


def test_canonical_frame_turns_each_scene_to_its_axis_and_makes_it_equivariant() -> None:
    """``canonical_frame``: the forecast is the net's forecast of the scene turned by minus
    its axis, turned back (checked by hand, two scenes with different axes), so with the
    half-turn average it follows any turn of the input exactly; without it, it does not."""
    from grip_lightning.models.grip_pp import scene_axis

    batch = collate([make_scene(6, 1, holes=True), make_scene(3, 2)], 7)
    hist_pos, hist_valid, adj, mask = batch
    off = GripPP(**SMALL, eval_rotations=2).eval()
    on = GripPP(**SMALL, eval_rotations=2, canonical_frame=True).eval()
    on.load_state_dict(off.state_dict())
    axis = scene_axis(hist_pos, hist_valid)
    assert abs(axis[0] - axis[1]) > 0.1
    keep = hist_valid.unsqueeze(-1)
    with torch.no_grad():
        by_hand = _each_turned_by_hand(off, batch, axis)
        torch.testing.assert_close(on(*batch), by_hand, rtol=1e-4, atol=1e-4)
        turn = _turned(hist_pos, 0.7) * keep
        want = _turned(on(*batch), 0.7)
        torch.testing.assert_close(on(turn, hist_valid, adj, mask), want, rtol=1e-4, atol=1e-4)
        assert not torch.allclose(off(turn, hist_valid, adj, mask), _turned(off(*batch), 0.7),
                                  atol=1e-3)
    assert (on(*batch)[~mask] == 0).all()


def test_scene_direction_is_the_main_direction_of_motion_modulo_a_full_turn() -> None:
    """Two agents along 30°, one back along 210° more slowly: the direction is 30°, and with
    the slow one faster it is 210°; turned by α it is 30° + α modulo 360° (not 180°); a
    still scene's direction is its axis, 0."""
    from grip_lightning.models.grip_pp import scene_axis, scene_direction

    t = torch.arange(TH, dtype=torch.float32)[:, None]
    d = torch.tensor([math.cos(math.pi / 6), math.sin(math.pi / 6)])
    valid = torch.ones(1, 3, TH, dtype=torch.bool)

    def scene(back: float) -> Tensor:
        return torch.stack([t * d, 3 + t * d, 5 - back * t * d])[None]

    torch.testing.assert_close(scene_direction(scene(0.5), valid), torch.tensor([math.pi / 6]))
    torch.testing.assert_close(scene_direction(scene(3.0), valid),
                               torch.tensor([math.pi / 6 + math.pi]))
    for back in (0.5, 3.0):
        axis = scene_axis(scene(back), valid)  # the same axis either way
        torch.testing.assert_close(axis, torch.tensor([math.pi / 6]))
        want = math.pi / 6 + (math.pi if back > 2 else 0.0)
        for alpha in (0.5, 1.5, -2.0, 3.0):
            got = scene_direction(_turned(scene(back), alpha), valid)
            diff = (got - (want + alpha)) / (2 * math.pi)
            assert abs(diff - diff.round()).item() < 1e-5, (back, alpha)
    torch.testing.assert_close(scene_direction(torch.ones(1, 3, TH, 2), valid), torch.zeros(1))


def test_frame_sign_turns_each_scene_to_its_direction_and_needs_no_half_turn() -> None:
    """``frame_sign``: the forecast is the net's forecast of the scene turned by minus its
    direction of motion, turned back (by hand), so one pass already follows any turn of the
    input; the axis frame alone (one pass) does not for a turn that flips the axis' sign.
    It needs ``canonical_frame``; the lean one-scene path gives the same forecast."""
    from grip_lightning.models.grip_pp import scene_direction

    batch = collate([make_scene(6, 1, holes=True), make_scene(3, 2)], 7)
    hist_pos, hist_valid, adj, mask = batch
    off = GripPP(**SMALL).eval()
    axis_only = GripPP(**SMALL, canonical_frame=True).eval()
    on = GripPP(**SMALL, canonical_frame=True, frame_sign=True).eval()
    for net in (axis_only, on):
        net.load_state_dict(off.state_dict())
    direction = scene_direction(hist_pos, hist_valid)
    keep = hist_valid.unsqueeze(-1)
    with torch.no_grad():
        by_hand = _each_turned_by_hand(off, batch, direction)
        torch.testing.assert_close(on(*batch), by_hand, rtol=1e-4, atol=1e-4)
        for alpha in (0.7, math.pi, -2.5):
            turn = _turned(hist_pos, alpha) * keep
            torch.testing.assert_close(on(turn, hist_valid, adj, mask),
                                       _turned(on(*batch), alpha), rtol=1e-4, atol=1e-4)
        half = _turned(hist_pos, math.pi) * keep  # the axis frame sees it the other way round
        assert not torch.allclose(axis_only(half, hist_valid, adj, mask),
                                  _turned(axis_only(*batch), math.pi), atol=1e-3)
    assert (on(*batch)[~mask] == 0).all()
    with pytest.raises(ValueError, match="frame_sign.*canonical_frame"):
        GripPP(**SMALL, frame_sign=True)


def test_agent_direction_is_the_history_displacement_or_the_frame_when_standing() -> None:
    """Each agent's (cos, sin): its summed observed steps' direction; (1, 0) where it moved
    less than AGENT_FRAME_MIN_TRAVEL metres (standing, jitter) or was never observed."""
    from grip_lightning.models.grip_pp import AGENT_FRAME_MIN_TRAVEL, agent_direction

    steps = torch.zeros(4, TH, 2)
    steps[0, 1:] = torch.tensor([0.6, 0.8])  # 5 steps of 1 m along (0.6, 0.8)
    steps[1, 1:] = torch.tensor([-2.0, 0.0])
    steps[2, 1:3] = torch.tensor([0.0, AGENT_FRAME_MIN_TRAVEL * 0.49])  # 0.98 of the limit
    cos, sin = agent_direction(steps)  # row 3: never observed, all zeros
    torch.testing.assert_close(cos, torch.tensor([0.6, -1.0, 1.0, 1.0]))
    torch.testing.assert_close(sin, torch.tensor([0.8, 0.0, 0.0, 0.0]))


def _constant_turn_head(net: GripPP, push: float) -> None:
    """Every decoder step adds (push, 0) to the velocity, whatever its state: the head's
    weights 0, its bias (push, 0)."""
    with torch.no_grad():
        for s2s in net.seq2seq:
            s2s.head.weight.zero_()
            s2s.head.bias.copy_(torch.tensor([push, 0.0]))


@pytest.mark.parametrize("frame", ["decoder", "agent"])
def test_agent_frame_decodes_along_each_agents_direction(frame: str) -> None:
    """``agent_frame``: the decoder's velocities are in each agent's own frame. With a head
    that adds (0.3, 0) a step, the forecast is checked by hand: each step's velocity is the
    last observed one plus 0.3 m per step along the agent's direction of travel (the scene's
    x axis for the standing one); in the scene frame, along x for every agent."""
    from grip_lightning.models.grip_pp import agent_direction

    pos, valid = make_scene(4, 7)
    pos[3] = pos[3, :1].expand_as(pos[3])  # a standing agent
    batch = collate([(pos, valid)], 4)
    hist_pos, hist_valid = batch[:2]
    nets = {f: GripPP(**SMALL, agent_frame=f).eval() for f in ("scene", frame)}
    for net in nets.values():
        _constant_turn_head(net, 0.3)
    motion = build_features(hist_pos, hist_valid)[..., :2]
    v0, last = motion[0, :, -1], hist_pos[0, :, -1]
    k = torch.arange(1, TF + 1, dtype=torch.float32)[:, None]  # (Tf, 1)
    cos, sin = agent_direction(motion[0])
    along = {"scene": torch.tensor([[1.0, 0.0]]).expand(4, 2), frame: torch.stack([cos, sin], -1)}
    assert cos[3] == 1 and sin[3] == 0 and (cos[:3] != 1).all()
    with torch.no_grad():
        for f, net in nets.items():
            vel = v0[:, None] + 0.3 * k[None] * along[f][:, None]  # (N, Tf, 2)
            torch.testing.assert_close(net(*batch)[0], last[:, None] + vel.cumsum(1),
                                       rtol=1e-5, atol=1e-4)


def test_agent_frame_agent_makes_a_lone_agents_forecast_turn_with_it() -> None:
    """``agent_frame: agent`` feeds the encoder each agent's velocities in its own frame:
    with the weights of its two direction channels at 0, a lone agent's forecast follows any
    turn of its track exactly; the same weights in the scene frame do not. It needs velocity
    input, and refuses heading_input (whose channels it does not turn)."""
    torch.manual_seed(0)
    on = GripPP(**SMALL, agent_frame="agent")
    with torch.no_grad():
        on.lift.weight[:, -2:] = 0  # the direction channels, last
    warm_batchnorm(on)
    on.eval()
    off = GripPP(**SMALL).eval()
    state = on.state_dict()
    state["lift.weight"] = state["lift.weight"][:, :-2]
    off.load_state_dict(state)
    batch = collate([make_scene(1, 5)], 1)
    hist_pos, hist_valid, adj, mask = batch
    with torch.no_grad():
        for alpha in (0.7, math.pi, -2.5):
            turn = _turned(hist_pos, alpha) * hist_valid.unsqueeze(-1)
            torch.testing.assert_close(on(turn, hist_valid, adj, mask),
                                       _turned(on(*batch), alpha), rtol=1e-4, atol=1e-4)
        turn = _turned(hist_pos, 0.7) * hist_valid.unsqueeze(-1)
        assert not torch.allclose(off(turn, hist_valid, adj, mask), _turned(off(*batch), 0.7),
                                  atol=1e-3)
    with pytest.raises(ValueError, match="agent_frame.*input: velocity"):
        GripPP(**SMALL, agent_frame="decoder", input="position")
    with pytest.raises(ValueError, match="heading"):
        GripPP(**SMALL, agent_frame="agent", heading_input=True)
    with pytest.raises(ValueError, match="agent_frame"):
        GripPP(**SMALL, agent_frame="own")


def test_eval_mirror_averages_over_the_mirror_image() -> None:
    """``eval_mirror``: the forecast is the mean of the scene's and its mirror image's (x ->
    -x in, mirrored back out), checked by hand, with and without turns; training and the
    lean one-scene path ignore it / refuse it."""
    from grip_lightning.models.fast.lean import LeanGripPP

    batch = collate([make_scene(6, 1, holes=True), make_scene(1, 2)], 7)
    one = GripPP(**SMALL).eval()
    mir = GripPP(**SMALL, eval_mirror=True).eval()
    mir.load_state_dict(one.state_dict())
    hist_pos, hist_valid, adj, mask = batch

    def flip(p):
        return torch.stack([-p[..., 0], p[..., 1]], -1)

    with torch.no_grad():
        by_hand = (one(*batch) + flip(one(flip(hist_pos), hist_valid, adj, mask))) / 2
        torch.testing.assert_close(mir(*batch), by_hand, rtol=1e-5, atol=1e-5)
        assert not torch.allclose(mir(*batch), one(*batch))
        both = GripPP(**SMALL, eval_mirror=True, eval_rotations=2).eval()
        both.load_state_dict(one.state_dict())
        turned = GripPP(**SMALL, eval_rotations=2).eval()
        turned.load_state_dict(one.state_dict())
        want = (turned(*batch) + flip(turned(flip(hist_pos), hist_valid, adj, mask))) / 2
        torch.testing.assert_close(both(*batch), want, rtol=1e-5, atol=1e-5)
    from grip_lightning.models.fast import native

    if native.library() is not None:  # the path is there, and refuses the mirror
        assert LeanGripPP.covers(one) and not LeanGripPP.covers(mir)
    # with a heading input the mirror image's heading is pi - theta
    hone = GripPP(**SMALL, heading_input=True).eval()
    hmir = GripPP(**SMALL, heading_input=True, eval_mirror=True).eval()
    hmir.load_state_dict(hone.state_dict())
    head = torch.rand(hist_valid.shape) * 6 * hist_valid
    with torch.no_grad():
        by_hand = (hone(*batch, hist_heading=head) + flip(hone(
            flip(hist_pos), hist_valid, adj, mask,
            hist_heading=(torch.pi - head) * hist_valid))) / 2
        torch.testing.assert_close(hmir(*batch, hist_heading=head), by_hand, rtol=1e-5,
                                   atol=1e-5)
    mir.train(), one.train()
    torch.manual_seed(0)
    a = mir(*batch)
    torch.manual_seed(0)
    torch.testing.assert_close(a, one(*batch))
