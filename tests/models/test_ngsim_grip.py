"""GRIP (ablation row B1) on NGSIM: the config is B1's switches on the GRIP++ NGSIM config,
and the position path scales positions in and out consistently at highway scale (its poor
scores come from the design, docs: configs/ngsim_grip.yaml, not from a scale mismatch)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

from grip_lightning.models import GripPP

ROOT = Path(__file__).resolve().parents[2]

#: B1's net on NGSIM's horizons (3 s history, 5 s future at 5 Hz), small enough for a test
B1 = dict(history=15, future=25, input="position", batchnorm=False, residual=True,
          rnn="lstm", num_blocks=10, hidden_channels=16, decoder_residual=False,
          trainable_graph=False, num_seq2seq=1, r=2, max_agents=32)


def _load(name: str) -> dict:
    return yaml.safe_load((ROOT / "configs" / name).read_text())


def test_ngsim_grip_is_b01_switches_on_ngsim_grip_pp():
    grip, base, b01 = _load("ngsim_grip.yaml"), _load("ngsim_grip_pp.yaml"), \
        _load("ablation/b01_grip.yaml")
    want = {**base["model"]["net"]["init_args"], **b01["model"]["net"]["init_args"]}
    assert grip["model"]["net"]["init_args"] == want
    assert grip["model"]["net"]["class_path"] == base["model"]["net"]["class_path"]
    assert grip["data"] == {**base["data"], **b01["data"]}
    assert grip["trainer"] == base["trainer"]
    assert {k: v for k, v in grip["model"].items() if k != "net"} == \
        {k: v for k, v in base["model"].items() if k != "net"}


def _highway(seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Two scenes of three cars along +y at 10-20 m/s, spread over +-27 m (NGSIM metres)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(15, dtype=torch.float32) * 0.2 - 2.8  # the last observed step at t = 0
    y0 = torch.rand(2, 3, 1, generator=g) * 54 - 27
    x0 = torch.randint(-2, 3, (2, 3, 1), generator=g).float() * 3.6
    v = torch.rand(2, 3, 1, generator=g) * 10 + 10
    pos = torch.stack([x0.expand(2, 3, 15), y0 + v * t], dim=-1)
    valid = torch.ones(2, 3, 15, dtype=torch.bool)
    valid[1, 2, :4] = False  # one car seen late
    pos = pos * valid.unsqueeze(-1)
    adjacency = torch.eye(3).expand(2, 2, 3, 3).contiguous()
    return pos, valid, adjacency, torch.ones(2, 3, dtype=torch.bool)


@pytest.mark.parametrize("backend", ["torch", "auto"])
def test_position_scale_is_undone_on_the_way_out(backend):
    """Scaling the scene and ``position_scale`` by the same k scales the forecast by k: the
    net sees the same numbers, so the scale in (features, decoder start) and out (the
    decoded positions) is one and the same."""
    torch.manual_seed(0)
    a = GripPP(**B1, position_scale=100.0, backend=backend).eval()
    b = GripPP(**B1, position_scale=300.0, backend=backend).eval()
    b.load_state_dict(a.state_dict())
    pos, valid, adj, mask = _highway()
    with torch.no_grad():
        out_a, out_b = a(pos, valid, adj, mask), b(pos * 3, valid, adj, mask)
    assert out_a.abs().max() > 1.0  # a real forecast in metres, not zeros
    torch.testing.assert_close(out_b, out_a * 3, rtol=1e-5, atol=1e-4)


def test_position_decoder_starts_from_the_scaled_last_position():
    torch.manual_seed(0)
    net = GripPP(**B1, backend="torch").eval()
    seen: list[torch.Tensor] = []
    # the decoders' first input: the ``start`` the stacked ensemble is called with
    net.seq2seq.register_forward_hook(lambda m, args, out: seen.append(args[1]))
    pos, valid, adj, mask = _highway()
    with torch.no_grad():
        net(pos, valid, adj, mask)
    assert len(seen) == 1
    torch.testing.assert_close(seen[0], pos[:, :, -1].reshape(-1, 2) / 100.0)
