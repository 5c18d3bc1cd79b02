"""``attention_layers``: self-attention over each scene's agents after the graph-conv blocks
(models/agent_attention.py). It must see every agent of the scene (not only those within
d_close), ignore padded slots and their garbage (test_models.py's padding test, with
attention), cope with one agent and with agents that appear and vanish, follow a reordering
of the agents, and be the identity when its output weights are 0."""

from __future__ import annotations

import pytest
import torch
from test_models import (  # noqa: F401 (_single_thread: the autouse fixture)
    SMALL,
    TF,
    TH,
    _single_thread,
    collate,
    make_scene,
    warm_batchnorm,
)

from grip_lightning.models import GripPP
from grip_lightning.models.agent_attention import AgentAttention
from grip_lightning.models.fast.lean import LeanGripPP

ATT = dict(SMALL, trainable_graph=False, attention_layers=2, attention_heads=2)


def _net(**kw) -> GripPP:
    torch.manual_seed(0)
    net = GripPP(**{**ATT, **kw})
    warm_batchnorm(net)
    return net


def test_one_agent_and_agents_appearing_and_vanishing() -> None:
    net = _net()
    with torch.no_grad():
        one = net(*collate([make_scene(1, 5)], 4))
        holes = net(*collate([make_scene(7, 1, holes=True), make_scene(2, 2, holes=True)], 9))
    assert one.shape == (1, 4, TF, 2) and torch.isfinite(one).all() and (one[0, 1:] == 0).all()
    assert holes.shape == (2, 9, TF, 2) and torch.isfinite(holes).all()


def test_a_far_agent_changes_the_forecast_with_attention_only() -> None:
    """An agent 60 m from everyone is no neighbour in the fixed graph (d_close 10 m): the
    graph-only net ignores it; attention reads it."""
    pos, valid = make_scene(5, 7)
    far = torch.full((1, TH + TF, 2), 60.0) + torch.arange(TH + TF)[None, :, None]
    pos2 = torch.cat([pos + 100.0, far], 0)
    valid2 = torch.ones(6, TH + TF, dtype=torch.bool)
    for layers, changes in ((0, False), (1, True)):
        net = _net(attention_layers=layers).eval()
        with torch.no_grad():
            base = net(*collate([(pos + 100.0, valid)], 8))
            more = net(*collate([(pos2, valid2)], 8))
        assert torch.allclose(more[0, :5], base[0, :5], atol=1e-5) is not changes, layers


def test_reordering_the_agents_reorders_the_forecast() -> None:
    net = _net().eval()
    pos, valid = make_scene(7, 2, holes=True)
    perm = torch.tensor([3, 0, 6, 1, 5, 2, 4])
    with torch.no_grad():
        out = net(*collate([(pos, valid)], 7))
        shuffled = net(*collate([(pos[perm], valid[perm])], 7))
    torch.testing.assert_close(shuffled[0], out[0, perm], atol=1e-5, rtol=0)


def test_zero_output_weights_are_the_graph_only_net() -> None:
    net = _net().eval()
    plain = GripPP(**{**ATT, "attention_layers": 0}).eval()
    plain.load_state_dict({k: v for k, v in net.state_dict().items()
                           if not k.startswith("attention.")})
    with torch.no_grad():
        for layer in net.attention:
            for lin in (layer.out, layer.ffn[2]):
                lin.weight.zero_(), lin.bias.zero_()
        batch = collate([make_scene(6, 1, holes=True), make_scene(3, 2)], 8)
        torch.testing.assert_close(net(*batch), plain(*batch))
    assert sum(p.numel() for p in net.attention.parameters()) > 0


def test_trains_with_finite_gradients_through_padding() -> None:
    net = _net().train()
    batch = collate([make_scene(6, 1, holes=True), make_scene(2, 2)], 12, garbage=True)
    out = net(*batch)
    out[batch[3]].square().mean().backward()
    grads = [p.grad for p in net.attention.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads if g is not None)


def test_settings_are_checked_and_the_lean_path_covers_it() -> None:
    with pytest.raises(ValueError, match="attention_heads"):
        GripPP(**{**ATT, "attention_heads": 3})
    with pytest.raises(ValueError, match="attention_heads"):
        AgentAttention(16, 3)
    with pytest.raises(ValueError, match="attention_layers"):
        GripPP(**{**ATT, "attention_layers": -1})
    # the one-scene path runs the net's own attention module (tests/deploy/
    # test_predictor_lean.py checks its forecast against the batch path's)
    assert LeanGripPP.covers(_net().eval()) is LeanGripPP.covers(GripPP(**SMALL).eval())


def _by_hand(layer: AgentAttention, x, anchor, valid, mask) -> torch.Tensor:
    """One layer, agent by agent and step by step: softmax over the scene's agents observed
    at the step (and the agent itself) of q.k / sqrt(d) + the bias MLP of (dx, dy, dist)."""
    b, n = mask.shape
    t, c = x.shape[1], x.shape[2]
    h = layer.heads
    d = c // h
    out = torch.zeros_like(x)
    row = 0
    for s in range(b):
        ids = [row + i for i in range(int(mask[s].sum()))]
        row += len(ids)
        slots = mask[s].nonzero().squeeze(1).tolist()
        y = layer.qkv(layer.norm1(x[ids]))  # (n_s, T, 3C)
        q, k, v = y[..., :c], y[..., c:2 * c], y[..., 2 * c:]
        for i, qi in enumerate(ids):
            for step in range(t):
                keys = [j for j, sj in enumerate(slots) if valid[s, sj, step] or j == i]
                heads = []
                for hh in range(h):
                    sl = slice(hh * d, (hh + 1) * d)
                    logit = torch.stack([
                        q[i, step, sl] @ k[j, step, sl] / d ** 0.5 + layer.bias(torch.cat([
                            (anchor[ids[j]] - anchor[qi]) / layer.position_scale,
                            ((anchor[ids[j]] - anchor[qi]) / layer.position_scale).norm()[None]
                        ]))[hh] for j in keys])
                    w = torch.softmax(logit, 0)
                    heads.append(sum(w[a] * v[j, step, sl] for a, j in enumerate(keys)))
                out[qi, step] = torch.cat(heads)
    y = x + layer.out(out)
    return y + layer.ffn(layer.norm2(y))


def test_one_layer_equals_the_attention_computed_by_hand() -> None:
    """Three scenes of 4, 1 and 3 agents (with unobserved steps) in 5 slots, grouped three
    ways and traced: each equals the loop over agents and steps, gradients included."""
    for channels, heads in ((8, 2), (32, 2)):  # heads of 4 and of 16 (grip::attend's C)
        torch.manual_seed(3)
        _check_by_hand(AgentAttention(channels, heads=heads, groups=2).eval(), channels)


def _check_by_hand(layer: AgentAttention, c: int) -> None:
    torch.manual_seed(3)
    mask = torch.zeros(3, 5, dtype=torch.bool)
    mask[0, :4], mask[1, 0], mask[2, [0, 2, 4]] = True, True, True
    valid = mask[:, :, None] & (torch.rand(3, 5, TH) > 0.3)
    idx = mask.reshape(-1).nonzero().squeeze(1)
    x = torch.randn(idx.numel(), TH, c)
    anchor = torch.randn(idx.numel(), 2) * 15
    with torch.no_grad():
        want = _by_hand(layer, x, anchor, valid, mask)
        for groups in (1, 2, 3):
            layer.groups = groups
            torch.testing.assert_close(layer(x, anchor, valid, mask, idx), want,
                                       rtol=1e-5, atol=1e-5)
        traced = torch.jit.trace(layer, (x, anchor, valid, mask, idx))
        torch.testing.assert_close(traced(x, anchor, valid, mask, idx), want,
                                   rtol=1e-5, atol=1e-5)
    # and every gradient: padded slots (which read a real row) and unobserved keys add
    # nothing to any of them
    w = torch.randn_like(x)
    leaves = [x.requires_grad_(), *layer.parameters()]
    want = torch.autograd.grad((_by_hand(layer, x, anchor, valid, mask) * w).sum(), leaves)
    for groups in (1, 2, 3):
        layer.groups = groups
        got = torch.autograd.grad((layer(x, anchor, valid, mask, idx) * w).sum(), leaves)
        for a, b in zip(got, want, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_attention_dropout_acts_in_training_only_on_every_attention_layer() -> None:
    """``attention_dropout`` drops on the residual branches of the agent, time and decoder
    attention layers in training; in eval the net is the one without it."""
    batch = collate([make_scene(6, 1, holes=True), make_scene(3, 2)], 8)
    layers = {"attention_layers": 1, "time_attention_layers": 1, "decoder_attention_layers": 1}
    for on in layers:
        kw = {k: int(k == on) for k in layers} | {"dropout": 0.0}
        plain, drop = _net(**kw), _net(**kw, attention_dropout=0.5)
        with torch.no_grad():  # the decoder's layer is built as the identity: give it weights
            for p in plain.decoder_attention.parameters():
                p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(2)) * 0.1)
        drop.load_state_dict(plain.state_dict())
        mods = {"attention_layers": drop.attention, "time_attention_layers":
                drop.time_attention, "decoder_attention_layers": drop.decoder_attention}[on]
        assert [m.dropout.p for m in mods] == [0.5]
        with torch.no_grad():
            torch.manual_seed(1)
            a = plain.train()(*batch)
            torch.manual_seed(1)
            assert not torch.allclose(drop.train()(*batch), a, atol=1e-4), on
            torch.testing.assert_close(drop.eval()(*batch), plain.eval()(*batch))
    with pytest.raises(ValueError, match="attention_dropout"):
        GripPP(**{**ATT, "attention_dropout": 1.5})
