"""One CLI dialect (``cli.dialect``): the argparse verbs spell flags and values as
LightningCLI does, and the old spellings still work, for one release, with one line each.

Table-driven from the parser itself: every flag of every verb, so a new kebab-case flag (or
one that loses its old spelling) fails here without anyone listing it. Parsing only.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Iterator

import pytest

from grip_lightning.cli import dialect
from grip_lightning.cli.main import build_parser, main
from grip_lightning.util.device import PRECISION_CHOICES

PARSER = build_parser()


def _parsers(p: argparse.ArgumentParser, path: tuple[str, ...] = ()
             ) -> Iterator[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    yield path, p
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                if sub.add_help:  # fit / validate / test: listed only, LightningCLI parses them
                    yield from _parsers(sub, (*path, name))


PARSERS = dict(_parsers(PARSER))
#: the verbs that take arguments (leaves: no subcommand below them)
LEAVES = {path: p for path, p in PARSERS.items()
          if path and p._subparsers is None}


def _sample(a: argparse.Action) -> list[str]:
    """A value ``a`` takes (as the command line spells it)."""
    if a.nargs == 0:
        return []
    if a.choices:
        return [str(next(iter(a.choices)))]
    return ["true" if a.type is dialect.boolean else "2"]


def _required(p: argparse.ArgumentParser) -> list[str]:
    """What ``p`` cannot parse without: its positionals, required options, one option of
    each required group; built from the parser, as the flags under test are."""
    out: list[str] = []
    for a in p._actions:
        if not a.option_strings and a.nargs not in ("?", "*", argparse.REMAINDER):
            out += _sample(a)
    for a in p._actions:
        if a.option_strings and a.required:
            out += [a.option_strings[0], *_sample(a)]
    for g in p._mutually_exclusive_groups:
        if g.required:
            a = g._group_actions[0]
            out += [a.option_strings[0], *_sample(a)]
    return out


def _renamed() -> list[tuple[tuple[str, ...], str, argparse.Action]]:
    """(verb, new flag, action) of every flag that has an old kebab-case spelling."""
    return [(path, o, a) for path, p in LEAVES.items() for a in p._actions
            for o in a.option_strings if "_" in o]


def _old(flag: str) -> str:
    return "--" + flag[2:].replace("_", "-")


def _warning(old: str, new: str) -> str:
    return f"grip: warning: {old} is deprecated, use {new} (removed in the next release)\n"


def _parse(argv: list[str]) -> dict:
    return vars(PARSER.parse_args(argv))


def test_the_table_sees_every_verb() -> None:
    """The walk finds the verbs (so the tests below are not vacuous)."""
    assert {("predict",), ("prepare", "table"), ("plot", "errors"), ("sweep",),
            ("dashboard",)} <= set(LEAVES)
    assert len(_renamed()) >= 30


@pytest.mark.parametrize("path", list(PARSERS), ids=lambda p: " ".join(p) or "grip")
def test_no_kebab_case_flag_is_left(path) -> None:
    """Every flag of every argparse verb is snake_case, as LightningCLI's keys."""
    for a in PARSERS[path]._actions:
        for o in a.option_strings:
            assert o == "--help" or re.fullmatch(r"-h|--[a-z0-9]+(_[a-z0-9]+)*", o), (path, o)


@pytest.mark.parametrize(("path", "flag", "action"), _renamed(),
                         ids=lambda x: x if isinstance(x, str) else " ".join(x)
                         if isinstance(x, tuple) else "")
@pytest.mark.parametrize("form", ["apart", "joined"])
def test_the_old_flag_parses_as_the_new_with_one_line(path, flag, action, form, capsys) -> None:
    base = [*path, *_required(LEAVES[path])]
    value = _sample(action)

    def spelt(f: str) -> list[str]:
        return [f"{f}={value[0]}"] if form == "joined" and value else [f, *value]

    new = _parse([*base, *spelt(flag)])
    assert capsys.readouterr().err == ""
    old = _parse([*base, *spelt(_old(flag))])
    shown_old, shown_new = (" ".join(spelt(f)) if form == "joined" else f
                            for f in (_old(flag), flag))
    assert capsys.readouterr().err == _warning(shown_old, shown_new)
    assert old == new


@pytest.mark.parametrize("path", list(LEAVES), ids=" ".join)
def test_old_value_words_parse_as_the_new_with_one_line(path, capsys) -> None:
    """``--precision bf16`` = ``--precision bf16-mixed``, ``--eval_mirror on`` = ``true``;
    an old flag with an old value is still one line for the one use."""
    p = LEAVES[path]
    flags = {o for a in p._actions for o in a.option_strings}
    base = [*path, *_required(p)]
    for flag in sorted(flags & set(dialect.OLD_VALUES)):
        for old_word, new_word in dialect.OLD_VALUES[flag].items():
            new = _parse([*base, flag, new_word])
            assert capsys.readouterr().err == ""
            for argv, shown, instead in (
                ([flag, old_word], f"{flag} {old_word}", f"{flag} {new_word}"),
                ([f"{flag}={old_word}"], f"{flag}={old_word}", f"{flag}={new_word}"),
                ([_old(flag), old_word], f"{_old(flag)} {old_word}", f"{flag} {new_word}"),
            ):
                assert _parse([*base, *argv]) == new, argv
                assert capsys.readouterr().err == _warning(shown, instead)


def test_the_value_words_are_lightnings() -> None:
    assert list(dialect.PRECISIONS) == ["32-true", "bf16-mixed", "16-mixed"]
    assert tuple(dialect.PRECISIONS.values()) == PRECISION_CHOICES
    assert {dialect.precision(w) for w in dialect.PRECISIONS} == set(PRECISION_CHOICES)
    ns = _parse(["predict", "--model", "constant_velocity", "--out", "p.txt"])
    assert ns["precision"] == "32-true" and dialect.precision(ns["precision"]) == "32"
    assert ns["eval_mirror"] is None
    for word, value in (("true", True), ("false", False), ("True", True)):
        got = _parse(["predict", "--model", "constant_velocity", "--out", "p.txt",
                      "--eval_mirror", word])
        assert got["eval_mirror"] is value


@pytest.mark.parametrize("path", list(PARSERS), ids=lambda p: " ".join(p) or "grip")
def test_help_shows_only_the_new_spellings(path) -> None:
    p = PARSERS[path]
    text = p.format_help()
    for a in p._actions:
        for o in a.option_strings:
            if "_" in o:
                assert o in text
                assert not re.search(rf"{re.escape(_old(o))}(?![\w-])", text), (path, o)
    # no old spelling of any flag at all, this verb's or another's (a help text naming one)
    assert not re.findall(r"--[a-z0-9]+-[a-z]", text), path
    for old_words in dialect.OLD_VALUES.values():
        for old in old_words:
            assert not re.search(rf"[{{,]{re.escape(old)}[}},]", text), (path, old)


@pytest.mark.parametrize(("argv", "gives"), [
    (["--force", "true"], True), (["--force=true"], True), (["--force"], True),
    (["--force", "false"], False), (["--force=False"], False), ([], False),
])
def test_a_switch_takes_lightnings_booleans(argv, gives, capsys) -> None:
    ns = _parse(["prepare", "apolloscape", *argv])
    assert ns["force"] is gives and ns["quiet"] is False
    assert capsys.readouterr().err == ""


def test_a_switch_before_a_positional_leaves_it(capsys) -> None:
    """Only ``true|false`` after a switch is its value: a sweep file stays the positional."""
    ns = _parse(["sweep", "--report", "sweeps/a.yaml"])
    assert ns["report"] is True and ns["sweep"] == "sweeps/a.yaml"


def test_abbreviations_in_either_spelling(capsys) -> None:
    base = ["predict", "--model", "constant_velocity", "--out", "p.txt"]
    new = _parse([*base, "--eval_rotations", "3", "--precision", "16-mixed"])
    assert _parse([*base, "--eval_rot", "3", "--prec", "16-mixed"]) == new
    assert capsys.readouterr().err == ""
    assert _parse([*base, "--eval-rot", "3", "--prec", "16"]) == new
    assert capsys.readouterr().err == (_warning("--eval-rot", "--eval_rotations")
                                       + _warning("--prec 16", "--precision 16-mixed"))


def test_nothing_after_a_double_dash_is_rewritten(capsys) -> None:
    """``grip ablation -- FIT_ARGS``: grip fit's options, handed on as they are."""
    ns = _parse(["ablation", "--rows", "b01", "--", "--batch-size", "3", "--precision", "16"])
    assert ns["fit_args"] == ["--", "--batch-size", "3", "--precision", "16"]
    assert capsys.readouterr().err == ""


def _grip(argv: list[str], capsys) -> tuple[int, str]:
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = int(e.code)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize(("argv", "says"), [
    (["predict", "--model", "constant_velocity", "--out", "p.txt", "--batch-szie", "3"],
     "unrecognized arguments: --batch-szie 3"),
    (["predict", "--model", "constant_velocity", "--out", "p.txt", "--eval_mirror", "on2"],
     "argument --eval_mirror: expected true or false, got 'on2'"),
    (["predict", "--model", "constant_velocity", "--out", "p.txt", "--precision", "64"],
     "argument --precision: invalid choice: '64'"),
    (["prepare", "apolloscape", "--force=maybe"], "argument --force: ignored explicit argument"),
])
def test_errors_stay_one_line(argv, says, capsys) -> None:
    rc, err = _grip(argv, capsys)
    assert rc == 2 and err.startswith("grip: error: ") and err.count("\n") == 1, err
    assert says in err


def test_an_old_flag_with_a_bad_value_is_the_warning_then_the_error(capsys) -> None:
    rc, err = _grip(["predict", "--model", "constant_velocity", "--out", "p.txt",
                     "--batch-size", "0"], capsys)
    lines = err.splitlines()
    assert rc == 2 and len(lines) == 2
    assert lines[0] == _warning("--batch-size", "--batch_size").strip()
    assert lines[1].startswith("grip: error: predict: argument --batch_size: expected an "
                               "integer >= 1, got '0'")


def test_lightnings_did_you_mean_stays(capsys) -> None:
    """``grip fit``'s own errors are LightningCLI's parser's, untouched: one line, the
    closest key."""
    rc, err = _grip(["fit", "--trainer.max_epoks", "2"], capsys)
    assert rc == 2 and err.count("\n") == 1 and "did you mean --trainer.max_epochs?" in err


MAKE_TARGETS = ["prepare", "submit", "sweep", "sweep-report", "ablation", "dashboard", "bench",
                "gpu-check"]


@pytest.mark.parametrize("target", MAKE_TARGETS)
def test_make_targets_speak_the_new_dialect(target, capsys) -> None:
    """Each ``grip`` line a make target runs (``make -n``: printed, not run) parses, and
    without a deprecation line."""
    import shlex
    import shutil
    import subprocess
    from pathlib import Path

    if shutil.which("make") is None:
        pytest.skip("no make here")
    repo = Path(__file__).resolve().parents[2]
    recipe = subprocess.run(["make", "-n", target], cwd=repo, capture_output=True, text=True,
                            check=True).stdout.replace("\\\n", " ")
    lines = [shlex.split(line)[1:] for line in recipe.splitlines()
             if re.match(r"\S*grip ", line)]
    verbs = [argv for argv in lines if argv[0] not in ("fit", "validate", "test")]
    assert verbs, recipe
    for argv in verbs:
        PARSER.parse_args(argv)
        assert capsys.readouterr().err == "", argv
