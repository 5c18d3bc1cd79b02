"""``decoder_attention_layers``: self-attention over each scene's agents on the encoders'
final states, before the decoders start from them (GripPP._decode_mixed). It must read
every agent of the scene (also those not decoded), keep the Seq2Seq nets apart, ignore
padding (test_models.py's padding and backend tests run it too), leave ``need``'s used
predictions as they are, and be the identity when its output weights are 0."""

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
from grip_lightning.models.fast.lean import LeanGripPP

DEC = dict(SMALL, trainable_graph=False, decoder_attention_layers=1, attention_heads=2,
           dropout=0.0)


def _trained(net: GripPP) -> GripPP:
    """The layers' output weights as training would leave them (not 0, as built)."""
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for layer in net.decoder_attention:
            for lin in (layer.out, layer.ffn[2]):
                lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * 0.1)
    return net


def _net(**kw) -> GripPP:
    torch.manual_seed(0)
    net = _trained(GripPP(**{**DEC, **kw}))
    warm_batchnorm(net)
    return net


@pytest.mark.parametrize("rnn", ["gru", "lstm"])
def test_a_new_layer_is_the_identity_and_a_trained_one_is_not(rnn: str) -> None:
    """As built, the layer's output weights are 0: it hands the decoders the encoders'
    states as they were, the forecast of the net without it (same weights otherwise), with
    agents appearing and vanishing and a scene of one; with weights, it changes it."""
    torch.manual_seed(0)
    net = GripPP(**{**DEC, "rnn": rnn}).eval()
    plain = GripPP(**{**DEC, "rnn": rnn, "decoder_attention_layers": 0}).eval()
    plain.load_state_dict({k: v for k, v in net.state_dict().items()
                           if not k.startswith("decoder_attention.")})
    batch = collate([make_scene(6, 1, holes=True), make_scene(1, 2), make_scene(3, 3)], 8)
    with torch.no_grad():
        torch.testing.assert_close(net(*batch), plain(*batch), rtol=1e-5, atol=1e-5)
        assert not torch.allclose(_trained(net)(*batch), plain(*batch), atol=1e-4)
    assert sum(p.numel() for p in net.decoder_attention.parameters()) > 0


def test_a_far_agent_changes_the_forecast_through_the_states() -> None:
    """An agent 60 m from everyone is no neighbour in the fixed graph (d_close 10 m) and the
    net has no attention over agents in its blocks: only the states' attention reads it.
    An agent absent at the last observed step (not decoded) is read too."""
    pos, valid = make_scene(5, 7)
    far = torch.full((1, TH + TF, 2), 60.0) + torch.arange(TH + TF)[None, :, None]
    pos2 = torch.cat([pos + 100.0, far], 0)
    valid2 = torch.ones(6, TH + TF, dtype=torch.bool)
    gone = valid2.clone()
    gone[5, TH - 1:] = False  # seen, but not at the last observed step
    for layers, changes in ((0, False), (1, True)):
        net = _net(decoder_attention_layers=layers).eval()
        with torch.no_grad():
            base = net(*collate([(pos + 100.0, valid)], 8))
            for v in (valid2, gone):
                more = net(*collate([(pos2, v)], 8))
                assert torch.allclose(more[0, :5], base[0, :5], atol=1e-5) is not changes


def test_each_seq2seq_net_reads_only_its_own_states() -> None:
    """With 2 nets the layer attends each net's states apart (the nets are its "steps"):
    the 2-net forecast is the mean of each net alone with the same layer."""
    net = _net(num_seq2seq=2).eval()
    batch = collate([make_scene(6, 1, holes=True), make_scene(3, 3)], 8)
    outs = []
    for i in range(2):
        one = GripPP(**{**DEC, "num_seq2seq": 1}).eval()
        state = {k: v for k, v in net.state_dict().items() if not k.startswith("seq2seq.")}
        state.update({k.replace(f"seq2seq.{i}.", "seq2seq.0."): v
                      for k, v in net.state_dict().items() if k.startswith(f"seq2seq.{i}.")})
        one.load_state_dict(state)
        with torch.no_grad():
            outs.append(one(*batch))
    with torch.no_grad():
        torch.testing.assert_close(net(*batch), (outs[0] + outs[1]) / 2, rtol=1e-5, atol=1e-5)


def test_need_leaves_the_used_predictions_and_their_gradients_as_they_are() -> None:
    """Agents ``need`` drops are still encoded and attended (they are in the scene); the
    needed steps and the gradients of a loss on them are unchanged. float64."""
    net = _net().double().train()
    batch = tuple(x.double() if x.is_floating_point() else x
                  for x in collate([make_scene(7, 3, holes=True), make_scene(5, 5)], 8))
    mask = batch[3]
    need = torch.randint(0, TF + 1, mask.shape, generator=torch.Generator().manual_seed(1))
    need = need * mask
    need[0, 0], need[1, :3] = TF, torch.tensor([1, 0, 3])
    steps = torch.arange(TF)[None, None, :] < need[:, :, None]
    grads = []
    for kw in ({}, {"need": need}):
        net.zero_grad()
        out = net(*batch, **kw)
        (out * steps[..., None]).square().sum().backward()
        grads.append((out[steps], [p.grad.clone() for p in net.parameters()]))
    torch.testing.assert_close(grads[0][0], grads[1][0])
    for a, b in zip(grads[0][1], grads[1][1], strict=True):
        torch.testing.assert_close(a, b)
    assert any(p.grad.abs().sum() > 0 for p in net.decoder_attention.parameters())


def test_settings_are_checked_and_the_lean_path_leaves_it_to_the_batch_path() -> None:
    with pytest.raises(ValueError, match="decoder_attention_layers"):
        GripPP(**{**DEC, "decoder_attention_layers": -1})
    with pytest.raises(ValueError, match="2r x rnn_layers"):
        GripPP(**{**DEC, "attention_heads": 3, "hidden_channels": 15, "r": 4})
    with pytest.raises(ValueError, match="dropout_at: decoder"):
        GripPP(**{**DEC, "dropout": 0.5, "dropout_at": "decoder"})
    assert not LeanGripPP.covers(_net().eval())
