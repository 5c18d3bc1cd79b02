"""``time_attention_layers``: self-attention over each agent's observed steps, after the
agent attention (models/time_attention.py). It must equal the attention written out by
hand, read only the steps an agent was observed at (and the step itself), keep agents
apart, ignore padded slots (test_models.py's padding test, with it), and be the identity
when its output weights are 0."""

from __future__ import annotations

import pytest
import torch
from test_models import (  # noqa: F401 (_single_thread: the autouse fixture)
    SMALL,
    TF,
    _single_thread,
    collate,
    make_scene,
    warm_batchnorm,
)

from grip_lightning.models import GripPP
from grip_lightning.models.time_attention import TimeAttention

TIME = dict(SMALL, trainable_graph=False, attention_layers=1, time_attention_layers=2,
            attention_heads=2)


def _layer(t_seed: int = 0) -> TimeAttention:
    torch.manual_seed(t_seed)
    layer = TimeAttention(8, 2)
    with torch.no_grad():  # a bias MLP far from its init, so the offset term counts
        for p in layer.bias.parameters():
            p.normal_(0.0, 1.0)
    return layer


def _by_hand(layer: TimeAttention, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Row by row, step by step: softmax over the steps the row was observed at (and the
    step itself) of q.k / sqrt(d) + the bias MLP of the offset / offset_scale."""
    m, t, c = x.shape
    h = layer.heads
    d = c // h
    y = layer.qkv(layer.norm1(x))
    q, k, v = y[..., :c], y[..., c:2 * c], y[..., 2 * c:]
    out = torch.zeros_like(x)
    for row in range(m):
        for step in range(t):
            keys = [s for s in range(t) if valid[row, s] or s == step]
            heads = []
            for hh in range(h):
                sl = slice(hh * d, (hh + 1) * d)
                logit = torch.stack([
                    q[row, step, sl] @ k[row, s, sl] / d ** 0.5
                    + layer.bias(torch.tensor([(s - step) / layer.offset_scale]))[hh]
                    for s in keys])
                w = torch.softmax(logit, 0)
                heads.append(sum(w[a] * v[row, s, sl] for a, s in enumerate(keys)))
            out[row, step] = torch.cat(heads)
    z = x + layer.out(out)
    return z + layer.ffn(layer.norm2(z))


@pytest.mark.parametrize("steps", [3, 6, 9])
def test_one_layer_equals_the_attention_computed_by_hand(steps: int) -> None:
    """Rows observed throughout, with holes, at one step only and at none; histories of
    several lengths (no maximum is built in)."""
    layer = _layer()
    torch.manual_seed(1)
    x = torch.randn(4, steps, 8)
    valid = torch.ones(4, steps, dtype=torch.bool)
    valid[1, ::2] = False
    valid[2, :-1] = False
    valid[3] = False
    with torch.no_grad():
        torch.testing.assert_close(layer(x, valid), _by_hand(layer, x, valid))


def test_unobserved_steps_are_not_read_and_rows_stay_apart() -> None:
    layer = _layer()
    torch.manual_seed(2)
    x = torch.randn(3, 6, 8)
    valid = torch.ones(3, 6, dtype=torch.bool)
    valid[0, 2] = False
    with torch.no_grad():
        base = layer(x, valid)
        other = x.clone()
        other[0, 2] += 50.0  # a step row 0 was not observed at
        other[2] += 3.0  # another row
        moved = layer(other, valid)
        alone = layer(x[:1], valid[:1])
    keep = [0, 1, 3, 4, 5]
    torch.testing.assert_close(moved[0, keep], base[0, keep])
    assert not torch.allclose(moved[0, 2], base[0, 2])  # the step itself still reads itself
    torch.testing.assert_close(moved[1], base[1])
    torch.testing.assert_close(alone[0], base[0])


def test_the_time_offset_bias_orders_the_steps() -> None:
    """Without the offset bias, attention over a set is blind to order: the history played
    backwards gives the output backwards. The bias (asymmetric in the offset) breaks that."""
    layer = _layer()
    torch.manual_seed(3)
    x = torch.randn(2, 6, 8)
    valid = torch.ones(2, 6, dtype=torch.bool)
    with torch.no_grad():
        ordered = layer(x.flip(1), valid).flip(1)
        assert not torch.allclose(ordered, layer(x, valid), atol=1e-4)
        layer.bias[2].weight.zero_(), layer.bias[2].bias.zero_()
        torch.testing.assert_close(layer(x.flip(1), valid).flip(1), layer(x, valid))


def _net(**kw) -> GripPP:
    torch.manual_seed(0)
    net = GripPP(**{**TIME, **kw})
    warm_batchnorm(net)
    return net


def test_zero_output_weights_are_the_net_without_it_and_the_switch_changes_the_forecast():
    net = _net().eval()
    plain = GripPP(**{**TIME, "time_attention_layers": 0}).eval()
    plain.load_state_dict({k: v for k, v in net.state_dict().items()
                           if not k.startswith("time_attention.")})
    batch = collate([make_scene(6, 1, holes=True), make_scene(3, 2)], 8)
    with torch.no_grad():
        assert not torch.allclose(net(*batch), plain(*batch), atol=1e-4)
        for layer in net.time_attention:
            for lin in (layer.out, layer.ffn[2]):
                lin.weight.zero_(), lin.bias.zero_()
        torch.testing.assert_close(net(*batch), plain(*batch))
    assert len(net.time_attention) == 2


def test_one_agent_holes_and_finite_gradients() -> None:
    net = _net()
    with torch.no_grad():
        one = net.eval()(*collate([make_scene(1, 5)], 4))
    assert one.shape == (1, 4, TF, 2) and torch.isfinite(one).all() and (one[0, 1:] == 0).all()
    net.train()
    batch = collate([make_scene(6, 1, holes=True), make_scene(2, 2)], 12, garbage=True)
    out = net(*batch)
    out[batch[3]].square().mean().backward()
    grads = [p.grad for p in net.time_attention.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert all(g.abs().sum() > 0 for g in grads if g is not None)


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="attention_heads"):
        GripPP(**{**TIME, "attention_layers": 0, "attention_heads": 3})
    with pytest.raises(ValueError, match="attention_heads"):
        TimeAttention(16, 3)
    with pytest.raises(ValueError, match="time_attention_layers"):
        GripPP(**{**TIME, "time_attention_layers": -1})
