"""One dialect for the whole ``grip`` command: LightningCLI's.

``grip fit|validate|test`` are LightningCLI (``--trainer.max_epochs``, ``--run.overwrite
true``, ``--trainer.precision bf16-mixed``); the argparse verbs spell their flags and value
words the same way: snake_case flags (``--batch_size``, ``--n_trials``, ``--val_frac``),
booleans ``true|false`` (``--eval_mirror true``; a switch such as ``--force`` also takes
``--force true|false``), precisions as Lightning's (``32-true``, ``bf16-mixed``,
``16-mixed``).

The spellings of the release before (kebab-case flags, ``on|off``, precision ``32|bf16|16``)
are still taken, for one release: :func:`normalise` rewrites each use into the new spelling
before argparse sees it and prints one line for it on stderr (:func:`warn`). They are in no
parser, so ``--help`` and argparse's own errors name only the new spellings. ``_Parser`` in
``cli.main`` runs it over the arguments each (sub)parser is handed, so every verb gets it and
a new flag needs nothing here; a renamed value word goes into :data:`OLD_VALUES`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from typing import Any

#: when the old spellings go
REMOVED_IN = "the next release"

#: Lightning's precision words -> the ``Predictor.precision`` each means
#: (``util.device.PRECISION_CHOICES``)
PRECISIONS = {"32-true": "32", "bf16-mixed": "bf16", "16-mixed": "16"}
#: LightningCLI's booleans
BOOLEANS = {"true": True, "false": False}

#: option -> {old value word: new}; an option of any verb with that flag
OLD_VALUES: dict[str, dict[str, str]] = {
    "--precision": {old: new for new, old in PRECISIONS.items()},
    "--eval_mirror": {"on": "true", "off": "false"},
}


def warn(old: str, new: str) -> None:
    """The one line a use of an old spelling prints."""
    print(f"grip: warning: {old} is deprecated, use {new} (removed in {REMOVED_IN})",
          file=sys.stderr, flush=True)


def boolean(text: str) -> bool:
    """An argparse ``type``: ``true`` or ``false`` (any case), as LightningCLI's booleans."""
    value = BOOLEANS.get(str(text).lower())
    if value is None:
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return value


def precision(word: str | None) -> str:
    """``Predictor.precision`` of a ``--precision`` word (``bf16-mixed`` -> ``bf16``); a value
    that is one already (a caller in Python) is kept. ``None``: the default, float32."""
    if word is None:
        return "32"
    return PRECISIONS.get(word, word)


def _full_flag(flag: str, options: Mapping[str, Any], abbrev: bool) -> str | None:
    """``flag`` as one of ``options``: itself, or the one option it abbreviates (as argparse
    takes it); None when it is none or several."""
    if flag in options:
        return flag
    if not abbrev:
        return None
    matches = [o for o in options if o.startswith(flag)]
    return matches[0] if len(matches) == 1 else None


def normalise(parser: argparse.ArgumentParser, args: Sequence[Any]) -> list[Any]:
    """``args`` with every old spelling of ``parser``'s own options rewritten into the new
    one, one :func:`warn` line per use; a switch's ``true|false`` value folded into it.
    Nothing after ``--`` is touched, nor anything ``parser`` has no option for (a
    subcommand's options are its own parser's)."""
    options = {o: a for a in parser._actions for o in a.option_strings}
    out: list[Any] = []
    i = 0
    while i < len(args):
        token = args[i]
        i += 1
        if token == "--":
            out += args[i - 1:]
            break
        if not isinstance(token, str) or not token.startswith("--"):
            out.append(token)
            continue
        name, eq, value = token.partition("=")
        flag = _full_flag(name, options, parser.allow_abbrev)
        old_flag = flag is None and "-" in name[2:]
        if old_flag:
            flag = _full_flag("--" + name[2:].replace("-", "_"), options, parser.allow_abbrev)
        if flag is None:
            out.append(token)  # not this parser's: argparse says so, or a subparser takes it
            continue
        action = options[flag]
        new_flag = flag if old_flag else name
        words = OLD_VALUES.get(flag, {})
        if isinstance(action, argparse._StoreTrueAction):  # a switch: --force [true|false]
            given = value if eq else args[i] if i < len(args) else None
            on = BOOLEANS.get(given.lower()) if isinstance(given, str) else None
            if on is not None:
                i += 0 if eq else 1
                if old_flag:
                    warn(f"{name}{eq or ' '}{given}", f"{flag}{eq or ' '}{given}")
                out += [new_flag] if on else []
                continue
        if eq:
            new_value = words.get(value, value)
            if old_flag or new_value != value:
                warn(token, f"{flag}={new_value}")
            out.append(f"{new_flag}={new_value}")
            continue
        following = args[i] if i < len(args) and action.nargs is None else None
        if isinstance(following, str) and following in words:
            i += 1
            warn(f"{name} {following}", f"{flag} {words[following]}")
            out += [new_flag, words[following]]
            continue
        if old_flag:
            warn(name, flag)
        out.append(new_flag)
    return out
