"""AuthorsGRIP, row B1 as the authors' code had it: its parameter count and split, the
first-scene-graph quirk, the multiplying edge importance, the slots (padding, ordering, the
120 limit), the input channels of appearing / vanishing agents, a training step.

The net has 66.5 M parameters (~270 MB): it is built once for the module, every forward is
on B = 2, and a test that changes its weights puts them back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import parsed_fit_config

from grip_lightning.data.graph import GraphConfig
from grip_lightning.experiments import ablation as ab
from grip_lightning.models import MODELS, AuthorsGRIP, net_config


@pytest.fixture(scope="module")
def net() -> AuthorsGRIP:
    torch.manual_seed(0)
    return AuthorsGRIP().eval()


def _count(module: torch.nn.Module | list) -> int:
    params = module.parameters() if isinstance(module, torch.nn.Module) else module
    return sum(p.numel() for p in params)


def scenes(n: int = 9, real: tuple[int, ...] = (9, 6), seed: int = 0) -> dict:
    """B = len(real) scenes of ``n`` slots, ``real[b]`` agents each (the rest padding), all
    seen at every history step, a few metres apart (each has neighbours within 10 m); the
    graph of the data's ``authors`` rule, hops 1."""
    g = torch.Generator().manual_seed(seed)
    b = len(real)
    mask = torch.arange(n)[None, :] < torch.tensor(real)[:, None]
    pos = torch.randn(b, n, 6, 2, generator=g) * 6 + torch.linspace(0, 5, 6)[None, None, :, None]
    valid = mask[:, :, None].expand(b, n, 6).clone()
    pos = pos * valid[..., None]
    heading = torch.rand(b, n, 6, generator=g) * 6 - 3
    heading = heading * valid
    cfg = GraphConfig(d_close=10.0, hops=1, graph_norm="authors")
    adjacency = cfg.adjacency(pos[:, :, -1], valid[:, :, -1], real=mask)
    return {"hist_pos": pos, "hist_valid": valid, "adjacency": adjacency, "agent_mask": mask,
            "hist_heading": heading}


def run(net: AuthorsGRIP, s: dict) -> torch.Tensor:
    with torch.no_grad():
        return net(s["hist_pos"], s["hist_valid"], s["adjacency"], s["agent_mask"],
                   hist_heading=s["hist_heading"])


def test_parameters_are_the_authors_count_and_split(net):
    assert _count(net) == 66_508_208
    assert _count(net.blocks) == 5_558_528
    assert _count(list(net.edge_importance)) == 288_000
    assert _count([*net.encoder.parameters(), *net.decoder.parameters(),
                   *net.head.parameters()]) == 60_660_720
    assert _count(net.input_bn) == 960
    assert all(tuple(w.shape) == (2, 120, 120) and bool((w == 1).all())
               for w in net.edge_importance)  # one per block, initialised to ones
    assert net.encoder.input_size == 120 * 512 and net.encoder.hidden_size == 240
    assert MODELS["authors_grip"] is AuthorsGRIP
    assert net_config(net)["init_args"] == {"history": 6, "future": 6, "hops": 1,
                                            "max_agents": 120, "position_scale": 150.0,
                                            "dropout": 0.5}
    assert net.extra_inputs == ("hist_heading",)


def test_output_is_batch_frame_positions_per_agent(net):
    s = scenes()
    out = run(net, s)
    assert out.shape == (2, 9, 6, 2) and bool(torch.isfinite(out).all())
    assert bool((out[1, 6:] == 0).all())  # padded slots
    # absolute positions: the scene mean plus at most 150 m on each axis (the tanh)
    _, _, mean, _ = net.inputs(s["hist_pos"], s["hist_valid"], s["adjacency"],
                               s["agent_mask"], s["hist_heading"])
    offset = (out - mean[:, None, None, :])[s["agent_mask"]]
    assert bool((offset.abs() <= 150.0).all())
    shifted = dict(s, hist_pos=(s["hist_pos"] + torch.tensor([30.0, -20.0]))
                   * s["hist_valid"][..., None])
    moved = run(net, shifted) - torch.tensor([30.0, -20.0])  # the same scene, shifted
    assert torch.allclose(moved[s["agent_mask"]], out[s["agent_mask"]], atol=1e-3)


def test_every_scene_is_convolved_with_the_first_scenes_graph(net):
    s = scenes()
    out = run(net, s)
    other = s["adjacency"].clone()
    other[1] = torch.rand_like(other[1])
    assert torch.equal(run(net, dict(s, adjacency=other)), out)
    first = s["adjacency"].clone()
    first[0, 1] = 0.0  # scene 0 without its neighbours
    changed = run(net, dict(s, adjacency=first))
    assert not torch.allclose(changed[1], out[1])  # scene 1 read scene 0's graph


def test_edge_importance_multiplies_the_graph(net):
    s = scenes()
    saved = [w.detach().clone() for w in net.edge_importance]
    try:
        with torch.no_grad():
            for w in net.edge_importance:
                w[1] = 0.0  # hop 1 (the neighbours) switched off
        out = run(net, s)
        scrambled = s["adjacency"].clone()
        scrambled[0, 1] = torch.rand_like(scrambled[0, 1])
        assert torch.equal(run(net, dict(s, adjacency=scrambled)), out)  # neighbours vanish
        with torch.no_grad():
            for w in net.edge_importance:
                w[0], w[1] = 1.0, 2.0  # twice the neighbours' weight: as if A_1 were 2 A_1
        doubled = run(net, s)
        with torch.no_grad():
            for w in net.edge_importance:
                w.fill_(1.0)
        twice = s["adjacency"].clone()
        twice[:, 1] *= 2
        assert torch.allclose(run(net, dict(s, adjacency=twice)), doubled, atol=1e-5)
        assert not torch.allclose(run(net, s), doubled, atol=1e-3)
    finally:
        with torch.no_grad():
            for w, old in zip(net.edge_importance, saved, strict=True):
                w.copy_(old)


def test_padded_slots_change_nothing(net):
    s = scenes(n=9, real=(9, 6))
    out = run(net, s)
    # scene 1 padded wider, with garbage where there is no agent: the same forecast
    wide = scenes(n=9, real=(9, 6))
    n = 14
    pad = n - 9
    grow = {
        "hist_pos": torch.cat([wide["hist_pos"], torch.randn(2, pad, 6, 2) * 50], 1),
        "hist_valid": torch.cat([wide["hist_valid"], torch.ones(2, pad, 6, dtype=bool)], 1),
        "hist_heading": torch.cat([wide["hist_heading"], torch.randn(2, pad, 6)], 1),
        "agent_mask": torch.cat([wide["agent_mask"], torch.zeros(2, pad, dtype=bool)], 1),
    }
    grow["adjacency"] = torch.nn.functional.pad(wide["adjacency"], (0, pad, 0, pad), value=0.3)
    wider = run(net, grow)
    assert wider.shape == (2, n, 6, 2) and bool((wider[:, 9:] == 0).all())
    assert torch.allclose(wider[:, :9], out, atol=1e-5)
    # more slots than the net's 120, the extra ones padding: cropped, the same forecast
    crop = {k: torch.nn.functional.pad(v, (0, 0) * (v.dim() - 2) + (0, 125))
            if k != "adjacency" else torch.nn.functional.pad(v, (0, 125, 0, 125))
            for k, v in s.items()}
    cropped = run(net, crop)
    assert cropped.shape == (2, 134, 6, 2) and bool((cropped[:, 9:] == 0).all())
    assert torch.allclose(cropped[:, :9], out, atol=1e-5)


def test_agents_appearing_and_vanishing(net):
    s = scenes(n=5, real=(5, 5))
    valid = s["hist_valid"].clone()
    valid[0, 1, :4] = False  # appears at step 4
    valid[0, 3, 3:] = False  # vanished after step 2: seen only earlier in the window
    pos = s["hist_pos"] * valid[..., None]
    s = dict(s, hist_valid=valid, hist_pos=pos, hist_heading=s["hist_heading"] * valid)
    x, graph, mean, order = net.inputs(s["hist_pos"], s["hist_valid"], s["adjacency"],
                                       s["agent_mask"], s["hist_heading"])
    # the vanished agent goes after the visible ones
    assert order[0].tolist() == [0, 1, 2, 4, 3] and order[1].tolist() == list(range(5))
    seen = [0, 1, 2, 4]
    assert torch.allclose(mean[0], pos[0, seen, -1].mean(0))  # visible at the last frame
    m = x[0, 3]  # (T, V) the mask channel of scene 0, sorted slots
    assert m[:, 0].tolist() == [1.0] * 6
    assert m[:, 1].tolist() == [0.0] * 4 + [1.0] * 2  # present and visible at the end
    assert m[:, 4].tolist() == [0.0] * 6  # the vanished agent: mask 0 throughout ...
    rel = (pos[0, 3, :3] - mean[0]) / 150.0  # ... but its positions and heading are kept
    assert torch.allclose(x[0, :2, :3, 4].T, rel, atol=1e-6)
    assert torch.allclose(x[0, 2, :3, 4], s["hist_heading"][0, 3, :3])
    assert bool((x[0, :, 3:, 4] == 0).all()) and bool((x[0, :, :, 5:] == 0).all())
    assert torch.allclose(x[0, :2, 4:, 1].T, (pos[0, 1, 4:] - mean[0]) / 150.0, atol=1e-6)
    # padding keeps its self entry of 1 (their graph's A^0), real agents theirs
    assert graph.shape == (2, 120, 120) and bool((graph[0].diagonal()[5:] == 1).all())
    # the forecast comes back in the caller's slots: the same as for the data in order
    out = run(net, s)
    perm = torch.tensor([[0, 1, 2, 4, 3], [0, 1, 2, 3, 4]])  # scene 0 in order by hand
    ordered = {k: torch.gather(v, 1, perm.view(2, 5, *(1,) * (v.dim() - 2)).expand_as(v))
               for k, v in s.items() if k != "adjacency"}
    ordered["adjacency"] = s["adjacency"][:, :, perm[0]][:, :, :, perm[0]]
    back = torch.gather(run(net, ordered), 1, perm[:, :, None, None].expand(2, 5, 6, 2))
    assert torch.allclose(back, out, atol=1e-6)
    # (perm[0] swaps two slots: it is its own inverse; scene 1's slots did not move)


def test_more_than_120_agents_is_a_clear_error(net):
    s = scenes(n=121, real=(121, 3))
    with pytest.raises(ValueError, match="a scene has 121 agents but AuthorsGRIP has 120"):
        run(net, s)
    with pytest.raises(ValueError, match="hist_heading"):
        net(s["hist_pos"], s["hist_valid"], s["adjacency"], s["agent_mask"])


def test_a_training_step_runs(net):
    s = scenes(n=6, real=(6, 4))
    net.train()
    try:
        out = net(s["hist_pos"], s["hist_valid"], s["adjacency"], s["agent_mask"],
                  hist_heading=s["hist_heading"])
        loss = ((out - s["hist_pos"][:, :, -1:]) / 150.0).square()[s["agent_mask"]].mean()
        loss.backward()
        for p in (net.edge_importance[0], net.blocks[0]["graph"].weight,
                  net.encoder.weight_ih_l0, net.head.weight, net.input_bn.weight):
            assert p.grad is not None and bool(torch.isfinite(p.grad).all())
        assert float(net.edge_importance[0].grad.abs().sum()) > 0
    finally:
        net.zero_grad(set_to_none=True)
        net.eval()


def test_trains_through_grip_module_on_collated_scenes(net, synthetic_scenes):
    """The project's batch (the collator, graph_norm authors, hops 1, 120 slots): GripModule
    hands it the heading and scores ``loss: position_mse``."""
    from grip_lightning.data import SceneCollator, load_split
    from grip_lightning.train.module import GripModule

    arrays = load_split(synthetic_scenes, "val")
    graph = GraphConfig(d_close=10.0, hops=1, graph_norm="authors", max_agents=120)
    crowded = int(np.argmax(np.diff(arrays.offsets)))  # the scene with the most agents
    batch = SceneCollator(arrays, graph)([crowded, (crowded + 1) % arrays.num_scenes])
    module = GripModule(net, loss="position_mse")
    with torch.no_grad():
        pred = module(batch)
    assert pred.shape == batch.fut_pos.shape
    assert bool(torch.isfinite(module.compute_loss(pred, batch)))


def test_the_overlay_composes_to_this_net_and_is_no_table_row(fit_parser):
    root = Path(__file__).resolve().parents[2]
    folder = root / "configs" / "ablation"
    flat = parsed_fit_config(fit_parser, root / "configs" / "apolloscape_grip_pp.yaml",
                             folder / "paper.yaml", folder / "authors_b01.yaml")
    assert flat["model.net.class_path"] == "grip_lightning.models.AuthorsGRIP"
    assert {k.rpartition(".")[2] for k in flat if k.startswith("model.net.init_args.")} == {
        "history", "future", "hops", "max_agents", "position_scale", "dropout"}
    want = {"model.loss": "position_mse", "model.lr": 0.001, "model.lr_schedule": "none",
            "data.batch_size": 64, "data.hops": 1, "data.graph_norm": "authors",
            "data.d_close": 10.0, "data.max_agents": 120, "data.rotate_p": 0.0}
    assert {k: flat[k] for k in want} == want
    # grip ablation's rows are the b*.yaml files: this overlay would stop the table there
    assert all(r.config.name != "authors_b01.yaml" for r in ab.discover(folder))
