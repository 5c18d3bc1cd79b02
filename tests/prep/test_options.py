"""The prepare options have one home, their dataclass: the ``grip prepare`` flags are derived
from its fields (``cli.options``), and its ``__post_init__`` refuses bad values."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys

import pytest

from grip_lightning.cli.main import build_parser
from grip_lightning.cli.options import flag_of, options_from_args
from grip_lightning.prep import PrepareError, apolloscape, ngsim, table
from grip_lightning.prep.options import NGSIM_DT_SECONDS

TABLE_REQUIRED = ["--name", "w", "--frame", "0", "--agent", "1", "--x", "2", "--y", "3",
                  "--units", "m", "--dt", "0.4", "--history", "8", "--future", "12"]
VERBS = {
    "apolloscape": (apolloscape.Options, []),
    "ngsim": (ngsim.Options, ["--raw", "a.txt"]),
    "table": (table.Options, ["--raw", "a.txt", *TABLE_REQUIRED]),
}


@pytest.mark.parametrize("verb", list(VERBS))
def test_every_field_is_a_flag_with_its_default_and_help(verb) -> None:
    cls, required = VERBS[verb]
    parser = build_parser()
    args = parser.parse_args(["prepare", verb, *required])
    sub = parser._subparsers._group_actions[0].choices["prepare"]  # type: ignore[union-attr]
    flags = {a.dest: a for a in sub._subparsers._group_actions[0].choices[verb]._actions}
    for f in dataclasses.fields(cls):
        action = flags[f.name]
        assert action.option_strings == [flag_of(f.name)]
        want = f.metadata["help"]  # a sibling's flag named in it: in the CLI's spelling
        for g in dataclasses.fields(cls):
            want = want.replace(f"--{g.name.replace('_', '-')}", flag_of(g.name))
        assert action.help == want
        assert action.required is (f.default is dataclasses.MISSING)
        if f.default is not dataclasses.MISSING:
            assert getattr(args, f.name) == f.default
    if verb != "table":  # all defaults: the handler builds the default options
        assert options_from_args(cls, args) == cls()


def test_table_flags_are_typed_from_the_fields() -> None:
    args = build_parser().parse_args(["prepare", "table", "--raw", "a.txt", *TABLE_REQUIRED,
                                      "--frame_step", "10", "--resample_dt", "0.5",
                                      "--split", "leave-one-out", "--test_source", "s"])
    opts = options_from_args(table.Options, args)
    assert (opts.frame, opts.dt, opts.history, opts.frame_step, opts.resample_dt) == (
        "0", 0.4, 8, 10, 0.5)
    assert opts.type is None and opts.default_type == 1 and opts.split == "leave-one-out"


@pytest.mark.parametrize(("argv", "expected"), [
    (["prepare", "table", "--raw", "a", *TABLE_REQUIRED, "--split", "random"],
     "argument --split: invalid choice: 'random'"),
    (["prepare", "table", "--raw", "a", *TABLE_REQUIRED[:-2]], "--future"),
    (["prepare", "ngsim", "--raw", "a", "--units", "yd"], "argument --units: invalid choice"),
    (["prepare", "apolloscape", "--seed", "-1"],
     "argument --seed: expected an integer >= 0, got '-1'"),
    (["prepare", "apolloscape", "--stride", "x"], "argument --stride: invalid int value"),
])
def test_flag_types_and_choices_refuse_while_parsing(argv, expected, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    assert e.value.code == 2 and expected in capsys.readouterr().err


@pytest.mark.parametrize(("make", "expected"), [
    (lambda: apolloscape.Options(stride=0), "--stride must be >= 1, got 0"),
    (lambda: apolloscape.Options(seed=-1), "--seed must be >= 0, got -1"),
    (lambda: apolloscape.Options(split="nope"), "--split must be by-file or grip"),
    (lambda: ngsim.Options(stride_s=0.3), "--stride_s must be a positive multiple of 0.2 s"),
    (lambda: ngsim.Options(units="yd"), "--units must be ft or m, got 'yd'"),
    (lambda: table.Options(name="w", frame="f", agent="a", x="x", y="y", units="m", dt=0.1,
                           history=1, future=1, val_frac=0.5, test_frac=0.5),
     "--val_frac + --test_frac must be < 1"),
])
def test_bad_values_are_refused_when_the_options_are_built(make, expected) -> None:
    with pytest.raises(PrepareError, match=re.escape(expected)):
        make()


def test_the_ngsim_step_is_the_readers() -> None:
    assert NGSIM_DT_SECONDS == ngsim.DT_SECONDS
    assert ngsim.Options(stride_s=5.0).stride_steps == 25


def test_building_the_parser_imports_no_polars() -> None:
    """The options live apart from their readers so that every ``grip`` verb starts fast."""
    code = ("import sys\nfrom grip_lightning.cli.main import build_parser\nbuild_parser()\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('polars', 'pyarrow', 'torch')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]", out
