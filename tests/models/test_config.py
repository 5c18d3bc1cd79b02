"""Each net's settings: one frozen dataclass, the net's flat signature derived from it, the
same keys in checkpoints and on the command line, every bad value refused by the config."""

from __future__ import annotations

import dataclasses
import inspect

import pytest
import torch
from jsonargparse import ArgumentParser
from torch import nn

from grip_lightning.models import (
    CSLSTM,
    MODELS,
    VLSTM,
    AuthorsGRIP,
    ConstantVelocity,
    GripPP,
    GripPPConfig,
    build_net,
    net_config,
)

NETS = [GripPP, ConstantVelocity, VLSTM, CSLSTM, AuthorsGRIP]


@pytest.mark.parametrize("cls", NETS, ids=lambda c: c.__name__)
def test_signature_and_docstring_are_the_configs_fields(cls) -> None:
    cfg = cls.Config
    fields = dataclasses.fields(cfg)
    params = [p for p in inspect.signature(cls.__init__).parameters.values()
              if p.name != "self"]
    assert [(p.name, p.default) for p in params] == [(f.name, f.default) for f in fields]
    assert all(p.kind is p.KEYWORD_ONLY for p in params)
    for f in fields:  # every field documented, and the docstring carries it
        assert f.metadata["help"], f.name
        assert f"    {f.name}: {f.metadata['help']}" in cls.__doc__
    assert set(MODELS.values()) >= {cls}


@pytest.mark.parametrize("cls", NETS, ids=lambda c: c.__name__)
def test_config_object_keywords_and_both_build_the_same_net(cls) -> None:
    cfg = cls.Config
    key = next(f.name for f in dataclasses.fields(cfg) if f.name == "future")
    changed = {key: 4}
    a = cls(**changed)
    b = cls(cfg(**changed))
    c = cls(cfg(), **changed)
    assert a.config == b.config == c.config == cfg(**changed)
    assert a.init_args == dataclasses.asdict(a.config)
    assert a.init_args[key] == 4
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.config.future = 5  # type: ignore[misc]


def test_unknown_or_bad_settings_are_one_line_value_errors() -> None:
    with pytest.raises(ValueError, match=r"^GripPPConfig has no setting 'rr' \(did you mean r\?\)"):
        GripPP(rr=3)
    for kw, named in (({"rnn": "tcn"}, "rnn must be 'gru' or 'lstm'"),
                      ({"r": 0}, "r must be an integer >= 1"),
                      ({"r": True}, "r must be an integer >= 1"),
                      ({"dropout": 1.5}, "dropout must be in [0, 1]"),
                      ({"position_scale": float("nan")}, "position_scale must be > 0"),
                      ({"eval_rotations": 0}, "eval_rotations must be an integer >= 1"),
                      ({"graph_init": "random"}, "graph_init must be 'zeros' or 'ones'")):
        with pytest.raises(ValueError, match=named.replace("[", r"\[").replace("]", r"\]")):
            GripPPConfig(**kw)
    with pytest.raises(ValueError, match="expected a GripPPConfig"):
        GripPP(VLSTM.Config())


def test_checkpoint_round_trip_keeps_every_setting() -> None:
    net = GripPP(r=4, hidden_channels=8, num_blocks=1, eval_rotations=2, agent_types=5)
    plain = net_config(net)
    assert plain["init_args"] == net.config.as_dict()
    again = build_net(plain)
    assert again.config == net.config
    assert [p.shape for p in again.parameters()] == [p.shape for p in net.parameters()]


def test_lightningcli_parser_takes_the_flat_keys_and_checks_their_types() -> None:
    parser = ArgumentParser(exit_on_error=False)
    parser.add_argument("--net", type=nn.Module)
    got = parser.parse_args(["--net", "grip_lightning.models.GripPP", "--net.r", "7",
                             "--net.rnn", "lstm"])
    init = parser.instantiate(got).net
    assert isinstance(init, GripPP) and init.config.r == 7 and init.config.rnn == "lstm"
    with pytest.raises(Exception, match="rnn"):
        parser.parse_args(["--net", "grip_lightning.models.GripPP", "--net.rnn", "tcn"])


def test_same_weights_from_a_seed_whatever_the_spelling() -> None:
    torch.manual_seed(0)
    a = GripPP(r=3, hidden_channels=8, num_blocks=1)
    torch.manual_seed(0)
    b = GripPP(GripPPConfig(r=3, hidden_channels=8, num_blocks=1))
    for (na, pa), (nb, pb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert na == nb and torch.equal(pa, pb)
