"""One checkpoint flag across ``grip`` verbs: ``--ckpt`` and ``--ckpt_path`` (and, for one
more release, the old ``--ckpt-path``, with a deprecation line).

The argparse verbs take each into one ``ckpt``; ``grip fit|validate|test`` see each as
LightningCLI's ``--ckpt_path`` (translated in ``cli.main`` before anything else, ``--seeds``
included). Parsing only: nothing is trained. The other renamed flags: tests/cli/.
"""

from __future__ import annotations

import pytest

from grip_lightning.cli import main as cli_main
from grip_lightning.cli.main import CKPT_FLAGS, OLD_CKPT_FLAG, build_parser, lightning_ckpt_args

# every argparse verb with a checkpoint option, with the rest of what it requires
VERBS = [
    ["predict", "--out", "p.txt"],
    ["evaluate"],
    ["plot", "scenes"],
    ["plot", "errors"],
    ["export", "--format", "onnx", "--out", "m.onnx"],
    ["bench", "infer"],
]


@pytest.mark.parametrize("verb", VERBS, ids=lambda v: " ".join(v[:2]))
@pytest.mark.parametrize("flag", [*CKPT_FLAGS, OLD_CKPT_FLAG])
def test_argparse_verbs_take_every_spelling(verb, flag) -> None:
    for args in ([flag, "runs/a"], [f"{flag}=runs/a"]):
        ns = build_parser().parse_args([*verb, *args])
        repeatable = verb[:2] == ["plot", "errors"] or verb[0] in ("predict", "evaluate")
        assert ns.ckpt == (["runs/a"] if repeatable else "runs/a")


def test_spellings_mix_in_a_repeatable_option(capsys) -> None:
    ns = build_parser().parse_args(["plot", "errors", "--ckpt", "a", "--ckpt_path", "b",
                                    "--ckpt-path=c"])
    assert ns.ckpt == ["a", "b", "c"]
    assert capsys.readouterr().err == ("grip: warning: --ckpt-path=c is deprecated, use "
                                       "--ckpt_path=c (removed in the next release)\n")


def test_spellings_stay_exclusive_with_model(capsys) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["predict", "--ckpt_path", "a", "--model",
                                   "constant_velocity", "--out", "p.txt"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_lightning_args_translated(capsys) -> None:
    got = lightning_ckpt_args(["--config", "c.yaml", "--ckpt", "last", "--ckpt=x.ckpt",
                               "--ckpt-path", "y", "--ckpt-path=z", "--ckpt_path", "w",
                               "--ckpt_path=v", "--trainer.max_epochs", "2"])
    assert got == ["--config", "c.yaml", "--ckpt_path", "last", "--ckpt_path=x.ckpt",
                   "--ckpt_path", "y", "--ckpt_path=z", "--ckpt_path", "w", "--ckpt_path=v",
                   "--trainer.max_epochs", "2"]
    err = capsys.readouterr().err.splitlines()  # one line per use of the old spelling
    assert err == ["grip: warning: --ckpt-path is deprecated, use --ckpt_path (removed in the "
                   "next release)"] * 2


def test_lightning_args_leave_look_alikes() -> None:
    """Only the whole flag is renamed: other options and values that merely contain it stay."""
    args = ["--ckpts", "a", "--model.ckpt", "b", "--run.name=--ckpt", "runs/--ckpt/x"]
    assert lightning_ckpt_args(args) == args


@pytest.mark.parametrize("verb", ["fit", "validate", "test"])
def test_main_hands_lightning_the_translated_flag(verb, monkeypatch) -> None:
    from grip_lightning.train import cli as train_cli

    seen = []
    monkeypatch.setattr(train_cli, "run_lightning_cli", seen.append)
    assert cli_main.main([verb, "--config", "c.yaml", "--ckpt", "last"]) == 0
    assert seen == [[verb, "--config", "c.yaml", "--ckpt_path", "last"]]


def test_main_translates_before_seeds(monkeypatch) -> None:
    from grip_lightning.experiments import seeds

    seen = []
    monkeypatch.setattr(seeds, "fit_over_seeds",
                        lambda rest, s, jobs, folds: seen.append((rest, s, jobs, folds)) or 0)
    assert cli_main.main(["fit", "--config", "c.yaml", "--seeds", "0,1",
                          "--ckpt=last"]) == 0
    assert seen == [(["--config", "c.yaml", "--ckpt_path=last"], [0, 1], 1, 0)]
