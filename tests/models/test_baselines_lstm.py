"""V-LSTM, CS-LSTM, CS-LSTM(M): shapes, padding, the social grid, maneuvers, the NLL hook,
checkpoints, and a tiny ``grip fit`` on the prepared NGSIM subset."""

from __future__ import annotations

import math
import os
from pathlib import Path

import pytest
import torch
import yaml
from conftest import grip_in_process
from torch import Tensor

from grip_lightning.data.batch import SceneBatch
from grip_lightning.models import (
    CSLSTM,
    MODELS,
    VLSTM,
    ConstantVelocity,
    build_model,
    build_net,
    net_config,
)
from grip_lightning.models.cslstm import grid_cells
from grip_lightning.models.lstm_parts import (
    CELL_LENGTH,
    GRID_REACH,
    LANE_WIDTH,
    bivariate_nll,
    masked_gaussian_loss,
)
from grip_lightning.train.module import GripModule

ROOT = Path(__file__).resolve().parents[2]
SUBSET = ROOT.parent / "shared" / "data" / "ngsim_us101_subset" / "us101_subset.csv.gz"
TH, TF = 15, 25
SMALL = dict(embedding=8, encoder_hidden=8, dyn_embedding=8, decoder_hidden=8)
CS_SMALL = dict(SMALL, soc_conv=8, conv_3x1=4)


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def nets() -> list[torch.nn.Module]:
    torch.manual_seed(0)
    return [VLSTM(**SMALL).eval(), CSLSTM(**CS_SMALL).eval(),
            CSLSTM(maneuvers=True, **CS_SMALL).eval()]


def highway(offsets: list[tuple[float, float]], seed: int = 0) -> tuple[Tensor, Tensor]:
    """One scene: agents at (dx, dy) from agent 0 at the last observed step, driving +y at
    ~25 m/s (0.2 s steps) with a little noise. pos (n, TH+TF, 2), valid (n, TH+TF)."""
    g = torch.Generator().manual_seed(seed)
    n = len(offsets)
    t = torch.arange(TH + TF, dtype=torch.float32) - (TH - 1)
    speed = 5.0 + torch.rand(n, generator=g)
    pos = torch.zeros(n, TH + TF, 2)
    pos[..., 0] = torch.tensor([o[0] for o in offsets])[:, None]
    pos[..., 1] = torch.tensor([o[1] for o in offsets])[:, None] + speed[:, None] * t
    pos = pos + torch.randn(n, TH + TF, 2, generator=g) * 0.05
    return pos, torch.ones(n, TH + TF, dtype=torch.bool)


def collate(scenes: list[tuple[Tensor, Tensor]], slots: int,
            garbage: bool = False) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """hist_pos, hist_valid, adjacency, agent_mask, fut_pos, fut_valid, padded to ``slots``;
    with ``garbage`` the padded slots hold random tracks (which must not matter)."""
    b = len(scenes)
    pos = torch.zeros(b, slots, TH + TF, 2)
    valid = torch.zeros(b, slots, TH + TF, dtype=torch.bool)
    mask = torch.zeros(b, slots, dtype=torch.bool)
    for i, (p, v) in enumerate(scenes):
        pos[i, : len(p)], valid[i, : len(p)], mask[i, : len(p)] = p, v, True
    if garbage:
        pad = ~mask
        pos[pad] = torch.randn(int(pad.sum()), TH + TF, 2) * 10
        valid[pad] = True
    adj = torch.zeros(b, 2, slots, slots)
    return (pos[:, :, :TH], valid[:, :, :TH], adj, mask, pos[:, :, TH:], valid[:, :, TH:])


# -- shapes, padding, masks ---------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 7])
def test_shapes_one_and_many_agents(n):
    offsets = [(0.0, 0.0)] + [(LANE_WIDTH * (i % 3 - 1), 6.0 * i) for i in range(1, n)]
    inputs = collate([highway(offsets)], n)[:4]
    for net in nets():
        out = net(*inputs)
        assert out.shape == (1, n, TF, 2) and torch.isfinite(out).all()
        assert net.gaussian(*inputs).shape == (1, n, TF, 5)


def test_padding_and_garbage_do_not_change_real_agents():
    scenes = [highway([(0, 0), (3.7, 10), (-3.7, -20)], 1), highway([(0, 0)], 2)]
    base = collate(scenes, 3)[:4]
    padded = collate(scenes, 9, garbage=True)[:4]
    for net in nets():
        a, b = net(*base), net(*padded)
        torch.testing.assert_close(b[:, :3], a)
        assert (b[0, 3:] == 0).all() and (b[1, 1:] == 0).all()  # padding: zeros


def test_agents_appearing_and_vanishing():
    pos, valid = highway([(0, 0), (3.7, 8), (-3.7, 12)], 3)
    valid[1, :5] = False  # appears late: forecast from what it has
    valid[2, 10:] = False  # vanished before the last observed step: held where last seen
    pos = pos * valid[..., None]
    inputs = collate([(pos, valid)], 3)[:4]
    lone = collate([(pos[:2], valid[:2])], 2)[:4]
    for net in nets():
        out = net(*inputs)
        assert torch.isfinite(out).all()
        torch.testing.assert_close(out[0, 2], pos[2, 9].expand(TF, 2))
        # a vanished agent is nobody's neighbour: the others' forecasts ignore it
        torch.testing.assert_close(out[:, :2], net(*lone))


def test_no_agent_at_the_last_step_is_held_not_an_error():
    pos, valid = highway([(0, 0)])
    valid[:, TH - 1:] = False
    for net in nets():
        out = net(*collate([(pos * valid[..., None], valid)], 2)[:4])
        torch.testing.assert_close(out[0, 0], pos[0, TH - 2].expand(TF, 2))


# -- the social grid ----------------------------------------------------------------------
def _cells(offsets: list[tuple[float, float]], lane: list[int] | None = None) -> list[int]:
    pos = torch.tensor(offsets, dtype=torch.float32)[None]
    present = torch.ones(1, len(offsets), dtype=torch.bool)
    lanes = None if lane is None else torch.tensor([lane])
    return grid_cells(pos, present, lanes)[0, 0].tolist()


def test_grid_cells_edges_lanes_and_self():
    # lon index = round(dy / 15 ft) + 6, lat 0 left / 1 own / 2 right, cell = lon * 3 + lat
    cells = _cells([(0, 0), (0, GRID_REACH), (0, -GRID_REACH), (0, GRID_REACH + 0.01),
                    (-LANE_WIDTH, 0.4 * CELL_LENGTH), (LANE_WIDTH, -0.6 * CELL_LENGTH),
                    (2 * LANE_WIDTH, 0), (0.49 * LANE_WIDTH, 3 * CELL_LENGTH)])
    assert cells == [-1, 12 * 3 + 1, 0 * 3 + 1, -1, 6 * 3 + 0, 5 * 3 + 2, -1, 9 * 3 + 1]


def test_grid_lane_ids_override_offsets_and_unknown_falls_back():
    offsets = [(0, 0), (LANE_WIDTH, 5), (0.2, 10), (LANE_WIDTH, 20)]
    # neighbour 1 by id two lanes left (out), 2 by id one lane right, 3 unknown: by offset
    cells = _cells(offsets, lane=[3, 1, 4, -1])
    lon = [round(dy / CELL_LENGTH) + 6 for _, dy in offsets]
    assert cells == [-1, -1, lon[2] * 3 + 2, lon[3] * 3 + 2]
    unknown_target = _cells(offsets, lane=[-1, 1, 4, 2])  # every pair falls back
    assert unknown_target == _cells(offsets)


def _social_input(net: CSLSTM, inputs: tuple[Tensor, ...]) -> Tensor:
    seen = []
    handle = net.social.register_forward_hook(lambda m, args, out: seen.append(args[0]))
    net(*inputs)
    handle.remove()
    return seen[0]


def test_no_neighbours_gives_zero_social_tensor_and_a_forecast():
    net = nets()[1]
    me = highway([(0, 0)])
    alone = collate([me], 1)[:4]
    grid = _social_input(net, alone)
    assert grid.shape == (1, 8, 13, 3) and (grid == 0).all()
    assert torch.isfinite(net(*alone)).all()
    # vehicles outside the grid (100 m ahead; 2 lanes over) change nothing for agent 0
    other = highway([(0, 100.0), (2 * LANE_WIDTH, 5.0)], seed=5)
    far = collate([(torch.cat([me[0], other[0]]), torch.cat([me[1], other[1]]))], 3)[:4]
    torch.testing.assert_close(net(*far)[:, :1], net(*alone))


def test_neighbour_lands_in_its_cell_and_edge_neighbour_counts():
    net = nets()[1]
    inputs = collate([highway([(0, 0), (LANE_WIDTH, GRID_REACH)])], 2)[:4]
    grid = _social_input(net, inputs)
    filled = (grid != 0).any(1)  # (targets, 13, 3)
    assert filled[0].nonzero().tolist() == [[12, 2]]  # ahead edge cell, right lane
    assert filled[1].nonzero().tolist() == [[0, 0]]   # and agent 0 is behind-left of it


def test_masked_slots_never_enter_a_grid():
    net = nets()[1]
    clean = collate([highway([(0, 0), (0, 10)])], 4)
    dirty = collate([highway([(0, 0), (0, 10)])], 4, garbage=True)
    # garbage slots placed inside agent 0's grid
    hist = dirty[0].clone()
    hist[0, 2:] = clean[0][0, :1] + torch.tensor([0.0, 5.0])
    torch.testing.assert_close(net(hist, *dirty[1:4])[:, :2], net(*clean[:4])[:, :2])


# -- maneuvers ----------------------------------------------------------------------------
def test_maneuver_switch_six_outputs_and_most_probable_at_eval():
    plain, man = nets()[1], nets()[2]
    assert not hasattr(plain, "lat_head")
    assert man.decoder.lstm.input_size == plain.decoder.lstm.input_size + 5
    inputs = collate([highway([(0, 0), (3.7, 10), (-3.7, -5)])], 3)[:4]
    all6 = man.gaussian_all(*inputs)
    assert all6.shape == (1, 3, 6, TF, 5)
    assert (all6[..., :2] - all6[:, :, :1, :, :2]).abs().amax() > 0  # they differ
    lat, lon = man.maneuver_probs(*inputs)
    torch.testing.assert_close(lat.sum(-1), torch.ones(1, 3))
    best = lon.argmax(-1) * 3 + lat.argmax(-1)  # (1, 3)
    expected = all6[0, torch.arange(3), best[0]][..., :2]
    torch.testing.assert_close(man(*inputs)[0], expected)
    with pytest.raises(ValueError, match="maneuvers=True"):
        plain.gaussian_all(*inputs)


def test_training_decodes_the_true_maneuver_and_adds_cross_entropy():
    man = nets()[2].train()
    hist, hvalid, adj, mask, fut, fvalid = collate([highway([(0, 0), (3.7, 10)])], 2)
    kw = dict(fut_pos=fut, fut_mask=fvalid)
    lat, lon = torch.tensor([[0, 2]]), torch.tensor([[1, 0]])
    mse = man.training_loss(hist, hvalid, adj, mask, kind="mse", lat_maneuver=lat,
                            lon_maneuver=lon, **kw)
    # the decoder saw the true maneuvers: same squared error as decoding them by hand
    _, anchor, ctx = man._encode(hist, hvalid, mask, None)
    params = man._decode(ctx, anchor, lat[0], lon[0])
    torch.testing.assert_close(mse, (params[..., :2] - fut[0]).square().sum(-1).mean())
    nll = man.training_loss(hist, hvalid, adj, mask, kind="nll", lat_maneuver=lat,
                            lon_maneuver=lon, **kw)
    lat_logits, lon_logits = man._logits(ctx)
    ce = (torch.nn.functional.cross_entropy(lat_logits, lat[0])
          + torch.nn.functional.cross_entropy(lon_logits, lon[0]))
    torch.testing.assert_close(nll, bivariate_nll(params, fut[0]).mean() + ce)
    # unknown labels: no classification term, decoded at the most probable maneuver
    unknown = torch.full((1, 2), -1)
    u = man.training_loss(hist, hvalid, adj, mask, kind="nll", lat_maneuver=unknown,
                          lon_maneuver=unknown, **kw)
    best = man._decode(ctx, anchor, lat_logits.argmax(-1), lon_logits.argmax(-1))
    torch.testing.assert_close(u, bivariate_nll(best, fut[0]).mean())
    with pytest.raises(ValueError, match="lat_maneuver must be -1"):
        man.training_loss(hist, hvalid, adj, mask, lat_maneuver=torch.tensor([[0, 3]]),
                          lon_maneuver=lon, **kw)


def test_maneuver_model_needs_the_prepared_labels():
    """One home for the maneuver rule (``grip prepare ngsim``): without the labels the
    maneuver model refuses to train rather than guess them another way."""
    man = CSLSTM(maneuvers=True, **CS_SMALL)
    hist, hvalid, adj, mask, fut, fvalid = collate([highway([(0, 0), (0, 20)])], 2)
    with pytest.raises(ValueError, match="prepare it with `grip prepare ngsim`"):
        man.training_loss(hist, hvalid, adj, mask, fut_pos=fut, fut_mask=fvalid)


# -- lanes --------------------------------------------------------------------------------
def test_lane_id_mode_reads_lane_and_names_a_missing_one():
    net = CSLSTM(grid_lanes="lane_id", **CS_SMALL).eval()
    assert net.extra_inputs == ("lane",)
    inputs = collate([highway([(0, 0), (LANE_WIDTH, 10)])], 2)[:4]
    with pytest.raises(ValueError, match="needs the `lane` input"):
        net(*inputs)
    with pytest.raises(ValueError, match="lane must be"):
        net(*inputs, lane=torch.ones(1, 2, 3, dtype=torch.long))
    unknown = torch.full((1, 2, TH + TF), -1)  # unknown ids: the offset rule
    offset = CSLSTM(**CS_SMALL)
    offset.load_state_dict(net.state_dict())
    torch.testing.assert_close(net(*inputs, lane=unknown), offset.eval()(*inputs))


# -- the Gaussian and its loss ------------------------------------------------------------
def test_nll_matches_torch_multivariate_normal():
    g = torch.Generator().manual_seed(0)
    mu = torch.randn(50, 2, generator=g, dtype=torch.float64)
    sig = torch.rand(50, 2, generator=g, dtype=torch.float64) * 3 + 0.1
    rho = torch.rand(50, 1, generator=g, dtype=torch.float64) * 1.98 - 0.99
    x = torch.randn(50, 2, generator=g, dtype=torch.float64) * 2
    cov = torch.stack([torch.stack([sig[:, 0] ** 2, rho[:, 0] * sig[:, 0] * sig[:, 1]], -1),
                       torch.stack([rho[:, 0] * sig[:, 0] * sig[:, 1], sig[:, 1] ** 2], -1)], -2)
    ref = -torch.distributions.MultivariateNormal(mu, covariance_matrix=cov).log_prob(x)
    ours = bivariate_nll(torch.cat([mu, sig, rho], -1), x)
    torch.testing.assert_close(ours, ref)
    # a hand value: standard normal at the mean = log(2 pi)
    one = bivariate_nll(torch.tensor([0.0, 0, 1, 1, 0]), torch.zeros(2))
    assert math.isclose(float(one), math.log(2 * math.pi), rel_tol=1e-6)


def test_masked_loss_ignores_masked_entries_even_if_infinite():
    params = torch.tensor([[0.0, 0, 1, 1, 0], [0, 0, 0, 1, 0]])  # second: sigma 0 -> inf
    target = torch.zeros(2, 2)
    mask = torch.tensor([True, False])
    assert math.isclose(float(masked_gaussian_loss(params, target, mask, "nll")),
                        math.log(2 * math.pi), rel_tol=1e-6)
    assert float(masked_gaussian_loss(params, target, torch.zeros(2, dtype=torch.bool),
                                      "mse")) == 0.0
    with pytest.raises(ValueError, match="'nll' or 'mse'"):
        masked_gaussian_loss(params, target, mask, "l1")  # type: ignore[arg-type]


def _scene_batch(inputs: tuple[Tensor, ...], **extra: Tensor) -> SceneBatch:
    hist, hvalid, adj, mask, fut, fvalid = inputs
    b, n = mask.shape
    batch = SceneBatch(
        pos=torch.cat([hist, fut], 2), valid=torch.cat([hvalid, fvalid], 2), agent_mask=mask,
        scored=mask & hvalid[:, :, -1], agent_type=mask.long(),
        agent_id=torch.arange(n).expand(b, n), adjacency=adj,
        origin=torch.zeros(b, 2, dtype=torch.float64), rotation=torch.zeros(b),
        scene_id=torch.arange(b), history=TH)
    for k, v in extra.items():  # the data contract's coming fields (lane, maneuvers)
        setattr(batch, k, v)
    return batch


def test_module_nll_calls_the_net_hook_and_pretrains_with_mse(monkeypatch):
    inputs = collate([highway([(0, 0), (3.7, 10)]), highway([(0, 0)], 1)], 2)
    batch = _scene_batch(inputs, lat_maneuver=torch.tensor([[0, 1], [2, -1]]),
                         lon_maneuver=torch.tensor([[0, 1], [0, -1]]))
    net = nets()[2].train()
    module = GripModule(net, loss="nll", pretrain_epochs=2)
    seen = {}
    real = net.training_loss

    def spy(*args, **kwargs):
        seen.update(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(net, "training_loss", spy)
    loss = module.training_loss(batch)
    assert seen["kind"] == "mse" and seen["lat_maneuver"] is batch.lat_maneuver
    torch.testing.assert_close(loss, real(*inputs[:4], fut_pos=inputs[4], fut_mask=inputs[5]
                                          & batch.scored[:, :, None], kind="mse",
                                          lat_maneuver=batch.lat_maneuver,
                                          lon_maneuver=batch.lon_maneuver))
    monkeypatch.setattr(GripModule, "current_epoch", property(lambda self: 2))
    module.training_loss(batch).backward()
    assert seen["kind"] == "nll"
    # data without label fields: the net gets None and refuses (one home for the rule)
    with pytest.raises(ValueError, match="grip prepare ngsim"):
        module.training_loss(_scene_batch(inputs))
    assert seen["lat_maneuver"] is None
    with pytest.raises(ValueError, match="Gaussian output"):
        GripModule(ConstantVelocity(), loss="nll")


# -- registry and checkpoints -------------------------------------------------------------
def test_registry_and_checkpoint_round_trip(tmp_path):
    assert MODELS["vlstm"] is VLSTM and MODELS["cslstm"] is CSLSTM
    assert isinstance(build_model("cslstm", maneuvers=True), CSLSTM)
    inputs = collate([highway([(0, 0), (3.7, 10), (-3.7, -5)])], 3)[:4]
    for net in nets():
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p) * 0.01)
        cfg = net_config(net)
        rebuilt = build_net(cfg)
        assert rebuilt.init_args == net.init_args
        rebuilt.load_state_dict(net.state_dict())
        torch.testing.assert_close(rebuilt.eval()(*inputs), net(*inputs))
        module = GripModule(net, loss="nll", pretrain_epochs=1)
        path = tmp_path / "m.ckpt"
        torch.save({"state_dict": module.state_dict(),
                    "hyper_parameters": dict(module.hparams)}, path)
        loaded = GripModule.from_checkpoint(path)
        assert loaded.hparams.pretrain_epochs == 1
        torch.testing.assert_close(loaded.net.eval()(*inputs), net(*inputs))


def test_bad_constructor_args():
    with pytest.raises(ValueError, match="grid_lanes"):
        CSLSTM(grid_lanes="ids")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="position_scale"):
        VLSTM(position_scale=0)
    with pytest.raises(ValueError, match="future"):
        CSLSTM(future=0)


# -- end to end ---------------------------------------------------------------------------
@pytest.mark.real_data
def test_tiny_fit_on_prepared_ngsim(tmp_path, capsys):
    """``grip fit`` through its entry point in this process (tests/train/test_train_cli.py
    runs a fit as a real subprocess)."""
    if not SUBSET.is_file():
        if os.environ.get("CI"):
            pytest.fail(f"CI: NGSIM subset missing at {SUBSET}")
        pytest.skip(f"NGSIM subset not found at {SUBSET}")
    from grip_lightning.prep import ngsim

    ngsim.prepare([SUBSET], tmp_path / "data", progress=False)
    cfg = yaml.safe_load((ROOT / "configs" / "ngsim_cslstm.yaml").read_text())
    cfg["data"]["data_dir"] = str(tmp_path / "data" / "ngsim")
    cfg["run"].update(dir=str(tmp_path / "runs"), loggers=["csv"])
    cfg["trainer"].update(max_epochs=2, limit_train_batches=2, limit_val_batches=1,
                          accelerator="cpu", enable_progress_bar=False)
    cfg["model"].update(pretrain_epochs=1, plot_scenes=0)  # epoch 0 MSE, epoch 1 NLL
    cfg["model"]["net"]["init_args"].update(CS_SMALL)
    path = tmp_path / "cslstm.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rc, out, err = grip_in_process(["fit", "--config", path, "--run.test_after_fit", "true"],
                                   capsys)
    assert rc == 0, err[-3000:]
    assert "test RMSE (m) at 1 s=" in out and "5 s=" in out
    ckpt = tmp_path / "runs" / "ngsim_cslstm" / "checkpoints" / "last.ckpt"
    module = GripModule.from_checkpoint(ckpt)
    assert isinstance(module.net, CSLSTM) and module.net.future == TF
    assert module.hparams.loss == "nll"
