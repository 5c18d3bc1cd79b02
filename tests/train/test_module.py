"""GripModule: losses against direct computations, NaN guard, weights-only checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from grip_lightning.data import SceneCollator, load_split
from grip_lightning.models import ConstantVelocity, GripPP, build_net, net_config
from grip_lightning.train.module import (
    GripModule,
    NonFiniteLossError,
    masked_distance,
    masked_velocity_l1,
)


@pytest.fixture(scope="module")
def batch(synthetic_scenes):
    """The 15 synthetic val scenes: 1 to > 60 agents, every type, agents seen only in the
    future (unscored) and agents leaving before the future ends (predictions the loss skips)."""
    arrays = load_split(synthetic_scenes, "val")
    return SceneCollator(arrays)(list(range(arrays.num_scenes)))


def test_masked_distance_matches_numpy(batch):
    rng = np.random.default_rng(0)
    pred = batch.fut_pos + torch.from_numpy(rng.normal(size=batch.fut_pos.shape)).float()
    mask = batch.fut_valid & batch.scored[:, :, None]
    got = float(masked_distance(pred, batch.fut_pos, mask))
    errs = []
    p, t, m = pred.numpy(), batch.fut_pos.numpy(), mask.numpy()
    for b, n, s in zip(*np.nonzero(m), strict=True):
        errs.append(np.hypot(*(p[b, n, s] - t[b, n, s])))
    assert got == pytest.approx(np.mean(errs), rel=1e-5)


def test_velocity_l1_matches_numpy(batch):
    rng = np.random.default_rng(1)
    pred = batch.fut_pos + torch.from_numpy(rng.normal(size=batch.fut_pos.shape)).float()
    mask = batch.fut_valid & batch.scored[:, :, None]
    got = float(masked_velocity_l1(pred, batch, mask))
    h = batch.history
    pos, val = batch.pos.numpy(), batch.valid.numpy()
    p, m = pred.numpy(), mask.numpy()
    terms = []
    for b in range(pos.shape[0]):
        for n in range(pos.shape[1]):
            for s in range(batch.future):
                prev_ok = val[b, n, h - 1 + s]
                if not (m[b, n, s] and prev_ok):
                    continue
                prev_p = pos[b, n, h - 1] if s == 0 else p[b, n, s - 1]
                dv_pred = p[b, n, s] - prev_p
                dv_true = pos[b, n, h + s] - pos[b, n, h + s - 1]
                terms.append(np.abs(dv_pred - dv_true).sum())
    assert got == pytest.approx(np.mean(terms), rel=1e-5)


def test_nonfinite_loss_stops_with_message(batch):
    module = GripModule(GripPP(hidden_channels=8, r=2, num_seq2seq=1))
    broken = batch.to("cpu")
    broken.pos = broken.pos.clone()
    broken.pos[0, 0, :] = float("nan")
    broken.valid = broken.valid.clone()
    with pytest.raises(NonFiniteLossError, match="non-finite training loss"):
        module.training_step(broken, 0)


def test_net_config_roundtrip():
    net = GripPP(num_blocks=2, r=4, rnn="lstm", trainable_graph=False, hidden_channels=16)
    rebuilt = build_net(net_config(net))
    assert net_config(rebuilt) == net_config(net)
    assert sum(p.numel() for p in rebuilt.parameters()) == sum(
        p.numel() for p in net.parameters()
    )
    cv = build_net(net_config(ConstantVelocity(future=4)))
    assert isinstance(cv, ConstantVelocity) and cv.future == 4


@pytest.mark.parametrize("path", ["subprocess.run", "os.getcwd", "builtins.dict",
                                  "no_such_module.Net", "torch.nn.NoSuchLayer", "",
                                  "torch.nn.Linear", "antigravity.Net", None, 3])
def test_build_net_calls_only_module_classes(path):
    """A checkpoint names the class to rebuild: anything but one of grip's nets is refused
    before it is called (``subprocess.run`` with init_args would run a command) and before
    its module is imported (``antigravity`` opens a browser on import)."""
    import sys

    sys.modules.pop("antigravity", None)
    with pytest.raises(ValueError, match="is not one of grip's nets"):
        build_net({"class_path": path, "init_args": {"args": ["true"]}})
    assert "antigravity" not in sys.modules


def test_checkpoint_loads_weights_only(tmp_path, batch):
    module = GripModule(GripPP(hidden_channels=8, r=2, num_seq2seq=2), lr=3e-4)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    path = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    loaded = GripModule.from_checkpoint(path)
    assert loaded.hparams.lr == 3e-4
    module.eval()
    loaded.eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded(batch), module(batch))


def test_constant_velocity_trains_as_noop(batch):
    module = GripModule(ConstantVelocity())
    assert module.configure_optimizers() is None
    assert module.training_step(batch, 0) is None


def test_train_all_splits_views_and_loss(batch):
    module = GripModule(GripPP(hidden_channels=8, r=2, num_seq2seq=1), train_all_splits=True)
    views = module.split_views(batch)
    assert [v.history for v in views] == list(range(2, 12))
    for v in views:
        assert v.pos.shape[2] == v.history + batch.future
        # the scored set and the graph follow the new last observed step
        assert torch.equal(v.scored, v.valid[:, :, v.history - 1] & batch.agent_mask)
        assert v.adjacency.shape == batch.adjacency.shape
        # steps past the window are padding, never ground truth
        assert not v.valid[:, :, 12:].any()
    # at the native split point the view is the batch itself (same graph, same scored set)
    native = views[batch.history - 2]
    torch.testing.assert_close(native.adjacency, batch.adjacency)
    assert torch.equal(native.scored, batch.scored)
    torch.manual_seed(0)
    all_splits = module.training_step(batch, 0)
    module.hparams.train_all_splits = False
    torch.manual_seed(0)
    single = module.training_step(batch, 0)
    assert torch.isfinite(all_splits) and not torch.isclose(all_splits, single)


def test_wsade_loss_equals_metric_on_the_batch(batch):
    """The wsade loss is the official WSADE of the batch (every class present here)."""
    from grip_lightning.eval.metrics import ApolloMetrics

    rng = np.random.default_rng(2)
    pred = batch.fut_pos + torch.from_numpy(rng.normal(size=batch.fut_pos.shape)).float()
    module = GripModule(ConstantVelocity(), loss="wsade")
    m = ApolloMetrics()
    m.update_from_batch(pred, batch)
    ref = m.compute()
    present = [ref[f"ade_{c}"] for c in ("vehicle", "pedestrian", "bicycle")]
    assert all(torch.isfinite(v) for v in present)
    assert float(module.compute_loss(pred, batch)) == pytest.approx(float(ref["wsade"]), rel=1e-5)


@pytest.mark.parametrize("loss", ["distance", "wsade", "velocity_l1"])
def test_training_loss_decodes_only_what_the_loss_reads(batch, loss):
    """``loss_horizon`` is, per agent, the last future step with weight in the loss; training
    on those predictions alone gives the same loss and gradients as predicting everything."""
    from grip_lightning.eval.metrics import agent_class

    module = GripModule(GripPP(hidden_channels=8, r=2, num_seq2seq=2, dropout=0.0), loss=loss)
    horizon = module.loss_horizon(batch)
    mask = (batch.fut_valid & batch.scored[:, :, None]).numpy()
    weighted = (agent_class(batch.agent_type) >= 0).numpy() if loss == "wsade" else True
    expected = np.zeros(mask.shape[:2], dtype=np.int64)
    for b, a in zip(*np.nonzero(mask.any(-1) & weighted), strict=True):
        expected[b, a] = np.nonzero(mask[b, a])[0].max() + 1
    np.testing.assert_array_equal(horizon.numpy(), expected)
    decoded = (batch.scored & batch.agent_mask).sum()
    assert (horizon > 0).sum() < decoded and (horizon % batch.future > 0).any()  # some to skip
    results = []
    for fast in (False, True):
        module.zero_grad()
        value = module.training_loss(batch) if fast else module.compute_loss(module(batch), batch)
        value.backward()
        results.append((value.detach(), [p.grad.clone() for p in module.parameters()]))
    (l0, g0), (l1, g1) = results
    torch.testing.assert_close(l1, l0)
    a, b = torch.cat([g.flatten() for g in g0]), torch.cat([g.flatten() for g in g1])
    # float32 sums over fewer rows: rounding only (biases before BatchNorm have ~0 gradient)
    torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5 * float(a.abs().max()))


def test_a_net_without_need_trains_on_every_prediction(batch):
    """Any net with the 4-argument forward can be trained: it is simply not told which
    predictions the loss reads."""

    class Plain(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.inner = GripPP(hidden_channels=8, r=2, num_seq2seq=1, dropout=0.0)

        def forward(self, hist_pos, hist_valid, adjacency, agent_mask):  # noqa: ANN001, ANN201
            return self.inner(hist_pos, hist_valid, adjacency, agent_mask)

    module = GripModule(Plain())
    loss = module.training_loss(batch)
    assert torch.isfinite(loss)
    torch.testing.assert_close(loss, module.compute_loss(module(batch), batch))


def test_a_class_without_ground_truth_is_not_logged(batch):
    """Vehicles only (as NGSIM): no ade/fde_pedestrian or _bicycle key, never a nan; the
    headline and the vehicle figures stay."""
    import dataclasses
    import math

    vehicles = dataclasses.replace(batch, agent_type=torch.where(
        batch.agent_type > 0, torch.ones_like(batch.agent_type), batch.agent_type))
    module = GripModule(net=ConstantVelocity(future=vehicles.future))
    module.validation_step(vehicles, 0)
    logged = module._log_epoch("val")
    assert {"val/wsade", "val/ade_vehicle", "val/fde_vehicle"} <= set(logged)
    assert not any(c in k for k in logged for c in ("pedestrian", "bicycle"))
    assert all(math.isfinite(v) for v in logged.values())
