"""argparse flags derived from an options dataclass, so each option is written once.

The options of ``grip prepare apolloscape|ngsim|table`` live in their dataclass
(``prep.apolloscape.Options`` etc.): the field's name, type and default, its help text
(``field(metadata={"help": ...})``) and its validation (``__post_init__``, one-line errors
naming the flag). :func:`add_dataclass_flags` turns the fields into flags and
:func:`options_from_args` turns the parsed flags back into the dataclass, so a new option
needs no argparse line and no field-by-field copy in a handler.

The flag of field ``val_frac`` is ``--val_frac``, its ``dest`` the field name (snake_case,
as LightningCLI spells its keys; the old ``--val-frac`` is ``cli.dialect``'s). A help text
that names another field's flag in the old spelling (``default --default-type``) shows it in
the new one.
Its argparse type comes from the annotation: ``int`` / ``float`` (also ``int | None``),
anything else (``str``, ``str | int``: a header name or an index) a string. The choices are
the ``Literal[...]`` values of the annotation, or the field's ``metadata["choices"]``. A field
without a default is a required flag. ``metadata["at_least"]``: an integer flag that refuses
smaller values while parsing (:func:`at_least`'s message), before the dataclass is built.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import types
import typing
from typing import Any, Literal, TypeVar

T = TypeVar("T")


def at_least(low: int, high: int | None = None):  # noqa: ANN201 (an argparse type)
    """An argparse ``type``: an integer in [low, high]; a zero batch size, a negative count
    or a million eval-time turns is refused before any work starts."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < low or (high is not None and value > high):
            span = f">= {low}" if high is None else f"from {low} to {high}"
            raise argparse.ArgumentTypeError(f"expected an integer {span}, got {text!r}")
        return value

    return parse


def flag_of(name: str) -> str:
    """The flag of a field: ``val_frac`` -> ``--val_frac``."""
    return "--" + name


def _new_spellings(text: str, names: list[str]) -> str:
    """``text`` with the old (kebab-case) flag of each field in ``names`` as its flag."""
    for name in sorted((n for n in names if "_" in n), key=len, reverse=True):
        text = re.sub(rf"--{re.escape(name.replace('_', '-'))}(?![\w-])", flag_of(name), text)
    return text


def _without_none(hint: Any) -> list[Any]:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return [a for a in typing.get_args(hint) if a is not type(None)]
    return [hint]


def _type_and_choices(hint: Any) -> tuple[Any, list[Any] | None]:
    """argparse ``type`` and ``choices`` of an annotation (see the module docstring)."""
    parts = _without_none(hint)
    if len(parts) == 1 and typing.get_origin(parts[0]) is Literal:
        return None, list(typing.get_args(parts[0]))
    if parts == [int]:
        return int, None
    if parts == [float]:
        return float, None
    return None, None


def add_dataclass_flags(parser: argparse._ActionsContainer, cls: type) -> None:
    """One flag per field of the dataclass ``cls``, in field order."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        meta = f.metadata
        arg_type, choices = _type_and_choices(hints[f.name])
        if "at_least" in meta:
            arg_type = at_least(meta["at_least"])
        kwargs: dict[str, Any] = {"dest": f.name}
        if arg_type is not None:
            kwargs["type"] = arg_type
        if "choices" in meta or choices is not None:
            kwargs["choices"] = list(meta.get("choices", choices))
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            kwargs["required"] = True
        elif f.default is not dataclasses.MISSING:
            kwargs["default"] = f.default
        else:
            kwargs["default"] = f.default_factory()
        if "help" in meta:
            kwargs["help"] = _new_spellings(meta["help"], names)
        parser.add_argument(flag_of(f.name), **kwargs)


def options_from_args(cls: type[T], args: argparse.Namespace) -> T:
    """The dataclass ``cls`` from the flags :func:`add_dataclass_flags` added (validated by
    its ``__post_init__``)."""
    return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if f.init})
