"""Ensembles (``--ckpt`` given more than once): the members' forecasts averaged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from conftest import grip_in_process
from test_bad_inputs import save_ckpt

from grip_lightning.data.contract import load_split
from grip_lightning.deploy.ensemble import EnsembleNet, ensemble
from grip_lightning.deploy.errors import ModelError
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.eval.evaluate import evaluate_predictor
from grip_lightning.models import GripPP


def _net(seed: int, **kw) -> GripPP:
    torch.manual_seed(seed)
    net = GripPP(hidden_channels=8, r=2, num_seq2seq=1, num_blocks=1, **kw)
    with torch.no_grad():  # BatchNorm statistics away from the identity, so members differ
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d | torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    return net.eval()


@pytest.fixture(scope="module")
def members(tmp_path_factory) -> list[Path]:
    folder = tmp_path_factory.mktemp("members")
    return [save_ckpt(folder / "a.ckpt", _net(0)), save_ckpt(folder / "b.ckpt", _net(1)),
            save_ckpt(folder / "typed.ckpt", _net(2, agent_types=5))]


def test_ensemble_net_is_the_mean_and_routes_extra_inputs(synthetic_scenes: Path) -> None:
    arrays = load_split(synthetic_scenes, "val").with_history_only()
    plain, typed = _net(0), _net(2, agent_types=5)
    p = Predictor(plain)
    batch = p.collator(arrays)(np.arange(4))
    args = (batch.hist_pos, batch.hist_valid, batch.adjacency, batch.agent_mask)
    types = batch.net_inputs(typed.extra_inputs)
    with torch.inference_mode():
        want = (plain(*args) + typed(*args, **types)) / 2
        both = EnsembleNet([plain, typed])
        assert both.extra_inputs == typed.extra_inputs
        got = both(*args, **types)
    torch.testing.assert_close(got, want)
    assert not torch.allclose(got, plain(*args))
    both.eval_rotations = 3
    assert plain.eval_rotations == typed.eval_rotations == both.eval_rotations == 3
    with pytest.raises(ValueError, match="two or more"):
        EnsembleNet([plain])


def test_ensemble_refuses_members_of_other_graphs_or_horizons(tmp_path: Path) -> None:
    a = Predictor.from_checkpoint(save_ckpt(tmp_path / "a.ckpt", _net(0)))
    other = Predictor.from_checkpoint(save_ckpt(tmp_path / "o.ckpt", _net(1), {"d_close": 5.0}))
    with pytest.raises(ModelError, match="d_close 12.0 vs 5.0"):
        ensemble([a, other])
    longer = Predictor.from_checkpoint(save_ckpt(tmp_path / "f.ckpt", _net(1, future=8),))
    with pytest.raises(ModelError, match="future 8 vs 6"):
        ensemble([a, longer])


def test_evaluate_and_predict_with_several_ckpts(members: list[Path], synthetic_scenes: Path,
                                                 tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    arrays = load_split(synthetic_scenes, "test")
    loaded = [Predictor.from_checkpoint(m) for m in members]
    base = ["--data", synthetic_scenes, "--split", "test"]
    # predict: every row's position the members' mean (an independent average of their rows)
    rc, out, err = grip_in_process(["predict", *(x for m in members for x in ("--ckpt", m)),
                                    *base, "--out", tmp_path / "e.parquet"], capsys)
    assert rc == 0, err
    got = pl.read_parquet(tmp_path / "e.parquet")
    rows = [p.predict_split(arrays) for p in loaded]
    for c in ("x", "y"):
        mean = sum(r[c].to_numpy() for r in rows) / len(rows)
        np.testing.assert_allclose(got[c].to_numpy(), mean, atol=1e-4)
    assert not np.allclose(got["x"].to_numpy(), rows[0]["x"].to_numpy(), atol=1e-3)
    # evaluate: the ensemble's score, not a member's
    rc, out, err = grip_in_process(["evaluate", "--ckpt", members[0], "--ckpt", members[1],
                                    *base], capsys)
    assert rc == 0, err
    want = evaluate_predictor(ensemble(loaded[:2]), arrays).metrics["wsade"]
    assert f"WSADE={want:.4f}" in out
    alone = evaluate_predictor(loaded[0], arrays).metrics["wsade"]
    assert f"{alone:.4f}" != f"{want:.4f}"


def test_several_ckpts_of_other_graphs_are_one_error_line(
        tmp_path: Path, members: list[Path], synthetic_scenes: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    other = save_ckpt(tmp_path / "o.ckpt", _net(1), {"d_close": 5.0})
    rc, out, err = grip_in_process(["evaluate", "--ckpt", members[0], "--ckpt", other,
                                    "--data", synthetic_scenes, "--split", "test"], capsys)
    assert rc == 2 and err.startswith("grip: error: ") and len(err.strip().splitlines()) == 1
    assert "o.ckpt" in err and "d_close" in err


def test_eval_mirror_flag(members: list[Path], synthetic_scenes: Path,
                          capsys: pytest.CaptureFixture[str]) -> None:
    """``--eval_mirror true`` scores the mirror-averaged forecast (of one model or all members
    of an ensemble); a baseline has none to switch."""
    base = ["--data", synthetic_scenes, "--split", "test"]
    arrays = load_split(synthetic_scenes, "test")
    for ckpts in (members[:1], members[:2]):
        flags = [x for m in ckpts for x in ("--ckpt", m)]
        loaded = [Predictor.from_checkpoint(m) for m in ckpts]
        p = loaded[0] if len(loaded) == 1 else ensemble(loaded)
        p.net.eval_mirror = True
        want = evaluate_predictor(p, arrays).metrics["wsade"]
        rc, out, err = grip_in_process(["evaluate", *flags, *base, "--eval_mirror", "true"], capsys)
        assert rc == 0, err
        assert f"WSADE={want:.4f}" in out
        rc, off, err = grip_in_process(["evaluate", *flags, *base, "--eval_mirror", "false"],
                                       capsys)
        assert off.splitlines()[0] != out.splitlines()[0]
    rc, out, err = grip_in_process(["evaluate", "--model", "constant_velocity", *base,
                                    "--eval_mirror", "true"], capsys)
    assert rc == 2 and "eval_mirror" in err
    rc, out, err = grip_in_process(["evaluate", "--ckpt", members[0], "--model",
                                    "constant_velocity", *base], capsys)
    assert rc == 2 and "not both" in err  # never the baseline's score alone
